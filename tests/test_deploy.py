"""Deployment: the systemd unit (systemd-analyze when present), the udev rule, and scripts/install.sh and
uninstall.sh into a throwaway DESTDIR (every file where expected, an edited config kept, idempotent re-runs,
uninstall leaving nothing behind).

The install runs with ROVERD_INSTALL_NO_PIP=1: the virtualenv is created for real (without pip) but roverd is
not pip-installed into it, which would take a minute and the network. The path logic a packager relies on (the
final paths, not the DESTDIR ones, in the unit, the launcher and the venv's scripts) is checked all the same.
The watchdog itself (WATCHDOG=1 while healthy, none while the loop is stuck) is tested in test_lifecycle.py.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from roverd import cli
from roverd.config import ArduinoConfig, ShutdownConfig

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "systemd/roverd.service"
RULES = ROOT / "etc/99-roverd.rules"
DEFAULT_TOML = ROOT / "etc/roverd.toml"


def unit_entries(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) of a unit file, in order; keys may repeat (DeviceAllow=, SystemCallFilter=)."""
    out, section = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.append((section, key.strip(), value.strip()))
    return out


def unit_values(section: str, key: str) -> list[str]:
    return [v for s, k, v in unit_entries(UNIT.read_text()) if s == section and k == key]


def unit_value(section: str, key: str) -> str:
    values = unit_values(section, key)
    assert len(values) == 1, f"{section}.{key}: {values}"
    return values[0]


def seconds(value: str) -> float:
    match = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(ms|s|min)?", value)
    assert match, value
    return float(match[1]) * {"ms": 1e-3, "s": 1.0, "min": 60.0, None: 1.0}[match[2]]


# --- the unit ---------------------------------------------------------------------------------------------


def analyzable_copy(tmp_path: Path, text: str | None = None) -> Path:
    """The unit with ExecStart's binary replaced by one that exists, since verify checks that it is executable.

    Nothing else is changed: the unknown User=roverd and the missing /dev/arduino are not reported by verify.
    """
    text = UNIT.read_text() if text is None else text
    copy = tmp_path / "roverd.service"
    copy.write_text(text.replace("ExecStart=/opt/roverd/venv/bin/roverd", f"ExecStart={shutil.which('true')}"))
    return copy


def verify(path: Path) -> tuple[int, list[str]]:
    done = subprocess.run(["systemd-analyze", "verify", "--man=no", str(path)], capture_output=True, text=True,
                          timeout=60, check=False)
    # verify exits 0 even for keys it ignores ("Unknown key name", "Failed to parse"): those come out as lines
    # naming our file, which is what must be empty. Lines about the host's own units are not ours to judge.
    ours = [line for line in (done.stdout + done.stderr).splitlines() if path.name in line]
    return done.returncode, ours


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze not installed (systemd is not a required tool)")
def test_systemd_analyze_verify_accepts_the_unit(tmp_path: Path) -> None:
    rc, complaints = verify(analyzable_copy(tmp_path))
    assert rc == 0 and complaints == []
    # The same check catches a broken unit, so the empty list above means something.
    broken = UNIT.read_text().replace("Type=notify", "Type=notifyy").replace("WatchdogSec=5", "WatchdogSec=five")
    (tmp_path / "broken").mkdir()
    _, complaints = verify(analyzable_copy(tmp_path / "broken", broken))
    assert any("service type" in c for c in complaints) and any("sec value" in c for c in complaints)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze not installed (systemd is not a required tool)")
def test_hardening_exposure_is_low(tmp_path: Path) -> None:
    done = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(analyzable_copy(tmp_path))],
                          capture_output=True, text=True, timeout=60, check=False)
    match = re.search(r"Overall exposure level for roverd\.service: (\d+\.\d+)", done.stdout)
    if match is None:
        pytest.skip(f"this systemd-analyze has no offline security analysis: {done.stderr.strip()[:200]}")
    # 0 = fully locked down, 10 = unprotected; 1.8 as written. Above 3 means a hardening line went missing.
    assert float(match[1]) <= 3.0, done.stdout


