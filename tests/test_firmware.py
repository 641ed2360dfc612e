"""Firmware build and pure-C logic: sizes, the avr-gcc unit tests under simavr, and the same C compiled for the
host and checked against the Python codec (roverd.protocol.wire) with hypothesis."""

from __future__ import annotations

import ctypes
import dataclasses
import os
import re
import shutil
import struct
import subprocess
from binascii import crc_hqx
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd import hil
from roverd.protocol import cobs, wire

FW = hil.FIRMWARE_DIR
PURE_C = ["cobs.c", "crc16.c", "quad.c", "pulse.c", "logic.c"]
FLASH_LIMIT = 28 * 1024
SRAM_LIMIT = 1536
RX_FRAME, RX_ERR_OVERFLOW = 1, 4  # enum rx_result in firmware/src/logic.h


def _require(*tools: str) -> None:
    missing = [t for t in tools if shutil.which(t) is None]
    if missing:
        message = f"missing tools: {', '.join(missing)} (installed by `make test` when run as root)"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)


def _make(*targets: str) -> str:
    proc = subprocess.run(["make", "-C", str(FW), *targets], capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, f"make {targets} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


# --- on the AVR ------------------------------------------------------------------------------------------


def test_firmware_fits_the_uno() -> None:
    _require("avr-gcc", "avr-size", "make")
    out = _make("all")
    flash = re.search(r"flash: (\d+) bytes", out)
    sram = re.search(r"sram: (\d+) bytes", out)
    assert flash and sram, out
    assert 1000 < int(flash.group(1)) < FLASH_LIMIT
    assert 100 < int(sram.group(1)) < SRAM_LIMIT
    assert (FW / "build" / "roverd.hex").stat().st_size > 0


def test_unit_tests_pass_under_simavr() -> None:
    _require("avr-gcc", "simavr", "make")
    _make("build/test_firmware.elf")
    proc = subprocess.run(
        ["simavr", "-m", "atmega328p", "-f", "16000000", str(FW / "build" / "test_firmware.elf")],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    out = proc.stdout + proc.stderr  # simavr's exit code is 0 whatever happened: the line is the verdict
    m = re.search(r"TESTS: (\d+) passed, (\d+) failed", out)
    assert m, f"no result line from the firmware tests:\n{out}"
    fails = re.findall(r"FAIL test_main\.c:\d+[^\n.]*", out)
    assert int(m.group(2)) == 0, fails
    assert int(m.group(1)) >= 300  # every check ran (the file has ~360)


# --- the same C on the host, against the Python codec -------------------------------------------------------


class RxParser(ctypes.Structure):
    """struct rx_parser from firmware/src/logic.h."""

    _fields_ = [  # noqa: RUF012 - ctypes wants a class attribute
        ("buf", ctypes.c_uint8 * 64),
        ("len", ctypes.c_uint8),
        ("overflowed", ctypes.c_uint8),
        ("type", ctypes.c_uint8),
        ("seq", ctypes.c_uint8),
        ("payload_len", ctypes.c_uint8),
        ("payload", ctypes.c_uint8 * 15),
    ]


class RoverConfig(ctypes.Structure):
    """struct rover_config from firmware/src/logic.h."""

    _fields_ = [  # noqa: RUF012
        ("sweep_min_deg", ctypes.c_uint8),
        ("sweep_max_deg", ctypes.c_uint8),
        ("step_deg", ctypes.c_uint8),
        ("step_delay_ms", ctypes.c_uint16),
        ("encoder_rate_hz", ctypes.c_uint8),
        ("motor_timeout_ms", ctypes.c_uint16),
    ]


@pytest.fixture(scope="module")
def clib(tmp_path_factory: pytest.TempPathFactory) -> ctypes.CDLL:
    _require("gcc")
    so = Path(tmp_path_factory.mktemp("fw")) / "libroverd_fw.so"
    src = [str(FW / "src" / f) for f in PURE_C]
    subprocess.run(
        ["gcc", "-shared", "-fPIC", "-O1", "-std=gnu11", "-Wall", "-Werror", "-I", str(FW / "src"), "-o", str(so)]
        + src,
        check=True,
        capture_output=True,
        timeout=60,
    )
    lib = ctypes.CDLL(str(so))
    lib.cobs_encode.restype = ctypes.c_size_t
    lib.cobs_encode.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_char_p]
    lib.cobs_decode.restype = ctypes.c_int
    lib.cobs_decode.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_char_p]
    lib.crc16_update.restype = ctypes.c_uint16
    lib.crc16_update.argtypes = [ctypes.c_uint16, ctypes.c_char_p, ctypes.c_size_t]
    lib.frame_pack.restype = ctypes.c_uint8
    lib.frame_pack.argtypes = [ctypes.c_uint8, ctypes.c_uint8, ctypes.c_char_p, ctypes.c_uint8, ctypes.c_char_p]
    lib.rx_feed.restype = ctypes.c_int
    lib.rx_feed.argtypes = [ctypes.POINTER(RxParser), ctypes.c_uint8]
    lib.rx_init.argtypes = [ctypes.POINTER(RxParser)]
    lib.config_from_payload.argtypes = [ctypes.POINTER(RoverConfig), ctypes.c_char_p]
    lib.pulse_motor_ticks.restype = ctypes.c_uint16
    lib.pulse_motor_ticks.argtypes = [ctypes.c_int16]
    lib.pulse_servo_ticks.restype = ctypes.c_uint16
    lib.pulse_servo_ticks.argtypes = [ctypes.c_uint8]
    return lib


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_c_cobs_matches_python(clib: ctypes.CDLL, data: bytes) -> None:
    out = ctypes.create_string_buffer(len(data) + len(data) // 254 + 2)
    n = clib.cobs_encode(data, len(data), out)
    assert out.raw[:n] == cobs.cobs_encode(data)
    back = ctypes.create_string_buffer(max(n, 1))
    assert clib.cobs_decode(out.raw[:n], n, back) == len(data)
    assert back.raw[: len(data)] == data


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=80))
def test_c_cobs_decode_agrees_on_garbage(clib: ctypes.CDLL, raw: bytes) -> None:
    back = ctypes.create_string_buffer(len(raw))
    n = clib.cobs_decode(raw, len(raw), back)
    try:
        want = cobs.cobs_decode(raw)
    except cobs.CobsDecodeError:
        assert n == -1
    else:
        assert back.raw[:n] == want


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_c_crc_is_crc_hqx(clib: ctypes.CDLL, data: bytes) -> None:
    assert clib.crc16_update(0xFFFF, data, len(data)) == crc_hqx(data, 0xFFFF)


