"""The state document (DESIGN.md contract) built from the latest message of each topic.

Topics keep their last message (`Topic.last`), so building the document reads no queues and holds no state of
its own. Every fact comes from a topic: the mode from what the drive node selected (`drive/status`), the safety
flags from `safety/state`, link health from `link/arduino` and `link/phone`. So a recording's topics give the
same document as the live bus. It is built at most once per push period and shared by every WebSocket client.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from roverd.bus import Bus
from roverd.messages import (
    ArduinoHealth,
    DriveStatus,
    FusedState,
    FusionStatus,
    HostPower,
    PhoneHealth,
    SafetyState,
    SonarScan,
    WheelOdom,
)
from roverd.nodes.drive import ODOM_STALE_S
from roverd.runtime import Runtime
from roverd.topics import (
    DRIVE_STATUS,
    FUSION_GLOBAL,
    FUSION_LOCAL,
    FUSION_STATUS,
    HOST_POWER,
    LINK_ARDUINO,
    LINK_PHONE,
    MOTOR_CMD,
    ODOM_WHEEL,
    PHONE_GPS,
    SAFETY_STATE,
    SIM_TRUTH,
    SONAR_RANGE,
    SONAR_SCAN,
    WHEEL_TARGETS,
)

ARDUINO_DEFAULTS = {"connected": False, "frames": 0, "crc_errors": 0}
PHONE_DEFAULTS = {"connected": False, "imu_samples": 0, "gps_fixes": 0, "rejected": 0, "problem": None,
                  "orientation_source": None}

# What anyone may learn about a link without the token (GET /api/health, /metrics): whether it is up, and
# counters of its health. Device paths, URLs (which may carry credentials), versions and the last motor command
# stay behind the token, in the state document.
PUBLIC_LINK_FLAGS = ("connected", "configured")
PUBLIC_LINK_COUNTERS = ("frames", "crc_errors", "decode_errors", "lost_frames", "reconnects", "resets",
                        "imu_samples", "gps_fixes", "rejected")


def _num(x: float | None, digits: int = 4) -> float | None:
    """A JSON-safe rounded number: NaN and inf become None (JSON has neither)."""
    if x is None or not math.isfinite(x):
        return None
    return round(x, digits)


def _cov(m: tuple[tuple[float, float], tuple[float, float]]) -> list[list[float | None]]:
    return [[_num(m[0][0], 6), _num(m[0][1], 6)], [_num(m[1][0], 6), _num(m[1][1], 6)]]


def _odom_block(fused: FusedState | None, wheel: WheelOdom | None, now: float) -> dict[str, Any]:
    if fused is not None:
        return {"x": _num(fused.x_m), "y": _num(fused.y_m), "yaw": _num(fused.yaw_rad), "vx": _num(fused.vx_mps),
                "vyaw": _num(fused.vyaw_rps), "cov_xy": _cov(fused.cov_xy), "var_yaw": _num(fused.var_yaw, 6),
                "stale": fused.stale, "silent": list(fused.silent)}
    if wheel is not None:
        p = wheel.pose_cov
        # raw wheel odometry: stale when the drive node would no longer trust it either
        stale = now - wheel.t > ODOM_STALE_S
        return {"x": _num(wheel.x_m), "y": _num(wheel.y_m), "yaw": _num(wheel.yaw_rad), "vx": _num(wheel.vx_mps),
                "vyaw": _num(wheel.vyaw_rps), "cov_xy": _cov(((p[0], p[1]), (p[3], p[4]))),
                "var_yaw": _num(p[8], 6), "stale": stale, "silent": []}
    return {"x": 0.0, "y": 0.0, "yaw": 0.0, "vx": 0.0, "vyaw": 0.0, "cov_xy": [[0.0, 0.0], [0.0, 0.0]],
            "var_yaw": 0.0, "stale": True, "silent": []}


def _fusion_block(status: FusionStatus | None, glob: str, local: str) -> dict[str, Any]:
    """Per sensor counts of the global configuration (the local one's without it), its local one's, warnings."""
    per: dict[str, dict[str, dict[str, Any]]] = {}
    if status is not None:
        for config, sensor, fused, rejected, streak_s in zip(status.configs, status.sensors, status.fused,
                                                             status.rejected, status.rejected_streak_s, strict=True):
            per.setdefault(config, {})[sensor] = {"fused": fused, "rejected": rejected,
                                                  "rejected_streak_s": _num(streak_s, 2)}
    main = glob if glob in per else local
    out: dict[str, Any] = {"config": main, "sensors": per.get(main, {}),
                           "warnings": list(dict.fromkeys(status.warnings)) if status is not None else [],
                           "reseeds": status.reseeds if status is not None else 0}
    if main != local:
        out["local"] = {"config": local, "sensors": per.get(local, {})}
    # the learned GPS error model of the main configuration, once it has one
    model = next((m for m in status.gps_models if m[0] == main), None) if status is not None else None
    if model is not None:
        out["gps_model"] = {"white_sigma_m": _num(model[1], 3), "bias_sigma_m": _num(model[2], 3),
                            "tau_s": _num(model[3], 1) if math.isfinite(model[3]) else None, "fixes": model[4]}
    return out


def public_link(info: dict[str, Any]) -> dict[str, Any]:
    """The non-sensitive part of one link's statistics: its flags as bools and its health counters."""
    out: dict[str, Any] = {k: bool(info[k]) for k in PUBLIC_LINK_FLAGS if k in info}
    out.update({k: info[k] for k in PUBLIC_LINK_COUNTERS
                if isinstance(info.get(k), int) and not isinstance(info.get(k), bool)})
    out.setdefault("connected", False)
    # The phone's problem line names what the app refused or lacks, never an address: a monitor and
    # `roverd doctor` read it without the token.
    if isinstance(info.get("problem"), str):
        out["problem"] = info["problem"]
    return out


class _ScanPoints:
    """The last scan's JSON-ready points, kept with the message they were made from.

    A scan holds up to one point per sweep step (181 at 1 degree) and changes at the ping rate (about 10 Hz),
    while the document is built at up to 30 Hz: the rounding is done once per scan message. Messages are frozen,
    so the same object has the same points; the object itself is kept (not its id, which a new one may reuse).
    """

    def __init__(self) -> None:
        self._scan: SonarScan | None = None
        self._points: list[list[float | None]] = []

    def __call__(self, scan: SonarScan) -> list[list[float | None]]:
        if scan is not self._scan:
            self._points = [[_num(b), _num(r)] for b, r, _t in scan.points if math.isfinite(r)]
            self._scan = scan
        return list(self._points)  # a list of its own per document; the [bearing, range] pairs are shared


_scan_points = _ScanPoints()


_VIEW_FIELDS: dict[type, tuple[str, ...]] = {}  # a health message type's field names but its stamp, in order


def _view_fields(kind: type[ArduinoHealth | PhoneHealth]) -> tuple[str, ...]:
    names = _VIEW_FIELDS.get(kind)
    if names is None:
        names = _VIEW_FIELDS[kind] = tuple(f.name for f in dataclasses.fields(kind) if f.name != "t")
    return names


def link_view(health: ArduinoHealth | PhoneHealth) -> dict[str, Any]:
    """One link's health message as the state document's JSON-ready dict (everything but its stamp)."""
    out = {name: getattr(health, name) for name in _view_fields(type(health))}
    if isinstance(health, PhoneHealth):
        out["streams"] = dict(health.streams)
        for key in ("clock_jitter_p50_ms", "clock_jitter_p99_ms", "clock_skew_ppm"):
            out[key] = _num(out[key], 2)
    elif health.last_motor is not None:
        out["last_motor"] = list(health.last_motor)
    return out


def links_by_name(bus: Bus) -> dict[str, ArduinoHealth | PhoneHealth]:
    """The last health message of each link that has published one (the links this daemon runs)."""
    last: dict[str, ArduinoHealth | PhoneHealth | None] = {"arduino": bus.get(LINK_ARDUINO).last,
                                                           "phone": bus.get(LINK_PHONE).last}
    return {name: health for name, health in last.items() if health is not None}


def public_links(bus: Bus) -> dict[str, dict[str, Any]]:
    """Both links of the health contract; one the daemon does not run is reported as not configured."""
    links = links_by_name(bus)
    return {name: public_link(link_view(links[name])) if name in links else {"connected": False, "configured": False}
            for name in ("arduino", "phone")}


def mode(drive: DriveStatus | None, safety: SafetyState | None) -> str:
    """The state document's mode: estop while the e-stop is latched, else what the drive node drives.

    The drive node still holds the rover for the one period in which a release happens (`drive.holds` says
    "estop" then); the mode follows the latch, so a released e-stop reads idle at once, as the rover is.
    Without a `safety/state` (a recording made without one) the drive node's own word is taken.
    """
    if safety is not None:
        if safety.estop:
            return "estop"
    elif drive is not None and drive.mode == "estop":
        return "estop"
    return "teleop" if drive is not None and drive.mode == "teleop" else "idle"


def _drive_block(drive: DriveStatus | None) -> dict[str, Any] | None:
    if drive is None:
        return None
    return {"mode": drive.mode, "source": drive.source, "holds": list(drive.holds),
            "request": {"linear_mps": _num(drive.linear_mps), "angular_rps": _num(drive.angular_rps)},
            "limits": {"max_linear_mps": _num(drive.max_linear_mps), "max_angular_rps": _num(drive.max_angular_rps),
                       "max_forward_mps": _num(drive.max_forward_mps)}}


HOST_POWER_STALE_S = 60.0  # several missed readings (the monitor reads every 10 s by default): not known now


def _host_block(power: HostPower | None, now: float, warn_pct: float) -> dict[str, Any]:
    """The computer roverd runs on: its battery level (null: none, or not read lately), its charger, and whether
    the level is below host.battery_warn_pct off the charger (the daemon's warning, the page's red)."""
    if power is None or now - power.t > HOST_POWER_STALE_S:
        return {"battery_pct": None, "charging": None, "on_mains": None, "low": False}
    low = power.battery_pct < warn_pct and power.charging is not True
    return {"battery_pct": _num(power.battery_pct, 1), "charging": power.charging, "on_mains": power.on_mains,
            "low": low}


def build_state(bus: Bus, runtime: Runtime) -> dict[str, Any]:
    """The state document as a JSON-ready dict."""
    local = bus.get(FUSION_LOCAL).last
    glob = bus.get(FUSION_GLOBAL).last
    wheel = bus.get(ODOM_WHEEL).last
    targets = bus.get(WHEEL_TARGETS).last
    motor = bus.get(MOTOR_CMD).last
    sonar = bus.get(SONAR_RANGE).last
    scan = bus.get(SONAR_SCAN).last
    gps = bus.get(PHONE_GPS).last
    truth = bus.get(SIM_TRUTH).last
    safety = bus.get(SAFETY_STATE).last
    drive = bus.get(DRIVE_STATUS).last
    links = links_by_name(bus)
    arduino, phone = links.get("arduino"), links.get("phone")

    now = runtime.clock.now()
    doc: dict[str, Any] = {
        "t": round(now, 4),
        "mode": mode(drive, safety),
        "odom": _odom_block(local, wheel, now),
        "map": None,
        "wheels": {
            side: {
                "target_mps": _num(getattr(targets, f"{side}_mps", 0.0)),
                "measured_mps": _num(getattr(wheel, f"{side}_mps", 0.0)),
                "command": _num(getattr(motor, side, 0.0)),
            }
            for side in ("left", "right")
        },
        "sonar": {
            "angle_deg": sonar.angle_deg if sonar else None,
            "range_m": _num(sonar.range_m) if sonar else None,
            "scan": _scan_points(scan) if scan else [],
        },
        "links": {
            "arduino": {**ARDUINO_DEFAULTS, **(link_view(arduino) if arduino is not None else {})},
            "phone": {**PHONE_DEFAULTS, **(link_view(phone) if phone is not None else {})},
        },
        "drive": _drive_block(drive),
        "gps": None,
        "fusion": _fusion_block(bus.get(FUSION_STATUS).last, runtime.config.fusion.global_name,
                                runtime.config.fusion.local),
        # Before the safety node's first message: its initial flags (not engaged, nothing commanded yet).
        "safety": {
            "estop": bool(safety.estop) if safety else False,
            "deadman_expired": bool(safety.deadman_expired) if safety else True,
            "obstacle_hold": bool(safety.obstacle_hold) if safety else False,
        },
    }
    if glob is not None:
        doc["map"] = {"x": _num(glob.x_m), "y": _num(glob.y_m), "yaw": _num(glob.yaw_rad),
                      "lat": _num(glob.lat_deg, 8), "lon": _num(glob.lon_deg, 8),
                      "cov_xy": _cov(glob.cov_xy), "var_yaw": _num(glob.var_yaw, 6),
                      "stale": glob.stale, "silent": list(glob.silent),
                      "aligned": bool(glob.aligned), "heading_offset_rad": _num(glob.heading_offset_rad, 6)}
    if gps is not None:
        doc["gps"] = {"lat": _num(gps.lat_deg, 8), "lon": _num(gps.lon_deg, 8), "alt": _num(gps.alt_m, 3),
                      "accuracy_m": _num(gps.accuracy_m, 2), "t": round(gps.t, 4)}
    doc["host"] = _host_block(bus.get(HOST_POWER).last, now, runtime.config.host.battery_warn_pct)
    if truth is not None:
        doc["sim"] = {"truth": {"x": _num(truth.x_m), "y": _num(truth.y_m), "yaw": _num(truth.yaw_rad)}}
    return doc
