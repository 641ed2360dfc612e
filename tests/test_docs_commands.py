"""The command lines of README.md, docs/operations.md and docs/hardware.md work as written: each is classified,
every `roverd` line parses with the current command line, and the ones that need no hardware, root or installed
system run here and exit 0 (with `roverd` found on PATH as `. .venv/bin/activate` puts it)."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from roverd import cli
from tests.conftest import require_tool
from tests.daemon import DaemonProcess
from tests.helpers.shared_runs import FIELD_LOOP_FILE, FIELD_LOOP_LINE, field_loop_recording, shell_env

ROOT = Path(__file__).resolve().parent.parent
DOCS = ("README.md", "docs/operations.md", "docs/hardware.md")
FENCE = re.compile(r"^ *```(\w*)\n(.*?)^ *```", re.S | re.M)  # also a block indented inside a list item
COMMENT = re.compile(r"\s+#(?:\s.*)?$")

# Every shell line of the docs' code blocks, and why it does or does not run here. A new line in the docs fails
# test_every_documented_line_is_known until it is added here.
LIVE = "run against a live daemon"
RUN = "run here"
HERE = "run here as written (test_the_lines_that_need_no_rover_run_as_written)"
SLOW = "run here (slow)"
NOT_HERE = "needs the rover, root, the installed service, or runs until stopped"
KNOWN: dict[str, str] = {
    "make run": NOT_HERE + " (the daemon, until Ctrl-C: as `roverd run` below)",
    "make test": NOT_HERE + " (the whole suite)",
    ". .venv/bin/activate": RUN + " (test_after_activating_the_venv_roverd_is_a_command)",
    "TOKEN=$(roverd token)": LIVE,
    "curl -s http://127.0.0.1:8080/api/health": LIVE,
    'curl -s -H "Authorization: Bearer $TOKEN" http://127.0.0.1:8080/api/state': LIVE,
    'curl -s -H "Authorization: Bearer $TOKEN" -d \'{"linear": 0.3, "angular": 0.0}\' '
    "http://127.0.0.1:8080/api/cmd_vel": LIVE,
    'curl -s -H "Authorization: Bearer $TOKEN" -d \'{"engaged": true}\' http://127.0.0.1:8080/api/estop': LIVE,
    'curl -s -H "Authorization: Bearer $TOKEN" -d \'{"recording": true}\' http://127.0.0.1:8080/api/record': LIVE,
    'python -m websockets "ws://127.0.0.1:8080/api/ws?token=$TOKEN"': LIVE,
    "sudo apt-get install gcc-avr avr-libc avrdude": NOT_HERE,
    "make -C firmware flash PORT=/dev/ttyACM0": NOT_HERE,
    "roverd run --serial /dev/arduino --phone ws://PHONE_IP:8080 --host 0.0.0.0": NOT_HERE,
    "roverd sim": NOT_HERE,
    "roverd run --sim --hil": NOT_HERE + " (tests/test_hil_run.py runs it)",
    "roverd sim --scenario field_loop --record loop.mcap": SLOW,
    "roverd replay loop.mcap --json out.json --plot out.png": SLOW,
    "roverd replay ../shared/data/rosbag/jackal-odom-imu-61s.bag --config etc/jackal-bag.toml": SLOW,
    "sudo apt-get install git make gcc python3 python3-venv gcc-avr avr-libc avrdude": NOT_HERE,
    "sudo make install": NOT_HERE + " (tests/test_deploy.py stages it)",
    "sudo usermod -aG dialout $USER": NOT_HERE,
    "roverd doctor": NOT_HERE + " (without an Arduino it fails, as it should)",
    "sudo systemctl enable --now roverd": NOT_HERE,
    "systemctl status roverd": NOT_HERE,
    "roverd config check /etc/roverd/roverd.toml": NOT_HERE + " (here: roverd config check etc/roverd.toml)",
    "sudo systemctl restart roverd": NOT_HERE,
    "sudo systemctl stop roverd": NOT_HERE,
    "make -C firmware flash PORT=/dev/arduino": NOT_HERE,
    "sudo systemctl start roverd": NOT_HERE,
    "TOKEN=$(sudo roverd token --config /etc/roverd/roverd.toml)": NOT_HERE,
    "curl http://HOST:8080/api/health": NOT_HERE + " (as the README's, on the rover's address)",
    'curl -H "Authorization: Bearer $TOKEN" http://HOST:8080/api/state': NOT_HERE,
    "while sleep 0.2; do curl -s -H \"Authorization: Bearer $TOKEN\" -H 'Content-Type: application/json' "
    "-d '{\"linear\": 0.2, \"angular\": 0.0}' http://HOST:8080/api/cmd_vel >/dev/null; done": NOT_HERE,
    "curl -H \"Authorization: Bearer $TOKEN\" -H 'Content-Type: application/json' "
    "-d '{\"engaged\": true}' http://HOST:8080/api/estop": NOT_HERE,
    "sudo -u roverd /opt/roverd/venv/bin/roverd run --config /etc/roverd/roverd.toml "
    "--record /var/lib/roverd/drive1.mcap": NOT_HERE,
    "roverd replay /var/lib/roverd/drive1.mcap --config /etc/roverd/roverd.toml --plot drive1.png "
    "--gpx drive1.gpx": NOT_HERE,
    "git pull": NOT_HERE,
    "journalctl -u roverd -b": NOT_HERE,
    "journalctl -u roverd -f": NOT_HERE,
    # docs/hardware.md
    "ip route": HERE,
    "roverd calibrate motors --serial /dev/arduino": NOT_HERE,
    "roverd calibrate motors --sim": HERE,
    "roverd calibrate ticks --serial /dev/arduino --phone ws://PHONE_IP:8080 --measured-m 9.87": NOT_HERE,
    "roverd calibrate track --serial /dev/arduino --phone ws://PHONE_IP:8080": NOT_HERE,
    "roverd calibrate pid --serial /dev/arduino": NOT_HERE,
    "roverd run --config /etc/roverd/roverd.toml --record drive1.mcap": NOT_HERE,
    "roverd replay drive1.mcap --config /etc/roverd/roverd.toml --plot drive1.png --gpx drive1.gpx "
    "--json drive1.json": NOT_HERE,
}
# Not commands: what a block shows (a log line, a URL, a unit file's lines).
SHOWN = ("level=info ", "http://HOST:8080/#token=TOKEN", "[Service]", "ExecStart=")


def documented_lines() -> list[str]:
    """Each shell line of the docs' plain code blocks, comments dropped, continuations joined."""
    out = []
    for doc in DOCS:
        for m in FENCE.finditer((ROOT / doc).read_text()):
            if m.group(1) not in ("", "sh", "shell", "bash"):
                continue
            pending = ""
            for raw in m.group(2).splitlines():
                line = COMMENT.sub("", raw).strip()
                if not line or line.startswith("#"):
                    continue
                if line.endswith("\\"):
                    pending += line[:-1].strip() + " "
                    continue
                line, pending = pending + line, ""
                if not line.startswith(SHOWN):
                    out.append(line)
    return out