def test_c_crc_check_value(clib: ctypes.CDLL) -> None:
    assert clib.crc16_update(0xFFFF, b"123456789", 9) == 0x29B1


@settings(max_examples=200, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.integers(-(2**31), 2**31 - 1),
    st.integers(-(2**31), 2**31 - 1),
    st.integers(0, 255),
    st.integers(0, 255),
)
def test_c_frame_pack_is_wire_encode(
    clib: ctypes.CDLL, device_ms: int, left: int, right: int, ack: int, seq: int
) -> None:
    frame = wire.Encoders(device_ms, left, right, ack)
    payload = struct.pack(wire.Encoders.FORMAT, device_ms, left, right, ack)
    out = ctypes.create_string_buffer(64)
    n = clib.frame_pack(int(wire.FrameType.ENCODERS), seq, payload, len(payload), out)
    assert out.raw[:n] == wire.encode(frame, seq)
    assert n == 19  # the documented bytes on the wire per encoder update


_host_frames = st.one_of(
    st.builds(wire.Motor, st.integers(-32768, 32767), st.integers(-32768, 32767)),
    st.builds(
        wire.Config,
        st.integers(0, 255),
        st.integers(0, 255),
        st.integers(0, 255),
        st.integers(0, 65535),
        st.integers(0, 255),
        st.integers(0, 65535),
    ),
    st.builds(wire.Heartbeat),
    st.builds(wire.HelloRequest),
)


def _c_feed(clib: ctypes.CDLL, data: bytes) -> tuple[list[tuple[int, int, bytes]], int]:
    rx = RxParser()
    clib.rx_init(ctypes.byref(rx))
    frames: list[tuple[int, int, bytes]] = []
    overflows = 0
    for b in data:
        r = clib.rx_feed(ctypes.byref(rx), b)
        if r == RX_FRAME:
            frames.append((rx.type, rx.seq, bytes(rx.payload[: rx.payload_len])))
        overflows += r == RX_ERR_OVERFLOW
    return frames, overflows


@settings(max_examples=400, deadline=None)
@given(_host_frames, st.integers(0, 255), st.lists(st.integers(0, 200), max_size=3), st.binary(max_size=90))
def test_c_rx_parser_agrees_with_python_decoder(
    clib: ctypes.CDLL, frame: wire.Frame, seq: int, flips: list[int], junk: bytes
) -> None:
    """Valid, bit-flipped and junk input: the firmware accepts exactly what the Python decoder accepts."""
    good = bytearray(wire.encode(frame, seq))
    for f in flips:
        i = f % (len(good) - 1)  # keep the delimiter
        good[i] ^= 1 << (f % 8)
    data = junk + b"\x00" + bytes(good)
    decoder = wire.FrameDecoder(accept=wire.HOST_TO_DEVICE)
    py = decoder.feed(data)
    c_frames, c_overflows = _c_feed(clib, data)
    assert [(t, s) for t, s, _ in c_frames] == [(int(d.frame.TYPE), d.seq) for d in py]
    for (_, _, payload), d in zip(c_frames, py, strict=True):
        values = [getattr(d.frame, f.name) for f in dataclasses.fields(d.frame)]
        assert payload == struct.pack(type(d.frame).FORMAT, *values)
    assert c_overflows == decoder.errors[wire.ErrorKind.OVERFLOW]


@settings(max_examples=300, deadline=None)
@given(_host_frames.filter(lambda f: isinstance(f, wire.Config)))
def test_c_config_clamp_is_python_clamp(clib: ctypes.CDLL, cfg: wire.Config) -> None:
    payload = struct.pack(wire.Config.FORMAT, *(getattr(cfg, n) for n in wire.CONFIG_LIMITS))
    out = RoverConfig()
    clib.config_from_payload(ctypes.byref(out), payload)
    want = wire.clamp_config(cfg)
    assert {n: getattr(out, n) for n in wire.CONFIG_LIMITS} == {n: getattr(want, n) for n in wire.CONFIG_LIMITS}


def test_c_pulse_maths_is_python(clib: ctypes.CDLL) -> None:
    for cmd in range(-1200, 1201):
        assert clib.pulse_motor_ticks(cmd) / 2 == wire.permille_to_pulse_us(cmd)
    for deg in range(256):
        want_us = 750 + min(deg, 180) * 1500 / 180
        assert abs(clib.pulse_servo_ticks(deg) / 2 - want_us) <= 0.25  # rounded to the 0.5 us tick
