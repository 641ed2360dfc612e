"""Config values are strictly typed, and every value error names the line of its key, over the whole default."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from roverd import config

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "etc" / "roverd.toml"
HEADER = re.compile(r"\[([^\[\]]+)\]\s*(?:#.*)?$")
ASSIGN = re.compile(r"([A-Za-z0-9_]+)\s*=(.*)$")


def _single_line_values(text: str) -> list[tuple[str, int, str]]:
    """(dotted key, line number, the value's text) for each key set on one line of the default config."""
    out = []
    table = ""
    for number, line in enumerate(text.split("\n"), 1):
        if m := HEADER.match(line):
            table = m.group(1).replace('"', "")
        elif (m := ASSIGN.match(line)) and not line.startswith(" "):
            try:
                tomllib.loads(f"v ={m.group(2)}")
            except tomllib.TOMLDecodeError:
                continue  # a multi-line array: its first line alone is not a value
            out.append((f"{table}.{m.group(1)}", number, m.group(2)))
    return out


def test_the_default_config_loads_as_written() -> None:
    config.load(DEFAULT, env={})


def test_every_default_value_of_the_wrong_type_is_an_error_on_its_line(tmp_path: Path) -> None:
    text = DEFAULT.read_text()
    keys = _single_line_values(text)
    assert len(keys) > 100
    lines = text.split("\n")
    unreported = []
    for key, number, value in keys:
        # A string where anything else is expected ("8080" for a port, "true" for a switch), and a number
        # where a string is expected: strict types refuse both, never coerce.
        wrong = "1" if value.strip().startswith(('"', "'")) else '"1"'
        bad = lines.copy()
        bad[number - 1] = lines[number - 1].split("=", 1)[0] + "= " + wrong
        path = tmp_path / "bad.toml"
        path.write_text("\n".join(bad))
        try:
            config.load(path, env={})
        except config.ConfigError as err:
            if not any(line.startswith(f"{key} = ") and line.endswith(f"(line {number})") for line in err.lines):
                unreported.append((key, number, err.lines))
        else:
            unreported.append((key, number, "accepted"))
    assert not unreported, unreported


def test_an_integer_for_a_float_and_arrays_for_tuples_stay_valid() -> None:
    cfg = config.parse({"geometry": {"track_m": 1}, "phone": {"mount_rpy_deg": [0, 0, -90]},
                        "fusion": {"navsat": {"datum": [27.3, -82.5, 0]}}})
    assert cfg.geometry.track_m == 1.0 and isinstance(cfg.geometry.track_m, float)
    assert cfg.phone.mount_rpy_deg == (0.0, 0.0, -90.0)
    with pytest.raises(config.ConfigError, match=r"phone\.mount_rpy_deg\.1 = '0'"):
        config.parse({"phone": {"mount_rpy_deg": [0, "0", -90]}})
    with pytest.raises(config.ConfigError, match=r"record\.chunk_size_kb = 64\.5"):
        config.parse({"record": {"chunk_size_kb": 64.5}})
    with pytest.raises(config.ConfigError, match=r"sim\.noise = 1"):
        config.parse({"sim": {"noise": 1}})


def test_a_string_port_is_exit_2_naming_the_key_and_its_line(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('# mine\n[api]\nhost = "0.0.0.0"\nport = "8080"\n')
    proc = subprocess.run([sys.executable, "-m", "roverd", "config", "check", str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "config error: api.port = '8080': Input should be a valid integer (line 4)"


def test_a_check_across_keys_names_the_line_of_the_key_it_blames(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("arduino.sweep_max_deg = 20\n\narduino.sweep_min_deg = 100\n")
    with pytest.raises(config.ConfigError) as err:
        config.load(path, env={})
    assert err.value.lines[0].startswith("arduino: sweep_min_deg (100)")
    assert err.value.lines[0].endswith("(line 3)")
    mask = ", ".join(["false"] * 6 + ["true", "true"] + ["false"] * 3 + ["true"] + ["false"] * 3)
    path.write_text(f'[arduino]\nmotor_timeout_ms = 1000\n[fusion]\nlocal = "wheel"\nglobal = ""\n'
                    f'[fusion.configs.wheel.sensors.odom]\n'
                    f'source = "odom/wheel"\nkind = "odometry"\nsilent_after_s = 0.5\nconfig = [{mask}]\n')
    with pytest.raises(config.ConfigError) as err:
        config.load(path, env={})
    assert any("silent_after_s" in line and line.endswith("(line 9)") for line in err.value.lines), err.value.lines