def test_unit_settings_match_the_daemon() -> None:
    assert unit_value("Service", "Type") == "notify"
    assert unit_value("Service", "NotifyAccess") == "main"
    assert seconds(unit_value("Service", "WatchdogSec")) == 5.0
    assert unit_value("Service", "Restart") == "on-failure"
    assert unit_value("Service", "KillSignal") == "SIGTERM"
    # The staged stop must finish before systemd's SIGKILL, with the defaults and with etc/roverd.toml.
    stop_s = seconds(unit_value("Service", "TimeoutStopSec"))
    default_sum_s = sum(ShutdownConfig().model_dump().values())
    file_sum_s = sum(tomllib.loads(DEFAULT_TOML.read_text())["shutdown"].values())
    assert default_sum_s == pytest.approx(2.1) and file_sum_s == pytest.approx(2.1)
    assert stop_s >= 2 * max(default_sum_s, file_sum_s)
    # A config error (exit 2) is not retried: restarting cannot fix it.
    assert unit_value("Service", "RestartPreventExitStatus") == str(cli.EXIT_CONFIG)
    # ExecStart is a command line the CLI accepts, with the config where the install puts it.
    argv = unit_value("Service", "ExecStart").split()
    assert argv[0] == "/opt/roverd/venv/bin/roverd"
    args = cli.build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.config == "/etc/roverd/roverd.toml"
    assert unit_value("Service", "EnvironmentFile") == "-/etc/roverd/roverd.env"
    assert (unit_value("Service", "User"), unit_value("Service", "Group")) == ("roverd", "roverd")
    assert unit_value("Service", "SupplementaryGroups") == "dialout"
    assert unit_value("Service", "StateDirectory") == "roverd"
    assert unit_value("Service", "ConfigurationDirectory") == "roverd"
    for key, value in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                       ("PrivateTmp", "yes"), ("ProtectKernelTunables", "yes")):
        assert unit_value("Service", key) == value, key
    assert set(unit_value("Service", "RestrictAddressFamilies").split()) == {"AF_UNIX", "AF_INET", "AF_INET6"}
    allowed = unit_values("Service", "DeviceAllow")
    assert f"{ArduinoConfig().port} rw" in allowed
    assert {"char-ttyACM rw", "char-ttyUSB rw"} <= set(allowed)
    assert unit_value("Install", "WantedBy") == "multi-user.target"


# --- the udev rule ----------------------------------------------------------------------------------------

UDEV_PAIR = re.compile(r'\s*([A-Za-z_]+(?:\{[^}]+\})?)\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(?:,|$)')


def udev_rules(text: str) -> list[list[tuple[str, str, str]]]:
    """Each rule line as (key, operator, value) triples; raises on a line that is not of that form."""
    rules = []
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pairs, pos = [], 0
        while pos < len(line):
            match = UDEV_PAIR.match(line, pos)
            assert match, f"cannot parse udev rule at column {pos}: {line}"
            pairs.append((match[1], match[2], match[3]))
            pos = match.end()
        rules.append(pairs)
    return rules


def test_udev_rule_links_every_uno_and_ch340_as_root_dialout_0660() -> None:
    rules = udev_rules(RULES.read_text())
    ids = set()
    link_name = Path(ArduinoConfig().port).name
    for pairs in rules:
        fields = {(k, op): v for k, op, v in pairs}
        assert fields[("SUBSYSTEM", "==")] == "tty"
        assert fields[("SYMLINK", "+=")] == link_name
        assert fields[("GROUP", "=")] == "dialout" and fields[("MODE", "=")] == "0660"
        assert fields[("TAG", "+=")] == "systemd"
        vendor, product = fields[("ATTRS{idVendor}", "==")], fields[("ATTRS{idProduct}", "==")]
        # sysfs writes the ids as four lower-case hex digits and udev compares strings.
        assert re.fullmatch(r"[0-9a-f]{4}", vendor) and re.fullmatch(r"[0-9a-f]{4}", product)
        ids.add(f"{vendor}:{product}")
    assert {"2341:0043", "2341:0001", "2a03:0043", "1a86:7523"} <= ids
    with pytest.raises(AssertionError):
        udev_rules('SUBSYSTEM=="tty", ATTRS{idVendor}==2341\n')  # an unquoted value: udev would skip the line


# --- install and uninstall into a DESTDIR -----------------------------------------------------------------