def test_every_documented_line_is_known() -> None:
    unknown = [line for line in documented_lines() if line not in KNOWN]
    assert not unknown, f"classify these in KNOWN: {unknown}"


def test_every_documented_roverd_line_parses() -> None:
    parser = cli.build_parser()
    for line in documented_lines():
        words = shlex.split(line.replace("$(", "").replace(")", ""))
        for i, word in enumerate(words):
            program = word == "roverd" or word.endswith("/roverd")
            if program and (i == 0 or words[i - 1] != "-u") and i + 1 < len(words):
                try:
                    parser.parse_args(words[i + 1:])
                except SystemExit as exc:
                    pytest.fail(f"{line!r}: the command line refuses it (exit {exc.code})")
                break


def _shell_env(tmp_path: Path) -> dict[str, str]:
    return shell_env()


def _bash(script: str, env: dict[str, str], cwd: Path, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", "-c", script], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout_s, check=False, stdin=subprocess.DEVNULL)


STATE_MESSAGE = re.compile(r'"type":\s*"state"')


def _interactive(script: str, env: dict[str, str], cwd: Path, until: re.Pattern[str],
                 timeout_s: float = 30.0) -> tuple[int, str]:
    """Run an interactive command with its input open until its output matches `until`, then end its input."""
    proc = subprocess.Popen(["bash", "-c", script], cwd=cwd, env=env, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdin is not None and proc.stdout is not None
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not until.search("".join(lines)) and proc.poll() is None:
        time.sleep(0.05)
    proc.stdin.close()
    try:
        returncode = proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        returncode = proc.wait()
    reader.join(timeout=5)
    return returncode, "".join(lines)


def test_the_readme_shell_session_against_a_live_daemon(tmp_path: Path) -> None:
    require_tool("curl")
    env = _shell_env(tmp_path)
    assert Path(sys.executable).with_name("roverd").exists(), "the venv has no roverd script: pip install -e ."
    # The README's POST /api/record starts a recording: it goes to this test's directory, not the checkout.
    conf = tmp_path / "roverd.toml"
    conf.write_text(f'[record]\ndirectory = "{tmp_path / "recordings"}"\n')
    daemon = DaemonProcess(["-m", "roverd", "run", "--sim", "--config", str(conf), "--port", "0"],
                           env={"ROVERD_TOKEN": ""})
    try:
        base = daemon.url(timeout_s=60).rstrip("/")
        # The README's first line, once: the token the running daemon uses.
        done = _bash('TOKEN=$(roverd token)\nprintf %s "$TOKEN"', env, ROOT)
        assert done.returncode == 0 and done.stdout == daemon.token(), done.stderr
        env["TOKEN"] = done.stdout
        for line in documented_lines():
            if KNOWN.get(line) != LIVE or line.startswith("TOKEN="):
                continue
            # The docs' 8080 is the default port; this daemon has a free one.
            command = line.replace("http://127.0.0.1:8080", base).replace("ws://127.0.0.1:8080",
                                                                          base.replace("http", "ws", 1))
            if line.startswith("curl"):
                done = _bash(command, env, ROOT)
                assert done.returncode == 0, f"{line}\n{done.stdout}\n{done.stderr}"
                answer = json.loads(done.stdout)
                assert not answer.get("error"), f"{line}: {done.stdout}"
            else:
                # An interactive client: it runs until its input ends, as it does for a user at a terminal.
                returncode, out = _interactive(command, env, ROOT, until=STATE_MESSAGE)
                assert returncode == 0 and STATE_MESSAGE.search(out), f"{line}\n{out}"
    finally:
        assert daemon.stop() == 0


@pytest.mark.slow
def test_the_readme_recording_and_replays_as_written(tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    env = _shell_env(tmp_path)
    work = tmp_path / "checkout"
    work.mkdir()
    # Run from a copy of the checkout's layout: etc/ for --config, ../shared beside it as on a clone.
    (work / "etc").symlink_to(ROOT / "etc")
    shared = ROOT.parent / "shared"
    for line in documented_lines():
        if KNOWN.get(line) != SLOW:
            continue
        if "../shared/" in line:
            if not shared.exists():
                continue  # a checkout without the project's shared data beside it (CI has it)
            (tmp_path / "shared").symlink_to(shared)
        if line == FIELD_LOOP_LINE:
            # run as written from a shell once per session (the Table 6.1 tests read the same recording)
            recording, done = field_loop_recording(tmp_path_factory)
            (work / FIELD_LOOP_FILE).symlink_to(recording)
        else:
            done = _bash(line, env, work, timeout_s=300)
        assert done.returncode == 0, f"{line}\n{done.stdout}\n{done.stderr}"
    summary = json.loads((work / "out.json").read_text())
    assert set(summary["fusion"]) >= {"wheel", "wheel+imu", "wheel+imu+gps"}
    assert (work / "out.png").stat().st_size > 0


def test_after_activating_the_venv_roverd_is_a_command() -> None:
    activate = ROOT / ".venv" / "bin" / "activate"
    if not activate.exists():
        if os.environ.get("CI") == "true":
            pytest.fail(f"{activate} is missing: make test creates it")
        pytest.skip(f"{activate}: no .venv in this checkout (make run / make test create it)")
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env["PATH"] = "/usr/local/bin:/usr/bin:/bin"
    done = _bash(". .venv/bin/activate\nroverd --version", env, ROOT)
    assert done.returncode == 0 and done.stdout.startswith("roverd "), done.stderr


def test_the_lines_that_need_no_rover_run_as_written(tmp_path: Path) -> None:
    env = _shell_env(tmp_path)
    env["HOME"] = str(tmp_path)  # the daemons these lines start keep their token here, not in the user's home
    lines = [line for line in documented_lines() if KNOWN.get(line) == HERE]
    assert "roverd calibrate motors --sim" in lines
    for line in lines:
        if line.startswith("ip "):
            require_tool("ip")
        done = _bash(line, env, ROOT, timeout_s=120)
        assert done.returncode == 0, f"{line}\n{done.stdout}\n{done.stderr}"
        if line == "roverd calibrate motors --sim":
            # The simulated rover is wired right: both sides say so, and the snippet changes nothing.
            assert done.stdout.count("ok: nothing to change") == 2, done.stdout
            assert "invert_left_motor = false" in done.stdout and "invert_right_encoder = false" in done.stdout
