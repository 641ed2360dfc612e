"""The API token persists across restarts, `roverd token` prints or rotates it, and the start-up QR code scans."""

from __future__ import annotations

import io
import os
import pty
import re
import select
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from roverd import apitoken, cli, qr
from roverd import config as config_mod
from tests.daemon import DaemonProcess

ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _token_cli(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], *args: str,
               env_token: str | None = None) -> tuple[int, str, str]:
    if env_token is None:
        monkeypatch.delenv("ROVERD_TOKEN", raising=False)
    else:
        monkeypatch.setenv("ROVERD_TOKEN", env_token)
    code = cli.main(["token", *args])
    out, err = capsys.readouterr()
    return code, out.strip(), err


def test_token_is_made_once_with_mode_0600(tmp_path: Path) -> None:
    path = tmp_path / "state" / "roverd" / "token"
    first = apitoken.load_or_create(path)
    assert len(first) >= 20
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert apitoken.load_or_create(path) == first
    second = apitoken.rotate(path)
    assert second != first
    assert apitoken.load_or_create(path) == second
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_a_readable_token_file_is_tightened(tmp_path: Path) -> None:
    path = tmp_path / "token"
    path.write_text("abc\n")
    path.chmod(0o644)
    assert apitoken.load_or_create(path) == "abc"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_state_directory_follows_systemd_then_xdg() -> None:
    assert apitoken.state_directory({"STATE_DIRECTORY": "/var/lib/roverd"}) == Path("/var/lib/roverd")
    assert apitoken.state_directory({"XDG_STATE_HOME": "/x"}) == Path("/x/roverd")
    assert apitoken.state_directory({"HOME": "/home/u"}) == Path("/home/u/.local/state/roverd")


def test_config_and_environment_win(tmp_path: Path) -> None:
    cfg = config_mod.load(None, env={"ROVERD_TOKEN": "from-env"})
    assert apitoken.resolve(cfg) == "from-env"
    cfg = config_mod.parse({"api": {"token": "from-config", "token_file": str(tmp_path / "t")}})
    assert apitoken.resolve(cfg) == "from-config"
    assert not (tmp_path / "t").exists()


