"""The Arduino's conversion without a serial port: what the link and a headless scenario both publish from frames."""

from __future__ import annotations

from typing import Any

import pytest

from roverd.bus import Bus
from roverd.config import ArduinoConfig, Config
from roverd.links.arduino_conversion import ArduinoConversion, LinkDown
from roverd.messages import ArduinoStatus, EncoderTicks, SonarEcho
from roverd.protocol import wire
from roverd.sim.arduino import BUILD_ID_SIM
from roverd.sim.headless import Silence, run_headless
from roverd.sim.scenarios import Scenario, Segment
from roverd.topics import ARDUINO_ENCODERS, ARDUINO_SONAR, ARDUINO_STATUS

INT32_MIN = -(2**31)


def _conversion(**config: Any) -> tuple[ArduinoConversion, dict[str, list[Any]]]:
    bus = Bus()
    got: dict[str, list[Any]] = {"encoders": [], "sonar": [], "status": []}
    bus.get(ARDUINO_ENCODERS).listen("test", got["encoders"].append)
    bus.get(ARDUINO_SONAR).listen("test", got["sonar"].append)
    bus.get(ARDUINO_STATUS).listen("test", got["status"].append)
    return ArduinoConversion(bus, ArduinoConfig(**config)), got


def _hello(cause: int = wire.RESET_POWER_ON, version: int = wire.PROTOCOL_VERSION) -> wire.Hello:
    return wire.Hello(version, 1, 2, 3, 0xABCD, cause)


def test_an_inverted_encoder_counts_forward_on_every_topic_and_wraps_like_int32() -> None:
    conv, got = _conversion(invert_right_encoder=True)
    conv.on_frame(wire.Encoders(20, 100, -250, 7), 0.02, in_handshake=False)
    conv.on_frame(wire.Encoders(40, 101, INT32_MIN, 8), 0.04, in_handshake=False)
    conv.on_frame(wire.Sonar(60, 90, 1200, 102, -260), 0.06, in_handshake=False)
    assert got["encoders"] == [EncoderTicks(t=0.02, device_ms=20, left_ticks=100, right_ticks=250, ack_seq=7),
                               EncoderTicks(t=0.04, device_ms=40, left_ticks=101, right_ticks=INT32_MIN, ack_seq=8)]
    assert got["sonar"] == [SonarEcho(t=0.06, device_ms=60, angle_deg=90, echo_us=1200, left_ticks=102,
                                      right_ticks=260)]
    assert conv.stats["frames"] == 3


def test_an_inverted_motor_is_negated_on_the_way_out_only() -> None:
    conv, _ = _conversion(invert_left_motor=True)
    assert conv.motor_out(0.5, 0.25) == (-0.5, 0.25)
    assert _conversion()[0].motor_out(0.5, 0.25) == (0.5, 0.25)


def test_session_events_hello_answer_reset_backstep_and_disconnect() -> None:
    conv, got = _conversion()
    conv.new_session()
    conv.hello_requested(10.0)
    conv.on_frame(_hello(), 10.1, in_handshake=True)  # the boot HELLO: connected
    conv.on_frame(_hello(cause=0), 10.2, in_handshake=True)  # the answer to the request: no event
    conv.on_frame(wire.Encoders(5000, 0, 0, 0), 11.0, in_handshake=False)
    conv.on_frame(wire.Encoders(4500, 0, 0, 0), 11.1, in_handshake=False)  # 0.5 s back: jitter, not a reset
    conv.on_frame(wire.Encoders(3000, 0, 0, 0), 11.2, in_handshake=False)  # 1.5 s back: the board reset
    conv.on_frame(_hello(cause=wire.RESET_BROWN_OUT), 20.0, in_handshake=False)  # unsolicited: a reset
    assert conv.link_lost(30.0) is True
    assert conv.link_lost(31.0) is False  # said once per session
    events = [(s.t, s.event, s.connected, s.firmware_version, s.reset_cause) for s in got["status"]]
    assert events == [(10.1, "hello", True, "1.2.3", wire.RESET_POWER_ON), (11.2, "reset", True, "", 0),
                      (20.0, "reset", True, "1.2.3", wire.RESET_BROWN_OUT), (30.0, "disconnected", False, "", 0)]
    assert conv.stats["resets"] == 2 and conv.stats["connected"] is False and conv.stats["firmware"] == "1.2.3"
    assert len(got["encoders"]) == 3


def test_another_protocol_version_ends_the_session_without_connecting() -> None:
    conv, got = _conversion()
    with pytest.raises(LinkDown, match="protocol"):
        conv.on_frame(_hello(version=wire.PROTOCOL_VERSION + 1), 1.0, in_handshake=True)
    assert got["status"] == [] and conv.stats["connected"] is False and conv.hello is None


def test_a_headless_silence_publishes_the_status_events_the_link_would() -> None:
    cfg = Config()
    statuses: list[ArduinoStatus] = []
    scenario = Scenario("straight", "0.3 m/s, then stop", (Segment(3.0, 0.3),))

    def watch(bus: Bus) -> None:
        bus.get(ARDUINO_STATUS).listen("test", statuses.append)

    run_headless(cfg, scenario, silence=Silence(1.0, 2.5, phone=False, reset=True), watch=watch)
    assert [s.event for s in statuses] == ["hello", "disconnected", "hello"]
    hello, lost, back = statuses
    assert hello.t < 0.05 and lost.t == pytest.approx(1.0 + cfg.arduino.stale_timeout_s, abs=0.01)
    assert back.t == pytest.approx(2.5, abs=0.01) and back.reset_cause == wire.RESET_POWER_ON
    for s in (hello, back):
        assert (s.connected, s.protocol_version, s.build_id) == (True, wire.PROTOCOL_VERSION, BUILD_ID_SIM)
    assert not lost.connected