def run_script(script: str, destdir: Path, args: tuple[str, ...], src: Path, env: dict[str, str]) -> str:
    full_env = {"PATH": os.environ["PATH"], "HOME": str(destdir.parent), "DESTDIR": str(destdir),
                "ROVERD_INSTALL_NO_PIP": "1", "PYTHON": sys.executable, **env}
    done = subprocess.run(["sh", str(src / "scripts" / script), *args], capture_output=True, text=True,
                          env=full_env, timeout=120, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


def install(destdir: Path, *args: str, src: Path = ROOT, **env: str) -> str:
    return run_script("install.sh", destdir, args, src, env)


def uninstall(destdir: Path, *args: str, **env: str) -> str:
    return run_script("uninstall.sh", destdir, args, ROOT, env)


def snapshot(root: Path) -> dict[str, tuple[str, int, str]]:
    """Every path under root: kind, mode and content hash (or link target)."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        if p.is_symlink():
            out[str(p.relative_to(root))] = ("link", 0, os.readlink(p))
        elif p.is_dir():
            out[str(p.relative_to(root))] = ("dir", st.st_mode & 0o7777, "")
        else:
            digest = hashlib.sha256(p.read_bytes()).hexdigest()
            out[str(p.relative_to(root))] = ("file", st.st_mode & 0o7777, digest)
    return out


def files_under(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if not p.is_dir() or p.is_symlink())


def test_install_puts_every_file_where_expected(tmp_path: Path) -> None:
    dest = tmp_path / "dest"
    out = install(dest)
    unit = dest / "etc/systemd/system/roverd.service"
    assert unit.read_text() == UNIT.read_text()  # the default PREFIX: the unit as written
    assert (dest / "etc/udev/rules.d/99-roverd.rules").read_text() == RULES.read_text()
    conf = dest / "etc/roverd/roverd.toml"
    assert conf.read_text() == DEFAULT_TOML.read_text()
    for f in (unit, conf, dest / "etc/udev/rules.d/99-roverd.rules", dest / "opt/roverd/docs/operations.md",
              dest / "opt/roverd/docs/hardware.md"):
        assert f.stat().st_mode & 0o777 == 0o644, f
    # The launcher and the venv point at the final location, not at the staging directory.
    assert os.readlink(dest / "usr/local/bin/roverd") == "/opt/roverd/venv/bin/roverd"
    venv = dest / "opt/roverd/venv"
    assert (venv / "pyvenv.cfg").is_file() and (venv / "bin/python").exists()
    assert str(dest) not in (venv / "pyvenv.cfg").read_text()
    # A package must not carry a secret: the token file is only made by a real install.
    assert not (dest / "etc/roverd/roverd.env").exists()
    assert "staged into" in out
    manifest = (dest / "opt/roverd/install-manifest").read_text().split()
    assert {"/etc/systemd/system/roverd.service", "/etc/udev/rules.d/99-roverd.rules", "/usr/local/bin/roverd",
            "/opt/roverd/venv/"} <= set(manifest)


def test_prefix_moves_the_venv_and_the_unit_follows(tmp_path: Path) -> None:
    dest = tmp_path / "dest"
    install(dest, PREFIX="/srv/rover", UNITDIR="/lib/systemd/system", BINDIR="/usr/bin")
    unit = (dest / "lib/systemd/system/roverd.service").read_text()
    assert "ExecStart=/srv/rover/venv/bin/roverd run --config /etc/roverd/roverd.toml" in unit
    assert "Documentation=file:///srv/rover/docs/operations.md" in unit and "/opt/roverd" not in unit
    assert os.readlink(dest / "usr/bin/roverd") == "/srv/rover/venv/bin/roverd"
    assert (dest / "srv/rover/venv/pyvenv.cfg").is_file() and not (dest / "opt").exists()


def test_staging_paths_in_the_venv_scripts_are_rewritten(tmp_path: Path) -> None:
    dest = tmp_path / "dest"
    install(dest)
    venv_bin = dest / "opt/roverd/venv/bin"
    # What pip leaves after installing into a DESTDIR venv: the staging path in the shebang and activate.
    (venv_bin / "roverd").write_text(f"#!{venv_bin}/python\nfrom roverd.cli import main\n")
    (venv_bin / "activate").write_text(f'VIRTUAL_ENV="{dest}/opt/roverd/venv"\n')
    install(dest)
    assert (venv_bin / "roverd").read_text().splitlines()[0] == "#!/opt/roverd/venv/bin/python"
    assert (venv_bin / "activate").read_text() == 'VIRTUAL_ENV="/opt/roverd/venv"\n'
    assert os.path.realpath(venv_bin / "python") != str(venv_bin / "python")  # the interpreter link kept


def test_an_edited_config_is_kept_and_the_new_default_put_beside_it(tmp_path: Path) -> None:
    dest = tmp_path / "dest"
    conf = dest / "etc/roverd/roverd.toml"
    conf.parent.mkdir(parents=True)
    edited = '[arduino]\nport = "/dev/ttyUSB0"\n'
    conf.write_text(edited)
    out = install(dest)
    assert conf.read_text() == edited
    assert (dest / "etc/roverd/roverd.toml.dist").read_text() == DEFAULT_TOML.read_text()
    assert "/etc/roverd/roverd.toml: kept (edited)" in out and "roverd.toml.dist" in out
    # Uninstall keeps it too; --purge does not.
    uninstall(dest)
    assert conf.read_text() == edited
    assert not (dest / "etc/roverd/roverd.toml.dist").exists()
    uninstall(dest, "--purge")
    assert not conf.exists()


def copy_source(tmp_path: Path) -> Path:
    src = tmp_path / "src"
    for part in ("etc", "systemd", "scripts", "docs"):
        shutil.copytree(ROOT / part, src / part)
    shutil.copy(ROOT / "pyproject.toml", src / "pyproject.toml")
    return src


def test_an_unedited_config_follows_a_new_default(tmp_path: Path) -> None:
    src, dest = copy_source(tmp_path), tmp_path / "dest"
    conf = dest / "etc/roverd/roverd.toml"
    install(dest, src=src)
    new_default = src / "etc/roverd.toml"
    new_default.write_text(new_default.read_text() + "# a new release\n")
    out = install(dest, src=src)
    assert conf.read_text() == new_default.read_text() and "updated to the new default" in out
    assert not (dest / "etc/roverd/roverd.toml.dist").exists()
    # Edited after that: the next release's default goes beside it.
    conf.write_text(conf.read_text().replace('port = 8080', 'port = 8081'))
    new_default.write_text(new_default.read_text() + "# another release\n")
    install(dest, src=src)
    assert "port = 8081" in conf.read_text()
    assert (dest / "etc/roverd/roverd.toml.dist").read_text() == new_default.read_text()


def test_installing_twice_changes_nothing(tmp_path: Path) -> None:
    dest = tmp_path / "dest"
    install(dest)
    first = snapshot(dest)
    out = install(dest)
    assert snapshot(dest) == first
    for path in ("/etc/systemd/system/roverd.service", "/etc/udev/rules.d/99-roverd.rules",
                 "/etc/roverd/roverd.toml"):
        assert f"{path}: up to date" in out
    assert "/opt/roverd/venv: exists" in out


def test_uninstall_removes_what_install_added(tmp_path: Path) -> None:
    dest = tmp_path / "dest"
    install(dest)
    assert len(files_under(dest)) > 8
    kernel = dest / "var/cache/roverd/numba/planar_jit.nbi"  # what the service's first start leaves
    kernel.parent.mkdir(parents=True)
    kernel.write_bytes(b"cache")
    out = uninstall(dest)
    assert files_under(dest) == [], out
    assert not (dest / "var/cache/roverd").exists()
    assert not (dest / "opt/roverd").exists() and not (dest / "etc/roverd").exists()


def test_uninstall_keeps_recordings_and_token_unless_purge(tmp_path: Path) -> None:
    dest = tmp_path / "dest"
    install(dest)
    recording = dest / "var/lib/roverd/drive1.mcap"
    recording.parent.mkdir(parents=True)
    recording.write_bytes(b"\x89MCAP0\r\n")
    (dest / "etc/roverd/roverd.env").write_text("ROVERD_TOKEN=abc\n")
    out = uninstall(dest)
    assert recording.exists() and (dest / "etc/roverd/roverd.env").exists()
    assert "kept (recordings; --purge removes it)" in out
    assert files_under(dest) == ["etc/roverd/roverd.env", "var/lib/roverd/drive1.mcap"]
    uninstall(dest, "--purge")
    assert files_under(dest) == []


@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
def test_make_install_and_uninstall_fragment(tmp_path: Path) -> None:
    dest = tmp_path / "dest"
    env = {"PATH": os.environ["PATH"], "ROVERD_INSTALL_NO_PIP": "1"}
    for target in ("install", "uninstall"):
        done = subprocess.run(["make", "-s", "-f", "mk/install.mk", target, f"DESTDIR={dest}", "PREFIX=/opt/rv",
                               f"PYTHON={sys.executable}"], cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=120, check=False)
        assert done.returncode == 0, done.stdout + done.stderr
        if target == "install":
            assert (dest / "opt/rv/venv/pyvenv.cfg").is_file()
            assert "ExecStart=/opt/rv/venv/bin/roverd" in (dest / "etc/systemd/system/roverd.service").read_text()
    assert files_under(dest) == []