def test_an_unwritable_state_directory_still_gives_a_token(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    cfg = config_mod.parse({"api": {"token_file": str(blocker / "token")}})
    assert apitoken.resolve(cfg)


def test_roverd_token_prints_and_rotates(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    conf = tmp_path / "roverd.toml"
    conf.write_text(f'[api]\ntoken_file = "{tmp_path / "tok"}"\n')
    code, token, _ = _token_cli(monkeypatch, capsys, "--config", str(conf))
    assert code == 0
    assert (tmp_path / "tok").read_text().strip() == token
    assert _token_cli(monkeypatch, capsys, "--config", str(conf))[1] == token
    code, rotated, err = _token_cli(monkeypatch, capsys, "--config", str(conf), "--rotate")
    assert code == 0
    assert rotated not in ("", token)
    assert "restart" in err
    assert _token_cli(monkeypatch, capsys, "--config", str(conf))[1] == rotated
    assert _token_cli(monkeypatch, capsys, "--config", str(conf), env_token="set-by-env")[1] == "set-by-env"
    code, _, err = _token_cli(monkeypatch, capsys, "--rotate", env_token="set-by-env")
    assert code == 2
    assert "ROVERD_TOKEN" in err


def test_the_token_survives_a_restart(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    tokens = []
    for _ in range(2):
        daemon = DaemonProcess(["-m", "roverd", "run", "--port", "0"], env={"ROVERD_TOKEN": ""})
        try:
            daemon.url(timeout_s=30)
            tokens.append(daemon.token())
        finally:
            assert daemon.stop() == 0
        # Not a terminal: no QR code in a log.
        assert not any("\x1b[" in line for line in daemon.lines)
    assert tokens[0] == tokens[1]
    assert _token_cli(monkeypatch, capsys)[1] == tokens[0]


def _modules(text: str) -> list[list[bool]]:
    """The QR matrix back from its terminal rendering (two module rows per character row)."""
    top = {" ": False, "\u2580": True, "\u2584": False, "\u2588": True}
    bottom = {" ": False, "\u2580": False, "\u2584": True, "\u2588": True}
    rows = []
    for line in ANSI.sub("", text).splitlines():
        rows.append([top[c] for c in line])
        rows.append([bottom[c] for c in line])
    return rows


def _decode(rows: list[list[bool]]) -> list[str]:
    zxingcpp = pytest.importorskip("zxingcpp")
    from PIL import Image

    scale, pad = 4, 8
    img = Image.new("L", ((len(rows[0]) + 2 * pad) * scale, (len(rows) + 2 * pad) * scale), 255)
    for y, row in enumerate(rows):
        for x, dark in enumerate(row):
            if dark:
                img.paste(0, ((x + pad) * scale, (y + pad) * scale, (x + pad + 1) * scale, (y + pad + 1) * scale))
    return [r.text for r in zxingcpp.read_barcodes(img)]


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_qr_code_on_a_terminal_decodes_to_the_page_link() -> None:
    out = _Tty()
    assert qr.print_if_terminal("127.0.0.1", 8080, "Tok-en_123", out=out)
    text = out.getvalue()
    code, caption = text.rstrip("\n").rsplit("\n", 1)
    assert _decode(_modules(code)) == ["http://127.0.0.1:8080/#token=Tok-en_123"]
    assert caption.startswith("scan to open http://127.0.0.1:8080/#token=Tok-en_123")


def test_no_qr_code_off_a_terminal() -> None:
    out = io.StringIO()
    assert not qr.print_if_terminal("127.0.0.1", 8080, "t", out=out)
    assert out.getvalue() == ""


def test_a_wildcard_bind_is_named_by_an_address_a_phone_can_open(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(qr, "lan_address", lambda: "192.168.43.100")
    assert qr.phone_url("0.0.0.0", 8080, "t") == "http://192.168.43.100:8080/#token=t"
    assert qr.phone_url("::1", 8080, "t") == "http://[::1]:8080/#token=t"


def _run_on_a_terminal(until: bytes, timeout_s: float = 60.0) -> str:
    """Start `roverd run` with a pty as its terminal, read until `until` appears, stop it; what it printed."""
    leader, follower = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "roverd", "run", "--port", "0"], stdin=follower,
                            stdout=follower, stderr=follower, env={**os.environ, "ROVERD_TOKEN": ""})
    os.close(follower)
    out = b""
    try:
        deadline = time.monotonic() + timeout_s
        while until not in out and time.monotonic() < deadline and proc.poll() is None:
            ready, _, _ = select.select([leader], [], [], 0.5)
            if ready:
                try:
                    out += os.read(leader, 65536)
                except OSError:  # EIO: the daemon closed the terminal
                    break
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        os.close(leader)
    return out.decode(errors="replace")


def test_on_a_terminal_the_start_prints_a_qr_code_of_the_logged_link() -> None:
    text = _run_on_a_terminal(b"scan to open")
    logged = re.search(r"event=serving url=(\S+)", text)
    assert logged, text
    lines = text.replace("\r\n", "\n").split("\n")
    code = [line for line in lines if line.startswith(qr.ANSI_ON)]
    assert code, text
    assert _decode(_modules("\n".join(code))) == [logged.group(1)]
    assert f"scan to open {logged.group(1)}" in text
    assert apitoken.load_or_create(apitoken.state_directory() / "token") in logged.group(1)


def test_the_qr_code_goes_to_stdout_when_only_stdout_is_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    log, terminal = io.StringIO(), _Tty()
    monkeypatch.setattr(sys, "stderr", log)
    monkeypatch.setattr(sys, "stdout", terminal)
    assert qr.print_if_terminal("127.0.0.1", 8080, "t")
    assert log.getvalue() == "" and "scan to open" in terminal.getvalue()


def test_the_installed_services_token_comes_from_roverd_env_beside_the_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    conf = tmp_path / "roverd.toml"
    conf.write_text("")
    env_file = tmp_path / "roverd.env"
    env_file.write_text("# Environment of roverd.service.\nROVERD_TOKEN=service-token\n")
    assert _token_cli(monkeypatch, capsys, "--config", str(conf)) == (0, "service-token", "")
    code, _, err = _token_cli(monkeypatch, capsys, "--config", str(conf), "--rotate")
    assert code == 2 and f"set in {env_file}" in err
    env_file.write_text("# no token here\n")
    code, kept, _ = _token_cli(monkeypatch, capsys, "--config", str(conf))
    assert code == 0 and kept == apitoken.load_or_create(apitoken.state_directory() / "token")
