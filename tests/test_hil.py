"""Hardware-in-the-loop: the real firmware ELF in simavr, spoken to over its pty with roverd.protocol.wire.

The harness (firmware/sim/hil.c via roverd.hil) drives the encoder lines, measures the R/C pulses and answers
PING))) triggers; every time below is simulated time unless it is a wall-clock timeout.
"""

from __future__ import annotations

import os
import select
import time
from collections import deque
from collections.abc import Callable, Iterator

import pytest

from roverd import hil
from roverd.protocol import wire

pytestmark = [pytest.mark.hil]

WALL_TIMEOUT_S = 20.0  # generous: the simulation may run slower than real time on a busy machine
PULSE_TOL_US = 2.0
FRAME_PERIOD_S = 0.020


def _require_tools() -> None:
    missing = hil.missing_tools()
    if missing:
        message = f"missing tools: {', '.join(missing)} (installed by `make test` when run as root)"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)


@pytest.fixture(scope="module")
def built() -> None:
    _require_tools()
    hil.build(("all", "hil"))


class Device:
    """The host side of the serial link: raw pty, FrameDecoder, our own seq counter."""

    def __init__(self, path: str) -> None:
        self.fd = hil.open_pty_raw(path)
        self.decoder = wire.FrameDecoder(accept=wire.DEVICE_TO_HOST)
        self.seq = 0
        self.pending: deque[wire.DecodedFrame] = deque()

    def send(self, frame: wire.Frame) -> int:
        """Send a frame; returns the seq it carried."""
        seq = self.seq
        os.write(self.fd, wire.encode(frame, seq))
        self.seq = (self.seq + 1) & 0xFF
        return seq

    def send_raw(self, data: bytes) -> None:
        os.write(self.fd, data)

    def _next(self, timeout_s: float) -> wire.DecodedFrame | None:
        if not self.pending:
            ready, _, _ = select.select([self.fd], [], [], timeout_s)
            if ready:
                try:
                    self.pending.extend(self.decoder.feed(os.read(self.fd, 4096)))
                except BlockingIOError:
                    pass
        return self.pending.popleft() if self.pending else None

    def wait_for(
        self, pred: Callable[[wire.Frame], bool], what: str, timeout_s: float = WALL_TIMEOUT_S
    ) -> wire.DecodedFrame:
        """The next received frame satisfying pred; fails the test after timeout_s wall seconds."""
        deadline = time.monotonic() + timeout_s
        last: wire.Frame | None = None
        while time.monotonic() < deadline:
            decoded = self._next(0.05)
            if decoded is None:
                continue
            if pred(decoded.frame):
                return decoded
            last = decoded.frame
        pytest.fail(f"no {what} within {timeout_s} s (last frame: {last})")

    def close(self) -> None:
        os.close(self.fd)


@pytest.fixture
def rig(built: None) -> Iterator[tuple[hil.HilHarness, Device]]:
    harness = hil.HilHarness(realtime=False)
    device = Device(harness.pty_path)
    harness.go()
    try:
        yield harness, device
    finally:
        device.close()
        harness.stop()


def _is(cls: type) -> Callable[[wire.Frame], bool]:
    return lambda f: isinstance(f, cls)


def _set_config(device: Device, **changes: int) -> wire.ConfigAck:
    values = {**{k: getattr(wire.DEFAULT_CONFIG, k) for k in wire.CONFIG_LIMITS}, **changes}
    device.send(wire.Config(**values))
    ack = device.wait_for(_is(wire.ConfigAck), "CONFIG_ACK").frame
    assert isinstance(ack, wire.ConfigAck)
    return ack


