"""firmware/src/protocol.h is generated from roverd/protocol/wire.py and must not drift from it."""

from __future__ import annotations

import re
import shutil
import struct
import subprocess
import sys
from binascii import crc_hqx
from pathlib import Path

import pytest

from roverd.protocol import gen_header, wire
from roverd.protocol.cobs import cobs_encode

ROOT = Path(__file__).resolve().parents[1]
HEADER = ROOT / "firmware" / "src" / "protocol.h"
REGEN = "python -m roverd.protocol.gen_header > firmware/src/protocol.h"


def _defines(text: str) -> dict[str, str]:
    return dict(re.findall(r"^#define (RP_\w+)\s+(\S+)", text, flags=re.M))


def test_committed_header_matches_generator() -> None:
    assert HEADER.read_text() == gen_header.render_header(), f"protocol.h is stale; run `{REGEN}`"


def test_module_entry_point_prints_the_header() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "roverd.protocol.gen_header"],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    assert out.stdout == gen_header.render_header()


def test_header_has_the_names_the_firmware_uses() -> None:
    defs = _defines(gen_header.render_header())
    assert defs["RP_PROTOCOL_VERSION"] == "1"
    assert defs["RP_MAX_FRAME"] == "64"
    assert int(defs["RP_CRC_INIT"], 16) == 0xFFFF
    for t in wire.FrameType:
        assert int(defs[f"RP_FRAME_{t.name}"], 16) == t
        assert int(defs[f"RP_LEN_{t.name}"]) == wire.PAYLOAD_BYTES[t]
    for field in (
        "SWEEP_MIN_DEG",
        "SWEEP_MAX_DEG",
        "STEP_DEG",
        "STEP_DELAY_MS",
        "ENCODER_RATE_HZ",
        "MOTOR_TIMEOUT_MS",
    ):
        lim = wire.CONFIG_LIMITS[field.lower()]
        got = tuple(int(defs[f"RP_CFG_{field}_{s}"]) for s in ("MIN", "MAX", "DEFAULT"))
        assert got == (lim.min, lim.max, lim.default)
    assert int(defs["RP_RESET_EXTERNAL"], 16) == 0x02
    assert int(defs["RP_STATUS_FLAG_WATCHDOG"], 16) == 0x01
    assert int(defs["RP_STATUS_FLAG_SWEEP"], 16) == 0x02


def test_offsets_follow_the_payload_layout() -> None:
    defs = _defines(gen_header.render_header())
    assert int(defs["RP_OFF_ENCODERS_LEFT_TICKS"]) == 4
    assert int(defs["RP_OFF_ENCODERS_ACK_SEQ"]) == 12
    assert int(defs["RP_OFF_SONAR_ECHO_US"]) == 5
    assert int(defs["RP_OFF_CONFIG_MOTOR_TIMEOUT_MS"]) == 6
    for cls in wire.FRAME_CLASSES:
        offsets = wire.field_offsets(cls)
        for name, off, _code in offsets:
            assert int(defs[f"RP_OFF_{cls.TYPE.name}_{name.upper()}"]) == off
        end = offsets[-1][1] + struct.calcsize("<" + offsets[-1][2]) if offsets else 0
        assert end == wire.PAYLOAD_BYTES[cls.TYPE]  # contiguous, nothing after the last field


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_header_packs_a_frame_the_python_decoder_accepts(tmp_path: Path) -> None:
    # Pack an ENCODERS payload in C with nothing but the header's macros, then decode it in Python.
    src = tmp_path / "pack.c"
    src.write_text(
        f'#include "{HEADER}"\n'
        "#include <stdio.h>\n#include <stdint.h>\n"
        "static void put32(uint8_t *p, uint32_t v)\n"
        "{ for (int i = 0; i < 4; i++) p[i] = (uint8_t)(v >> (8 * i)); }\n"
        "int main(void) {\n"
        "  uint8_t f[RP_HEADER_BYTES + RP_LEN_ENCODERS];\n"
        "  f[RP_OFF_HEADER] = RP_HEADER_BYTE(RP_FRAME_ENCODERS); f[RP_OFF_SEQ] = 42;\n"
        "  uint8_t *p = f + RP_OFF_PAYLOAD;\n"
        "  put32(p + RP_OFF_ENCODERS_DEVICE_MS, 123456u);\n"
        "  put32(p + RP_OFF_ENCODERS_LEFT_TICKS, (uint32_t)-77);\n"
        "  put32(p + RP_OFF_ENCODERS_RIGHT_TICKS, 99u);\n"
        "  p[RP_OFF_ENCODERS_ACK_SEQ] = 7;\n"
        '  for (unsigned i = 0; i < sizeof f; i++) printf("%02x", f[i]);\n'
        "  return 0;\n}\n"
    )
    exe = tmp_path / "pack"
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Werror", "-o", str(exe), str(src)], check=True)
    body = bytes.fromhex(subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout)
    raw = cobs_encode(body + crc_hqx(body, wire.CRC_INIT).to_bytes(2, "little"))
    assert wire.decode_frame(raw) == (wire.Encoders(123456, -77, 99, 7), 42)
