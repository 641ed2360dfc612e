"""The config loader on hostile input: every float finite, any file or document a ConfigError, never a crash."""

from __future__ import annotations

import math
import subprocess
import sys
import types
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from roverd import config
from tests.daemon import ROOT

FUZZ = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "roverd", *args], cwd=ROOT, capture_output=True, text=True, timeout=60
    )


# --- every float is finite ------------------------------------------------------------------------------------


def _unwrap(ann: Any) -> Any:
    """The annotation without Optional and Annotated: float | None -> float."""
    while True:
        origin = typing.get_origin(ann)
        if origin is typing.Annotated:
            ann = typing.get_args(ann)[0]
        elif origin in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(ann) if a is not type(None)]
            if len(args) != 1:
                return ann
            ann = args[0]
        else:
            return ann


def float_positions(model: type[BaseModel], defaults: Any) -> Iterator[tuple[tuple[str | int, ...], Any]]:
    """(key path, container value to put there) for every float a config can hold, found from the model itself.

    A scalar float's position is its key; a tuple or list of floats gives one position per element (with the
    container built around it); models and named tables of models are walked (the named tables through a
    name the defaults have).
    """
    for name, field in model.model_fields.items():
        key = field.alias or name
        ann = _unwrap(field.annotation)
        default = getattr(defaults, name)
        origin, args = typing.get_origin(ann), typing.get_args(ann)
        if ann is float:
            yield (key,), None
        elif origin is tuple and args and all(_unwrap(a) is float for a in args):
            for i in range(len(args)):
                yield (key, i), [0.0] * len(args)
        elif origin is list and args and _unwrap(args[0]) is float:
            yield (key, 0), [0.0] * 15  # the covariance lists take 15 (diagonal) values
        elif isinstance(ann, type) and issubclass(ann, BaseModel):
            for path, box in float_positions(ann, default):
                yield (key, *path), box
        elif origin is dict and isinstance(_unwrap(args[1]), type) and issubclass(_unwrap(args[1]), BaseModel):
            first = next(iter(default))
            for path, box in float_positions(_unwrap(args[1]), default[first]):
                yield (key, first, *path), box


DEFAULTS = config.Config()
POSITIONS = list(float_positions(config.Config, DEFAULTS))


def test_the_walk_finds_the_floats_of_every_kind() -> None:
    keys = {".".join(str(p) for p in path) for path, _ in POSITIONS}
    assert {"drive.pid.ki", "drive.pid.kp", "drive.pid.kff", "drive.pid.kd", "sonar.mount_x_m",
            "fusion.navsat.datum.1", "phone.mount_rpy_deg.2", "fusion.navsat.antenna.x_m",
            "fusion.configs.wheel.sensors.odom.mounting.yaw_rad",
            "fusion.configs.wheel.process_noise_covariance.0", "geometry.left_ticks_per_m"} <= keys
    assert len(keys) > 100


def _with(path: tuple[str | int, ...], box: Any, value: float) -> dict[str, Any]:
    """The default config as a mapping with value at path (inside a fresh container when the path needs one)."""
    data = DEFAULTS.model_dump(by_alias=True, exclude_none=True)
    node: Any = data
    for part in path[:-1]:
        if isinstance(part, int):
            break
        if box is not None and part == path[-2] and not isinstance(node.get(part), list | tuple):
            node[part] = list(box)
        elif isinstance(node.get(part), tuple):
            node[part] = list(node[part])
        node = node.setdefault(part, {})
    node[path[-1]] = value
    return data


@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan])
def test_every_config_float_refuses_inf_and_nan_naming_the_key(value: float) -> None:
    for path, box in POSITIONS:
        key = ".".join(str(p) for p in path)
        with pytest.raises(config.ConfigError) as err:
            config.parse(_with(path, box, value))
        assert [line for line in err.value.lines if line.startswith(f"{key} = ")], (key, err.value.lines)
        assert all("finite" in line for line in err.value.lines), err.value.lines


