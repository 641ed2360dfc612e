"""Config: the annotated default file, errors that name the key, env override, show round trip."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
import typing
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from roverd import config
from tests.daemon import ROOT

DEFAULT = ROOT / "etc" / "roverd.toml"


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "roverd", *args], cwd=ROOT, capture_output=True, text=True, timeout=30
    )


def dotted_keys(model: type[BaseModel], prefix: str = "") -> list[str]:
    keys = []
    for name, field in model.model_fields.items():
        name = field.alias or name
        ann = field.annotation
        args = typing.get_args(ann)
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            keys += dotted_keys(ann, f"{prefix}{name}.")
        elif typing.get_origin(ann) is dict and isinstance(args[1], type) and issubclass(args[1], BaseModel):
            keys += dotted_keys(args[1], f"{prefix}{name}.<name>.")  # named tables, e.g. fusion.configs.<name>
        else:
            keys.append(prefix + name)
    return keys


def test_default_file_checks_ok() -> None:
    proc = run_cli("config", "check", str(DEFAULT))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith("ok")


def test_default_file_documents_every_key_and_equals_the_defaults() -> None:
    text = DEFAULT.read_text()
    for key in dotted_keys(config.Config):
        leaf = key.rsplit(".", 1)[-1]
        # Every key appears, set or commented out (optional keys whose default is "unset"); keys of named
        # tables (fusion configurations and their sensors) are documented once in the comment above them.
        documented = f"{leaf} =" in text or ("<name>" in key and re.search(rf"\b{leaf}\b", text))
        assert documented, f"etc/roverd.toml does not document {key}"
    assert config.load(DEFAULT) == config.Config()


def test_three_errors_three_lines_each_naming_its_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[geometry]\nwheel_diamter_m = 0.1\nwheel_diameter_m = -0.12\n[drive]\nrate_hz = "fast"\n')
    proc = run_cli("config", "check", str(bad))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 3, lines
    by_key = {line.split(" = ")[0].removeprefix("config error: "): line for line in lines}
    assert "unknown key" in by_key["geometry.wheel_diamter_m"] and "wheel_diameter_m" in by_key[
        "geometry.wheel_diamter_m"
    ]
    assert "-0.12" in by_key["geometry.wheel_diameter_m"] and "greater than 0" in by_key["geometry.wheel_diameter_m"]
    assert "'fast'" in by_key["drive.rate_hz"] and "number" in by_key["drive.rate_hz"]


def test_unknown_key_inside_a_named_table_lists_that_tables_keys() -> None:
    # fusion.configs.NAME.sensors.NAME.mounting: the names of configurations and sensors are steps, not keys
    text = ('[fusion.configs.wheel.sensors.odom]\nsource = "odom/wheel"\nkind = "odometry"\n'
            f"config = [{', '.join(['false'] * 6 + ['true'] + ['false'] * 8)}]\n"
            "[fusion.configs.wheel.sensors.odom.mounting]\nx_mm = 10\n")
    with pytest.raises(config.ConfigError) as err:
        config.parse(tomllib.loads(text), text)
    (line,) = err.value.lines
    assert line.startswith("fusion.configs.wheel.sensors.odom.mounting.x_mm = 10: unknown key"), line
    assert "(allowed here: pitch_rad, roll_rad, x_m, y_m, yaw_rad, z_m) (line 6)" in line, line


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"api": {"port": 70000}}, "api.port"),
        ({"arduino": {"sweep_min_deg": 120, "sweep_max_deg": 60}}, "arduino"),
        ({"arduino": {"baud": 12345}}, "arduino.baud"),
        ({"nonsense": {}}, "nonsense"),
        ({"drive": {"pid": {"kp": -1}}}, "drive.pid.kp"),
    ],
)
def test_invalid_values_are_rejected(data: dict[str, Any], key: str) -> None:
    with pytest.raises(config.ConfigError) as err:
        config.parse(data)
    assert err.value.lines and err.value.lines[0].startswith(key)


def test_config_is_frozen() -> None:
    cfg = config.Config()
    with pytest.raises(Exception, match="frozen"):
        cfg.api.port = 1  # type: ignore[misc]


def test_token_from_environment_and_hidden_in_show() -> None:
    cfg = config.load(None, env={"ROVERD_TOKEN": "s3cret"})
    assert cfg.api.token == "s3cret"
    assert "s3cret" not in config.to_toml(cfg)


def test_overrides_are_validated_like_the_file() -> None:
    with pytest.raises(config.ConfigError) as err:
        config.load(None, env={}, overrides={"api.port": -5})
    assert err.value.lines[0].startswith("api.port = -5")
    assert config.load(None, env={}, overrides={"api.port": 9000}).api.port == 9000


def test_show_prints_toml_that_loads_back_to_the_same_config(tmp_path: Path) -> None:
    custom = tmp_path / "c.toml"
    custom.write_text("[geometry]\nleft_ticks_per_m = 530.5\n[api]\nport = 9090\n")
    proc = run_cli("config", "show", str(custom))
    assert proc.returncode == 0, proc.stderr
    shown = tomllib.loads(proc.stdout)
    assert shown["api"]["port"] == 9090 and shown["geometry"]["left_ticks_per_m"] == 530.5
    assert config.parse(shown) == config.load(custom, env={})


def test_missing_and_malformed_files_are_errors_with_exit_2(tmp_path: Path) -> None:
    assert run_cli("config", "check", str(tmp_path / "nope.toml")).returncode == 2
    broken = tmp_path / "broken.toml"
    broken.write_text("[api\nport = 1\n")
    proc = run_cli("config", "check", str(broken))
    assert proc.returncode == 2 and "not valid TOML" in proc.stderr


def test_nominal_ticks_per_metre() -> None:
    geo = config.Config().geometry
    assert geo.ticks_per_m("left") == pytest.approx(200 / (3.141592653589793 * 0.1207))
    assert config.parse({"geometry": {"right_ticks_per_m": 531.0}}).geometry.ticks_per_m("right") == 531.0