def test_handshake(rig: tuple[hil.HilHarness, Device]) -> None:
    _, device = rig
    hello = device.wait_for(lambda f: True, "first frame").frame
    assert isinstance(hello, wire.Hello), "the first frame after boot must be HELLO"
    assert hello.protocol_version == wire.PROTOCOL_VERSION == 1
    assert (hello.fw_major, hello.fw_minor, hello.fw_patch) == (1, 0, 0)
    assert hello.reset_cause == wire.RESET_POWER_ON
    assert hello.build_id > 1_700_000_000  # seconds since the epoch of the build

    device.send(wire.HelloRequest())
    again = device.wait_for(_is(wire.Hello), "HELLO answer").frame
    assert isinstance(again, wire.Hello)
    assert again.build_id == hello.build_id
    assert again.reset_cause == wire.RESET_POWER_ON  # the boot cause, every time it is asked

    seq = device.send(wire.Heartbeat())
    ack = device.wait_for(_is(wire.HeartbeatAck), "HEARTBEAT_ACK").frame
    assert isinstance(ack, wire.HeartbeatAck)
    assert ack.echoed_seq == seq

    ack_cfg = _set_config(device, sweep_min_deg=200, sweep_max_deg=10, step_delay_ms=5, motor_timeout_ms=60000)
    assert (ack_cfg.sweep_min_deg, ack_cfg.sweep_max_deg) == (10, 180)  # clamped, then swapped
    assert ack_cfg.step_delay_ms == 30
    assert ack_cfg.motor_timeout_ms == 2000


@pytest.mark.parametrize(("rate_eps", "edges"), [(680, 1360), (20_000, 20_000)])
def test_encoder_counts_exact(rig: tuple[hil.HilHarness, Device], rate_eps: int, edges: int) -> None:
    harness, device = rig
    device.wait_for(_is(wire.Hello), "HELLO")
    harness.set_edges(rate_eps, -rate_eps, edges)  # left forward, right backward
    deadline = time.monotonic() + WALL_TIMEOUT_S
    while (counts := harness.edge_counts())[2]:
        assert time.monotonic() < deadline, "edge generator did not finish"
        time.sleep(0.02)
    assert counts[:2] == (edges, -edges)

    final = device.wait_for(
        lambda f: isinstance(f, wire.Encoders) and (f.left_ticks, f.right_ticks) == (edges, -edges),
        f"ENCODERS with exactly ({edges}, {-edges})",
    ).frame
    # and no stray counts afterwards
    for _ in range(3):
        later = device.wait_for(_is(wire.Encoders), "ENCODERS").frame
        assert isinstance(later, wire.Encoders) and isinstance(final, wire.Encoders)
        assert (later.left_ticks, later.right_ticks) == (edges, -edges)
        assert later.device_ms > final.device_ms
    status = device.wait_for(_is(wire.Status), "STATUS").frame
    assert isinstance(status, wire.Status)
    assert (status.loop_overruns, status.rx_overflows, status.rx_crc_errors) == (0, 0, 0)
    assert device.decoder.lost_frames == 0
    assert sum(device.decoder.errors.values()) == 0


def _run_edges(harness: hil.HilHarness, left_eps: float, right_eps: float, edges: int) -> tuple[int, int]:
    harness.set_edges(left_eps, right_eps, edges)
    deadline = time.monotonic() + WALL_TIMEOUT_S
    while (counts := harness.edge_counts())[2]:
        assert time.monotonic() < deadline, "edge generator did not finish"
        time.sleep(0.02)
    return counts[0], counts[1]


def test_encoder_reversals_exact(rig: tuple[hil.HilHarness, Device]) -> None:
    """The thesis table alone slips one count per reversal; the firmware must not."""
    harness, device = rig
    device.wait_for(_is(wire.Hello), "HELLO")
    for left_eps, edges in ((2000, 101), (-2000, 37), (2000, 1), (-2000, 1), (-2000, 10)):
        counts = _run_edges(harness, left_eps, -left_eps, edges)
    assert counts == (101 - 37 + 1 - 1 - 10, -(101 - 37 + 1 - 1 - 10))
    device.wait_for(
        lambda f: isinstance(f, wire.Encoders) and (f.left_ticks, f.right_ticks) == counts,
        f"ENCODERS with exactly {counts}",
    )


def test_encoder_isr_under_10_us(rig: tuple[hil.HilHarness, Device]) -> None:
    harness, device = rig
    device.wait_for(_is(wire.Hello), "HELLO")
    _run_edges(harness, 20_000, 20_000, 2000)
    stats = harness.isr_stats()
    assert stats.calls == 4000  # one interrupt per A edge per wheel
    assert stats.max_cycles < 160, f"encoder ISR {stats.max_cycles} cycles (budget 160 = 10 us)"


