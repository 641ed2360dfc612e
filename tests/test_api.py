"""The HTTP/WebSocket API on the app factory: auth, validation, limits, WebSocket behaviour."""

from __future__ import annotations

import asyncio
import functools
import json
import time

import aiohttp
import pytest

from roverd.config import parse
from roverd.messages import FusedState, FusionStatus, WheelOdom
from roverd.topics import FUSION_GLOBAL, FUSION_LOCAL, FUSION_STATUS, ODOM_WHEEL
from tests.helpers import api_rig
from tests.helpers.api_rig import Rig

TOKEN = "test-token-123"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


make_rig = functools.partial(api_rig.make_rig, TOKEN)
rig = api_rig.rig_fixture(TOKEN)


async def test_everything_that_moves_needs_the_token(rig: Rig) -> None:
    c = rig.client
    for method, path, body in [("POST", "/api/cmd_vel", {"linear": 0.5, "angular": 0}),
                               ("POST", "/api/estop", {"engaged": False}), ("GET", "/api/state", None)]:
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}):
            resp = await c.request(method, path, json=body, headers=headers)
            assert resp.status == 401, (path, headers)
            err = await resp.json()
            assert err["error"] == "unauthorized" and "detail" in err
    # ?token= is accepted only for the WebSocket, not for commands.
    resp = await c.post(f"/api/cmd_vel?token={TOKEN}", json={"linear": 0.5, "angular": 0})
    assert resp.status == 401
    with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
        await c.ws_connect("/api/ws?token=nope")
    assert exc.value.status == 401
    assert rig.cmds.drain() == []


async def test_cmd_vel_is_published_for_the_drive_node(rig: Rig) -> None:
    resp = await rig.client.post("/api/cmd_vel", json={"linear": 0.4, "angular": -0.2}, headers=AUTH)
    assert resp.status == 200
    assert (await resp.json())["hold_s"] == 0.5
    [cmd] = rig.cmds.drain()
    assert (cmd.linear_mps, cmd.angular_rps, cmd.source) == (0.4, -0.2, "api")
    # No drive node consumes it in this rig: the state document does not claim teleop on the API's word.
    state = await (await rig.client.get("/api/state", headers=AUTH)).json()
    assert state["mode"] == "idle" and state["drive"] is None


async def test_mode_follows_what_the_drive_node_selected() -> None:
    async for rig in make_rig(drive=True):
        assert (await rig.client.post("/api/cmd_vel", json={"linear": 0.4, "angular": -0.2},
                                      headers=AUTH)).status == 200
        state = await (await rig.client.get("/api/state", headers=AUTH)).json()
        assert state["mode"] == "teleop"
        drive = state["drive"]
        assert (drive["mode"], drive["source"]) == ("teleop", "api")
        assert drive["request"] == {"linear_mps": 0.4, "angular_rps": -0.2}
        # No wheel odometry in this rig: the drive node holds the output at zero and says why.
        assert "odom_stale" in drive["holds"] and state["wheels"]["left"]["command"] == 0.0
        # The deadman (0.5 s) runs out: the mode follows the drive node back to idle within a period or two.
        await asyncio.sleep(0.5 + 0.1)
        state = await (await rig.client.get("/api/state", headers=AUTH)).json()
        assert state["mode"] == "idle" and state["drive"]["source"] == "none"
        assert "deadman" in state["drive"]["holds"] and state["safety"]["deadman_expired"] is True


@pytest.mark.parametrize(
    "body",
    [
        {"linear": "fast", "angular": 0},
        {"linear": 0.1},
        {"linear": 0.1, "angular": 0, "extra": 1},
        {"linear": 1e9, "angular": 0},
        {"linear": 0.1, "angular": float("nan")},
        [0.1, 0.2],
        None,
    ],
)
async def test_invalid_bodies_answer_422_and_move_nothing(rig: Rig, body: object) -> None:
    data = json.dumps(body, allow_nan=True)
    resp = await rig.client.post("/api/cmd_vel", data=data, headers={**AUTH, "Content-Type": "application/json"})
    assert resp.status == 422
    err = await resp.json()
    assert err["error"] in ("invalid_body", "invalid_json") and err["detail"]
    assert rig.cmds.drain() == []