def test_infinite_ki_is_exit_2_naming_key_and_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[drive]\nrate_hz = 50.0\n\n[drive.pid]\nkp = 1.0\nki = inf\n\n[sonar]\nmount_x_m = nan\n")
    proc = run_cli("config", "check", str(bad))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 2, lines
    assert lines[0].startswith("config error: drive.pid.ki = inf") and lines[0].endswith("(line 6)")
    assert lines[1].startswith("config error: sonar.mount_x_m = nan") and lines[1].endswith("(line 9)")


def test_run_and_check_with_a_bad_config_are_exit_2_with_the_lines_not_a_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[drive.pid]\nki = inf\n")
    proc = run_cli("run", "--config", str(bad))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip() == "config error: drive.pid.ki = inf: Input should be a finite number (line 2)"
    deep = tmp_path / "deep.toml"
    deep.write_bytes(b"x = " + b"[" * 5000 + b"]" * 5000)
    proc = run_cli("config", "check", str(deep))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "nested too deeply" in proc.stderr


def test_value_errors_carry_the_line_of_their_key(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('# a comment\n[geometry]\nwheel_diameter_m = -0.12\n\n[fusion.configs."my one"]\n'
                    'frequency_hz = 30.0\n[fusion.configs."my one".sensors.odom]\nsource = "odom/wheel"\n'
                    'kind = "imu"\nconfig = [true]\n[fusion.configs.other.sensors.odom]\nsource = "odom/wheel"\n'
                    'kind = "imu"\nconfig = [false, false, false, false, false, false, true, true, false,\n'
                    '  false, false, true, false, false, false]\n')
    with pytest.raises(config.ConfigError) as err:
        config.load(path, env={})
    # "KEY = VALUE: what is wrong", or "TABLE: what is wrong" for a check across its keys
    by_key = {line.split(" = ")[0].split(": ")[0]: line for line in err.value.lines}
    assert by_key["geometry.wheel_diameter_m"].endswith("(line 3)")
    assert by_key["fusion.configs.my one.sensors.odom.config"].endswith("(line 10)")
    # an error of a whole table (here: kind against source) points at the table's header
    assert by_key["fusion.configs.other.sensors.odom"].endswith("(line 11)")


# --- files that are not config files ----------------------------------------------------------------------------


@pytest.mark.parametrize(("content", "expected"), [
    (b"x = " + b"[" * 5000 + b"]" * 5000, "nested too deeply"),
    (b"[api]\nallowed_origins = " + b"[" * 600 + b"]" * 600, "nested too deeply"),
    (b"x = " + b"{a = " * 3000 + b"1" + b"}" * 3000, "nested too deeply"),
    (b"[api]\nport = " + b"9" * 5000, "(line 2)"),
    (b"[api]\n" + b"x" + b".a" * 200_000 + b" = 1\n", "line 2: a dotted key"),  # tomllib: O(n^2) memory
    (b"[api]\n\n[x" + b".a" * 400_000 + b"]\n", "line 3: a dotted key"),  # ... and O(n^2) time
    (b"y = {x" + b".a" * 400_000 + b" = 1}\n", "line 1: a dotted key"),
    (b'x = "' + b"a" * 1_000_000 + b"\n", "not valid TOML"),  # no quadratic search for those keys either
    (bytes(range(256)) * 8, "not UTF-8"),
    ('[api]\nhost = "café"\n'.encode("latin-1"), "line 2, column 12"),
    ("[api]\nport = 9000\n".encode("utf-16"), "UTF-16"),
    (b"\x00" * 100, "not valid TOML"),
])
def test_malformed_files_are_one_line_errors(tmp_path: Path, content: bytes, expected: str) -> None:
    path = tmp_path / "c.toml"
    path.write_bytes(content)
    with pytest.raises(config.ConfigError) as err:
        config.load(path, env={})
    assert len(err.value.lines) == 1 and expected in err.value.lines[0], err.value.lines
    assert len(err.value.lines[0]) < 400


def test_reading_is_capped_for_endless_and_huge_files(tmp_path: Path) -> None:
    with pytest.raises(config.ConfigError, match="longer than"):
        config.load("/dev/zero", env={})  # would read until memory runs out
    huge = tmp_path / "huge.toml"
    huge.write_bytes(b"# padding\n" * 200_000)
    with pytest.raises(config.ConfigError, match="longer than"):
        config.load(huge, env={})
    with pytest.raises(config.ConfigError, match="cannot read"):
        config.load(tmp_path, env={})  # a directory


def test_a_utf8_bom_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf[api]\nport = 9000\n")
    assert config.load(path, env={}).api.port == 9000


def test_a_huge_value_is_shown_shortened(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(f'[api]\nhost = 5\nport = "{"x" * 100_000}"\n[{"k" * 10_000}]\n')
    with pytest.raises(config.ConfigError) as err:
        config.load(path, env={})
    assert len(err.value.lines) == 3 and all(len(line) < 2000 for line in err.value.lines)


# --- properties: any input is a Config or a ConfigError with lines ----------------------------------------------


def _load_or_error(path: Path, content: bytes) -> config.Config | config.ConfigError:
    path.write_bytes(content)
    try:
        return config.load(path, env={})
    except config.ConfigError as err:
        error = err
    assert error.lines and all(isinstance(line, str) and line for line in error.lines)
    return error


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz") / "c.toml"


@FUZZ
@given(content=st.binary(max_size=2000))
def test_arbitrary_bytes_give_a_config_or_a_config_error(scratch: Path, content: bytes) -> None:
    _load_or_error(scratch, content)


@FUZZ
@given(text=st.text(alphabet=st.sampled_from('[]{}=."\'\n #,abc019_-+eEinfa\t'), max_size=300))
def test_arbitrary_toml_like_text_gives_a_config_or_a_config_error(scratch: Path, text: str) -> None:
    _load_or_error(scratch, text.encode())


# Keys the model has (so documents reach deep into validation) and keys it does not.
_SECTION_KEYS = sorted(config.Config.model_fields) + ["pid", "configs", "sensors", "mounting", "navsat", "x"]
_LEAF_KEYS = sorted({k for m in (config.PidConfig, config.SonarConfig, config.FusionFilterConfig,
                                 config.FusionSensorConfig, config.MountingConfig, config.NavsatConfig,
                                 config.ApiConfig, config.PhoneConfig) for k in m.model_fields} | {"global", "wat"})
_SCALARS = (st.integers(min_value=-(2**70), max_value=2**70) | st.floats() | st.booleans()
            | st.text(max_size=12) | st.datetimes())
_VALUES = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=16)
                       | st.dictionaries(st.sampled_from(_LEAF_KEYS) | st.text(max_size=5), inner, max_size=4),
                       max_leaves=30)
_DOCUMENTS = st.recursive(
    st.dictionaries(st.sampled_from(_LEAF_KEYS), _VALUES, max_size=5),
    lambda inner: st.dictionaries(st.sampled_from(_SECTION_KEYS + _LEAF_KEYS), inner | _VALUES, max_size=4),
    max_leaves=12,
)


@FUZZ
@given(document=_DOCUMENTS)
def test_arbitrary_toml_documents_give_a_config_or_a_config_error(scratch: Path, document: dict[str, Any]) -> None:
    _load_or_error(scratch, tomli_w.dumps(document).encode())


@FUZZ
@given(data=st.data())
def test_the_default_config_with_one_value_replaced_gives_a_config_or_a_config_error(
    scratch: Path, data: st.DataObject
) -> None:
    path, box = data.draw(st.sampled_from(POSITIONS))
    document = _with(path, box, 0.0)
    node: Any = document
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = data.draw(_VALUES)
    result = _load_or_error(scratch, tomli_w.dumps(document).encode())
    if isinstance(result, config.ConfigError):
        key = ".".join(str(p) for p in path[:2])
        # a value refused on its own starts its line; one refused by a check across keys is named in it
        assert any(line.startswith(key) or key in line for line in result.lines), result.lines