@pytest.mark.parametrize(("left", "right"), [(0, 0), (-1000, 1000), (250, -250), (1000, -1000), (5000, -5000), (-1, 1)])
def test_motor_pulse_widths(rig: tuple[hil.HilHarness, Device], left: int, right: int) -> None:
    harness, device = rig
    device.wait_for(_is(wire.Hello), "HELLO")
    _set_config(device, motor_timeout_ms=2000, sweep_min_deg=90, sweep_max_deg=90)
    seq = device.send(wire.Motor(left, right))
    acked = device.wait_for(lambda f: isinstance(f, wire.Encoders) and f.ack_seq == seq, "ack of MOTOR").frame
    assert isinstance(acked, wire.Encoders)
    t_ack_s = acked.device_ms * 1e-3
    harness.wait_sim_time(t_ack_s + 0.3)  # the servo reaches 90 deg at the next sweep step (<= 130 ms)

    want_left = wire.permille_to_pulse_us(left)
    want_right = wire.permille_to_pulse_us(right)
    for pin, want in ((5, want_left), (6, want_right), (9, 1500.0)):  # servo parked at 90 deg: 1500 us
        pulses = [w for t, w in harness.pulse_log(pin, 6) if t > t_ack_s + 0.15]
        assert len(pulses) >= 5
        worst = max(abs(w - want) for w in pulses)
        assert worst <= PULSE_TOL_US, f"pin {pin}: widths {pulses}, want {want} us"
    # the 20 ms frame
    rises = [t for t, _ in harness.pulse_log(5, 8)]
    periods = [b - a for a, b in zip(rises, rises[1:], strict=False)]
    assert all(abs(p - FRAME_PERIOD_S) < 2e-6 for p in periods)


def test_watchdog_goes_neutral(rig: tuple[hil.HilHarness, Device]) -> None:
    harness, device = rig
    harness.set_realtime(True)  # 20 Hz commands in wall time are then 20 Hz in simulated time
    device.wait_for(_is(wire.Hello), "HELLO")
    timeout_s = wire.CONFIG_LIMITS["motor_timeout_ms"].default * 1e-3
    for _ in range(8):
        device.send(wire.Motor(500, -500))
        time.sleep(0.05)
    t_last_s, _ = harness.last_rx()
    harness.set_realtime(False)
    harness.wait_sim_time(t_last_s + timeout_s + 0.2)

    for pin, driving in ((5, 1750.0), (6, 1250.0)):
        log = [(t - t_last_s, w) for t, w in harness.pulse_log(pin, 40)]
        # frames started after the last command took effect and before the timeout still drive
        live = [w for dt, w in log if FRAME_PERIOD_S < dt < timeout_s]
        assert live and all(abs(w - driving) <= PULSE_TOL_US for w in live), log
        neutral_at = [dt for dt, w in log if dt > 0 and abs(w - 1500.0) <= PULSE_TOL_US]
        assert neutral_at, f"pin {pin} never went neutral: {log}"
        first = neutral_at[0]
        assert first >= timeout_s, f"watchdog tripped early, {first * 1e3:.1f} ms after the last command"
        assert first <= timeout_s + FRAME_PERIOD_S, f"neutral only after {first * 1e3:.1f} ms"
        assert all(abs(w - 1500.0) <= PULSE_TOL_US for dt, w in log if dt >= first)

    status = device.wait_for(lambda f: isinstance(f, wire.Status) and f.watchdog_stops >= 1, "STATUS").frame
    assert isinstance(status, wire.Status)
    assert status.watchdog_stops == 1
    assert status.flags & wire.STATUS_FLAG_WATCHDOG


def test_heartbeat_does_not_feed_the_watchdog(rig: tuple[hil.HilHarness, Device]) -> None:
    harness, device = rig
    harness.set_realtime(True)
    device.wait_for(_is(wire.Hello), "HELLO")
    device.send(wire.Motor(800, 800))
    t_motor_s = harness.wait_sim_time(0.0)
    acks = 0
    while harness.sim_time_s() < t_motor_s + 0.5:
        seq = device.send(wire.Heartbeat())
        ack = device.wait_for(_is(wire.HeartbeatAck), "HEARTBEAT_ACK").frame
        acks += isinstance(ack, wire.HeartbeatAck) and ack.echoed_seq == seq
        time.sleep(0.04)
    assert acks >= 5
    assert any(abs(w - 1900.0) <= PULSE_TOL_US for _, w in harness.pulse_log(5, 60)), "MOTOR never drove"
    pulses = harness.pulses()
    assert abs(pulses.left_us - 1500.0) <= PULSE_TOL_US
    assert abs(pulses.right_us - 1500.0) <= PULSE_TOL_US
    status = device.wait_for(_is(wire.Status), "STATUS").frame
    assert isinstance(status, wire.Status)
    assert status.watchdog_stops == 1