async def test_malformed_json_and_oversized_bodies(rig: Rig) -> None:
    resp = await rig.client.post("/api/cmd_vel", data=b"{linear: 1", headers=AUTH)
    assert resp.status == 422 and (await resp.json())["error"] == "invalid_json"
    resp = await rig.client.post("/api/cmd_vel", data=b" " * 10_000 + b"{}", headers=AUTH)
    assert resp.status == 413
    assert (await resp.json())["error"] == "body_too_large"
    assert rig.cmds.drain() == []


async def test_estop_latches_and_blocks_motion_until_released(rig: Rig) -> None:
    c = rig.client
    assert (await c.post("/api/estop", json={"engaged": True}, headers=AUTH)).status == 200
    state = await (await c.get("/api/state", headers=AUTH)).json()
    assert state["mode"] == "estop" and state["safety"]["estop"] is True
    resp = await c.post("/api/cmd_vel", json={"linear": 0.3, "angular": 0}, headers=AUTH)
    assert resp.status == 409
    assert (await c.post("/api/estop", json={"engaged": "yes"}, headers=AUTH)).status == 422
    assert rig.runtime.safety is not None and rig.runtime.safety.estop  # still latched
    assert (await c.post("/api/estop", json={"engaged": False}, headers=AUTH)).status == 200
    assert not rig.runtime.safety.estop
    assert (await c.post("/api/cmd_vel", json={"linear": 0.3, "angular": 0}, headers=AUTH)).status == 200


async def test_rate_limit_answers_429() -> None:
    async for rig in make_rig(parse({"api": {"token": TOKEN, "cmd_rate_limit_hz": 5}})):
        codes = [(await rig.client.post("/api/cmd_vel", json={"linear": 0.1, "angular": 0}, headers=AUTH)).status
                 for _ in range(12)]
        assert codes.count(200) <= 6 and 429 in codes
        assert len(rig.cmds.drain()) == codes.count(200)


async def test_commands_refused_while_shutting_down(rig: Rig) -> None:
    rig.runtime.accepting_commands = False
    resp = await rig.client.post("/api/cmd_vel", json={"linear": 0.1, "angular": 0}, headers=AUTH)
    assert resp.status == 503
    assert rig.cmds.drain() == []


async def test_websocket_foreign_origin_refused_own_origin_accepted(rig: Rig) -> None:
    c = rig.client
    with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
        await c.ws_connect(f"/api/ws?token={TOKEN}", headers={"Origin": "http://evil.example"})
    assert exc.value.status == 403
    own = f"http://{c.host}:{c.port}"
    ws = await c.ws_connect(f"/api/ws?token={TOKEN}", headers={"Origin": own})
    msg = await ws.receive_json(timeout=2)
    assert msg["type"] == "state"
    await ws.close()


async def test_state_map_says_whether_its_heading_is_aligned(rig: Rig) -> None:
    rig.bus.get(FUSION_GLOBAL).publish(FusedState(
        t=time.monotonic(), frame="map", config="wheel+imu+gps", x_m=3.0, y_m=1.0, z_m=0, yaw_rad=0.3, vx_mps=0.2,
        vy_mps=0, vyaw_rps=0.1, cov_xy=((4.0, 0.0), (0.0, 4.0)), var_yaw=0.001, lat_deg=42.0, lon_deg=-71.0,
        aligned=False, heading_offset_rad=-2.1642))
    r = await rig.client.get("/api/state", headers={"Authorization": f"Bearer {TOKEN}"})
    doc = (await r.json())["map"]
    assert doc["aligned"] is False and doc["heading_offset_rad"] == -2.1642


