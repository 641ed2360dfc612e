"""Wire protocol benchmark: bytes per encoder update, decoder speed, fuzzing (crashes, false accepts), rates.

`run(quick)` returns named numbers. A pseudo-terminal ignores the baud rate, so the rate at 28,800 and
115,200 baud is computed from bytes per frame (8N1: 10 bits per byte), and the pty throughput, measured for
real through the kernel's tty layer with the real decoder, is reported separately.
"""

from __future__ import annotations

import os
import random
import statistics
import termios
import threading
import time
import tty

from roverd.protocol import wire

ROSSERIAL_BYTES_PER_UPDATE = 35  # the thesis's rosserial encoder message on the wire
BITS_PER_BYTE_8N1 = 10
BAUDS = (28_800, 115_200)

_FIELD_RANGES = {
    "B": (0, 0xFF),
    "H": (0, 0xFFFF),
    "h": (-0x8000, 0x7FFF),
    "I": (0, 0xFFFFFFFF),
    "i": (-(2**31), 2**31 - 1),
}


def _random_frame(rng: random.Random) -> wire.Frame:
    cls = rng.choice(wire.FRAME_CLASSES)
    return cls(*(rng.randint(*_FIELD_RANGES[code]) for _, _, code in wire.field_offsets(cls)))


def _encoder_stream(n_frames: int) -> bytes:
    rng = random.Random(1)
    parts = []
    for i in range(n_frames):
        left, right = rng.randint(-(2**31), 2**31 - 1), rng.randint(-(2**31), 2**31 - 1)
        frame = wire.Encoders(20 * i, left, right, i & 0xFF)
        parts.append(wire.encode(frame, i & 0xFF))
    return b"".join(parts)


def _decoder_frames_per_s(n_frames: int, runs: int, chunk_bytes: int) -> float:
    stream = _encoder_stream(n_frames)
    rates = []
    for _ in range(runs):
        dec = wire.FrameDecoder()
        got = 0
        t0 = time.perf_counter()
        for i in range(0, len(stream), chunk_bytes):
            got += len(dec.feed(stream[i : i + chunk_bytes]))
        elapsed = time.perf_counter() - t0
        if got != n_frames:
            raise AssertionError(f"decoder lost frames: {got} of {n_frames}")
        rates.append(n_frames / elapsed)
    return statistics.median(rates)


def _encoder_frames_per_s(n_frames: int, runs: int) -> float:
    frame = wire.Encoders(123456, -7890, 7890, 12)
    rates = []
    for _ in range(runs):
        t0 = time.perf_counter()
        for i in range(n_frames):
            wire.encode(frame, i & 0xFF)
        rates.append(n_frames / (time.perf_counter() - t0))
    return statistics.median(rates)


def _mutate(rng: random.Random, data: bytes, kind: str) -> tuple[bytes, list[wire.DecodedFrame]]:
    """A damaged copy of one encoded frame and the (frame, seq) inserted intact into it."""
    buf = bytearray(data)
    if kind == "bitflip":
        for _ in range(rng.randint(1, 8)):
            pos = rng.randrange(len(buf) * 8)
            buf[pos // 8] ^= 1 << (pos % 8)
        return bytes(buf), []
    if kind == "truncate":
        return bytes(buf[: rng.randrange(len(buf))]), []
    if kind == "byte_error":  # a byte lost, duplicated or replaced (UART overrun, noise)
        pos = rng.randrange(len(buf))
        op = rng.randrange(3)
        if op == 0:
            del buf[pos]
        elif op == 1:
            buf.insert(pos, buf[pos])
        else:
            buf[pos] = rng.randrange(256)
        return bytes(buf), []
    # insert: a complete valid frame lands inside this one (two writers, or a resync at the wrong place)
    inner = wire.DecodedFrame(_random_frame(rng), rng.randrange(256))
    pos = rng.randrange(1, len(buf))
    return bytes(buf[:pos]) + wire.encode(*inner) + bytes(buf[pos:]), [inner]


def _fuzz(n_trials: int, seed: int = 7) -> dict[str, float | int]:
    """Feed random and mutated frames; count crashes and accepted frames that differ from what was sent.

    A false accept is a decoded (frame, seq) equal neither to the original nor to a frame inserted into it;
    damage that leaves the original decodable (e.g. only its delimiter hit) is not one.
    """
    rng = random.Random(seed)
    dec = wire.FrameDecoder()
    kinds = ("bitflip", "truncate", "byte_error", "insert")
    crashes = 0
    counts = dict.fromkeys(("random", *kinds), 0)
    false_accepts = dict.fromkeys(("random", *kinds), 0)
    mutated = 0
    for trial in range(n_trials):
        sent = wire.DecodedFrame(_random_frame(rng), trial & 0xFF)
        original = wire.encode(*sent)
        if trial % 5 == 0:
            kind = "random"  # pure noise: nothing was sent, anything decoded is a false accept
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80)))
            allowed: list[wire.DecodedFrame] = []
        else:
            kind = kinds[trial % 4]
            data, allowed = _mutate(rng, original, kind)
            allowed.append(sent)
            mutated += data != original
        counts[kind] += 1
        try:
            # The leading 0x00 ends whatever the previous trial left behind; the trailing one ends this trial.
            got = dec.feed(b"\x00" + data + b"\x00")
        except Exception:  # noqa: BLE001 - counting crashes is the point of this benchmark
            crashes += 1
            continue
        for decoded in got:
            if decoded in allowed:
                allowed.remove(decoded)
            else:
                false_accepts[kind] += 1
    total_false = sum(false_accepts.values())
    out: dict[str, float | int] = {
        "fuzz_trials": n_trials,
        "fuzz_mutated_frames": mutated,
        "fuzz_crashes": crashes,
        "fuzz_false_accepts": total_false,
        "fuzz_false_accept_rate": total_false / max(1, mutated + counts["random"]),
    }
    for kind in counts:
        out[f"fuzz_false_accepts_{kind}"] = false_accepts[kind]
    for k, v in dec.errors.items():
        out[f"fuzz_rejected_{k.value}"] = v
    return out