@pytest.mark.parametrize("echo_us", [600, 5831, 17_000])
def test_sonar_echo_within_2_percent(rig: tuple[hil.HilHarness, Device], echo_us: int) -> None:
    harness, device = rig
    harness.set_echo(echo_us)
    device.wait_for(_is(wire.Hello), "HELLO")
    _set_config(device, step_delay_ms=30, step_deg=5)
    frames = [device.wait_for(_is(wire.Sonar), "SONAR").frame for _ in range(5)]
    sonar = [f for f in frames if isinstance(f, wire.Sonar)]
    for f in sonar:
        assert abs(f.echo_us - echo_us) <= 0.02 * echo_us, sonar
    angles = [f.angle_deg for f in sonar]
    assert all(b - a == 5 for a, b in zip(angles, angles[1:], strict=False)), angles  # one step per ping
    pings, trigger_us = harness.pings()
    assert pings >= 5
    assert 4.5 <= trigger_us <= 15.0  # the 5 us trigger (stretched at most by one interrupt)


@pytest.mark.parametrize("echo_us", [0, 19_000])
def test_sonar_no_echo_is_zero(rig: tuple[hil.HilHarness, Device], echo_us: int) -> None:
    harness, device = rig
    harness.set_echo(echo_us)  # 0: the line never rises; 19 ms: longer than the PING)))'s 18.5 ms "nothing"
    device.wait_for(_is(wire.Hello), "HELLO")
    frames = [device.wait_for(_is(wire.Sonar), "SONAR").frame for _ in range(3)]
    assert all(isinstance(f, wire.Sonar) and f.echo_us == 0 for f in frames), frames


def test_reset_mid_run_is_detected(rig: tuple[hil.HilHarness, Device]) -> None:
    harness, device = rig
    device.wait_for(_is(wire.Hello), "HELLO")
    harness.set_edges(5000, 3000, 500)
    device.wait_for(
        lambda f: isinstance(f, wire.Encoders) and (f.left_ticks, f.right_ticks) == (500, 500), "counts 500"
    )
    harness.reset_mcu()
    hello = device.wait_for(_is(wire.Hello), "HELLO after reset").frame
    assert isinstance(hello, wire.Hello)
    assert hello.reset_cause == wire.RESET_EXTERNAL
    after = device.wait_for(_is(wire.Encoders), "ENCODERS after reset").frame
    assert isinstance(after, wire.Encoders)
    assert (after.left_ticks, after.right_ticks) == (0, 0)
    assert after.device_ms < 100
    # and the encoders still count after the reset
    harness.set_edges(2000, -2000, 100)
    device.wait_for(
        lambda f: isinstance(f, wire.Encoders) and (f.left_ticks, f.right_ticks) == (100, -100), "counts after"
    )


def test_corrupt_input_is_counted_and_survived(rig: tuple[hil.HilHarness, Device]) -> None:
    _, device = rig
    device.wait_for(_is(wire.Hello), "HELLO")
    good = bytearray(wire.encode(wire.Motor(100, 100), 7))
    good[3] ^= 0x01  # one flipped bit: CRC error
    device.send_raw(bytes(good))
    device.send_raw(b"\x55" * 100 + b"\x00")  # no delimiter for 100 bytes: overflow
    seq = device.send(wire.Motor(0, 0))
    device.wait_for(lambda f: isinstance(f, wire.Encoders) and f.ack_seq == seq, "ack after garbage")
    status = device.wait_for(_is(wire.Status), "STATUS").frame
    assert isinstance(status, wire.Status)
    assert status.rx_crc_errors == 1
    assert status.rx_overflows == 1
    assert status.loop_overruns == 0