async def test_websocket_streams_state_at_the_configured_rate(rig: Rig) -> None:
    rig.bus.get(FUSION_LOCAL).publish(FusedState(
        t=time.monotonic(), frame="odom", config="wheel+imu", x_m=1.5, y_m=-2.0, z_m=0, yaw_rad=0.3, vx_mps=0.2,
        vy_mps=0, vyaw_rps=0.1, cov_xy=((0.01, 0.0), (0.0, 0.02)), var_yaw=0.001))
    ws = await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
    started = time.monotonic()
    states = []
    while time.monotonic() - started < 1.0:
        states.append(await ws.receive_json(timeout=2))
    await ws.close()
    assert 15 <= len(states) <= 24, len(states)  # 20 Hz by default
    doc = states[-1]
    assert doc["odom"]["x"] == 1.5 and doc["odom"]["cov_xy"] == [[0.01, 0.0], [0.0, 0.02]]
    assert doc["odom"]["stale"] is False and doc["odom"]["silent"] == []
    for key in ("t", "mode", "odom", "map", "wheels", "sonar", "links", "gps", "safety"):
        assert key in doc
    assert doc["links"]["arduino"]["connected"] is False and doc["links"]["phone"]["imu_samples"] == 0


async def test_websocket_teleop_estop_and_bad_messages(rig: Rig) -> None:
    ws = await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
    await ws.send_json({"type": "cmd_vel", "linear": 0.3, "angular": 0.5})
    await ws.send_str("not json")
    await ws.send_json({"type": "cmd_vel", "linear": "x", "angular": 0})
    await ws.send_json({"type": "selfdestruct"})
    errors = []
    while len(errors) < 3:
        msg = await ws.receive_json(timeout=2)
        if msg["type"] == "error":
            errors.append(msg)
    assert all(e["error"] == "invalid_message" for e in errors)
    await ws.send_json({"type": "estop", "engaged": True})
    await asyncio.sleep(0.05)
    assert rig.runtime.safety is not None and rig.runtime.safety.estop
    cmds = rig.cmds.drain()
    assert [(c.linear_mps, c.angular_rps, c.source) for c in cmds] == [(0.3, 0.5, "ws")]
    await ws.close()


async def test_teleop_client_that_disconnects_publishes_a_stop(rig: Rig) -> None:
    ws = await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
    await ws.send_json({"type": "cmd_vel", "linear": 0.5, "angular": 0})
    await asyncio.sleep(0.05)
    await ws.close()
    await asyncio.sleep(0.1)
    cmds = rig.cmds.drain()
    assert cmds[0].linear_mps == 0.5 and cmds[-1].linear_mps == 0.0 and cmds[-1].source == "ws"


async def test_slow_client_does_not_slow_a_fast_one(rig: Rig) -> None:
    # The slow client never reads; the fast one must still get ~20 Hz.
    slow = await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
    fast = await rig.client.ws_connect(f"/api/ws?token={TOKEN}")
    got = 0
    started = time.monotonic()
    while time.monotonic() - started < 1.0:
        await fast.receive_json(timeout=2)
        got += 1
    assert got >= 15
    await slow.close()
    await fast.close()


async def test_openapi_document_describes_every_endpoint(rig: Rig) -> None:
    doc = await (await rig.client.get("/api/openapi.json")).json()
    assert doc["openapi"].startswith("3.")
    for path in ("/api/health", "/api/state", "/api/cmd_vel", "/api/estop", "/api/ws", "/metrics"):
        assert path in doc["paths"]
    schema = doc["components"]["schemas"]["CmdVelBody"]
    assert set(schema["required"]) == {"linear", "angular"}


async def test_unknown_paths_answer_json_404(rig: Rig) -> None:
    resp = await rig.client.get("/api/nope")
    assert resp.status == 404 and (await resp.json())["error"] == "not_found"
    resp = await rig.client.get("/../../etc/passwd.js")
    assert resp.status == 404