def _pty_frames_per_s(n_frames: int) -> tuple[float, int]:
    """Encoder frames/s through a raw pty (writer thread -> tty -> reader + decoder), and frames lost."""
    master, slave = os.openpty()
    try:
        for fd in (master, slave):
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            attrs[4] = attrs[5] = termios.B115200  # ispeed, ospeed: recorded by the pty, not enforced
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        stream = _encoder_stream(n_frames)

        def write_all() -> None:
            view = memoryview(stream)
            while view:
                view = view[os.write(master, view[:4096]) :]

        writer = threading.Thread(target=write_all, daemon=True)
        dec = wire.FrameDecoder()
        got = 0
        t0 = time.perf_counter()
        writer.start()
        deadline = t0 + 30.0
        while got < n_frames and time.perf_counter() < deadline:
            got += len(dec.feed(os.read(slave, 4096)))
        elapsed = time.perf_counter() - t0
        writer.join(timeout=1.0)
        return got / elapsed, n_frames - got
    finally:
        os.close(slave)
        os.close(master)


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Measure the wire protocol: sizes, codec speed, fuzz robustness, link rates."""
    enc_bytes = len(wire.encode(wire.Encoders(0, 0, 0, 0), 0))
    out: dict[str, float | int | str] = {
        "encoder_update_bytes_on_wire": enc_bytes,
        "rosserial_update_bytes_on_wire": ROSSERIAL_BYTES_PER_UPDATE,
        "rosserial_to_roverd_bytes_ratio": round(ROSSERIAL_BYTES_PER_UPDATE / enc_bytes, 3),
    }
    default_load_bps = (
        50 * wire.wire_bytes(wire.FrameType.ENCODERS)
        + 10 * wire.wire_bytes(wire.FrameType.SONAR)
        + 1 * wire.wire_bytes(wire.FrameType.STATUS)
    )
    for baud in BAUDS:
        bytes_per_s = baud / BITS_PER_BYTE_8N1
        out[f"max_encoder_rate_hz_at_{baud}_baud"] = round(bytes_per_s / enc_bytes, 1)
        out[f"default_load_pct_at_{baud}_baud"] = round(100 * default_load_bps / bytes_per_s, 1)
    n_codec = 2_000 if quick else 20_000
    runs = 3 if quick else 7
    out["decoder_frames_per_s"] = round(_decoder_frames_per_s(n_codec, runs, chunk_bytes=64))
    out["decoder_frames_per_s_byte_at_a_time"] = round(_decoder_frames_per_s(n_codec // 10, runs, 1))
    out["encoder_frames_per_s"] = round(_encoder_frames_per_s(n_codec, runs))
    out.update(_fuzz(10_000 if quick else 1_000_000))
    pty_rate, pty_lost = _pty_frames_per_s(5_000 if quick else 50_000)
    out["pty_encoder_frames_per_s"] = round(pty_rate)
    out["pty_frames_lost"] = pty_lost
    out["pty_note"] = "pty ignores baud: throughput of tty layer + decoder, not a serial-line rate"
    return out


if __name__ == "__main__":
    for key, value in run(quick=True).items():
        print(f"{key:45} {value}")