async def test_state_falls_back_to_wheel_odometry(rig: Rig) -> None:
    rig.bus.get(ODOM_WHEEL).publish(WheelOdom(t=time.monotonic(), x_m=2.0, y_m=0.5, yaw_rad=0.1, vx_mps=0.3,
                                              vyaw_rps=0.0, var_vx=1e-3, var_vyaw=1e-3, left_mps=0.29,
                                              right_mps=0.31, pose_cov=(0.1, 0, 0, 0, 0.2, 0, 0, 0, 0.05)))
    doc = await (await rig.client.get("/api/state", headers=AUTH)).json()
    assert doc["odom"]["x"] == 2.0 and doc["odom"]["cov_xy"] == [[0.1, 0.0], [0.0, 0.2]]
    assert doc["wheels"]["left"]["measured_mps"] == 0.29


async def test_state_has_the_fusion_counts_and_rejection_warnings(rig: Rig) -> None:
    doc = await (await rig.client.get("/api/state", headers=AUTH)).json()
    assert doc["fusion"]["sensors"] == {} and doc["fusion"]["warnings"] == []  # nothing fused yet
    rig.bus.get(FUSION_STATUS).publish(FusionStatus(
        t=time.monotonic(), configs=("wheel+imu", "wheel+imu", "wheel+imu+gps", "wheel+imu+gps", "wheel+imu+gps"),
        sensors=("odom", "imu", "odom", "imu", "gps"), fused=(500, 480, 500, 480, 3),
        rejected=(0, 1, 0, 1, 25), rejected_streak_s=(0.0, 0.0, 0.0, 0.0, 10.4),
        warnings=("gps: 25 fixes rejected in a row",)))
    await asyncio.sleep(0.1)  # the document is rebuilt at most at the push rate
    doc = await (await rig.client.get("/api/state", headers=AUTH)).json()
    fusion = doc["fusion"]
    assert fusion["config"] == "wheel+imu+gps"
    assert fusion["sensors"] == {"odom": {"fused": 500, "rejected": 0, "rejected_streak_s": 0.0},
                                 "imu": {"fused": 480, "rejected": 1, "rejected_streak_s": 0.0},
                                 "gps": {"fused": 3, "rejected": 25, "rejected_streak_s": 10.4}}
    assert fusion["warnings"] == ["gps: 25 fixes rejected in a row"]
    assert fusion["local"] == {"config": "wheel+imu", "sensors": {
        "odom": {"fused": 500, "rejected": 0, "rejected_streak_s": 0.0},
        "imu": {"fused": 480, "rejected": 1, "rejected_streak_s": 0.0}}}
    assert "gps_model" not in fusion  # nothing learned to report yet


async def test_record_toggle_starts_and_stops_a_recording(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from roverd.record.reader import read_log
    from roverd.record.writer import Recorder
    from roverd.topics import ALL

    async for rig in make_rig(parse({"api": {"token": TOKEN}, "record": {"directory": str(tmp_path)}})):
        rec = Recorder(rig.bus, list(ALL), poll_s=0.02)
        rig.runtime.recorder = rec
        task = asyncio.create_task(rec.run())
        c = rig.client
        assert (await (await c.get("/api/record", headers=AUTH)).json())["recording"] is False
        evil = await c.post("/api/record", json={"recording": True, "name": "../evil.mcap"}, headers=AUTH)
        assert evil.status == 422
        resp = await c.post("/api/record", json={"recording": True, "name": "drive1.mcap"}, headers=AUTH)
        assert resp.status == 200 and (await resp.json())["recording"] is True
        for _ in range(5):
            await c.post("/api/cmd_vel", json={"linear": 0.2, "angular": 0}, headers=AUTH)
        await asyncio.sleep(0.1)
        status = await (await c.post("/api/record", json={"recording": False}, headers=AUTH)).json()
        assert status["recording"] is False
        rec.close()
        await asyncio.wait_for(task, 2)
        cmds = [m for topic, m in read_log(tmp_path / "drive1.mcap") if topic == "cmd/vel"]
        assert len(cmds) == 5 and cmds[0].linear_mps == 0.2
        assert (await c.post("/api/record", json={"recording": True}, headers={})).status == 401
