"""Odometry node: `arduino/encoders` -> `odom/wheel`; rebases on firmware resets and reconnects.

`RawOdometry` is the rule on raw Arduino messages without a bus (integrate encoder samples, rebase after a
reset or reconnect event); the node, `roverd replay` and `roverd calibrate` all apply it through this class.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from roverd.core.odometry import OdometryParams, OdometryResult, WheelOdometry, starts_new_baseline
from roverd.messages import ArduinoStatus, EncoderTicks, WheelOdom
from roverd.topics import ARDUINO_ENCODERS, ARDUINO_STATUS, ODOM_WHEEL

if TYPE_CHECKING:  # the bus imports asyncio (~50 ms), which a replay (RawOdometry alone) never needs
    from roverd.bus import Bus


def to_message(r: OdometryResult) -> WheelOdom:
    """The bus message of one odometry result (positional: the fields in WheelOdom's order)."""
    return WheelOdom(r.t, r.x_m, r.y_m, r.yaw_rad, r.vx_mps, r.vyaw_rps, r.var_vx, r.var_vyaw, r.left_mps,
                     r.right_mps, r.pose_cov)


class RawOdometry:
    """Wheel odometry on `arduino/encoders` and `arduino/status` messages taken in the order they were published."""

    def __init__(self, params: OdometryParams | None = None) -> None:
        self.odometry = WheelOdometry(params)

    def on_encoders(self, msg: EncoderTicks) -> OdometryResult:
        """Integrate one encoder sample."""
        return self.odometry.update(msg.t, msg.left_ticks, msg.right_ticks)

    def on_status(self, status: ArduinoStatus) -> bool:
        """A reset or a new session means counts restart near zero: rebase so the pose does not jump.

        Returns True if the status starts a new count baseline.
        """
        if not starts_new_baseline(status.event):
            return False
        self.odometry.rebase()
        return True


class OdometryNode:
    """Wheel odometry on the bus. A new session or reset of the firmware restarts the count baseline."""

    def __init__(self, bus: Bus, params: OdometryParams) -> None:
        self.raw = RawOdometry(params)
        self.odometry = self.raw.odometry
        self.last: OdometryResult | None = None
        self._out = bus.get(ODOM_WHEEL)
        self._encoders = bus.get(ARDUINO_ENCODERS).subscribe("odometry", policy="all", maxlen=1024)
        self._unlisten = bus.get(ARDUINO_STATUS).listen("odometry", self.on_status)

    def on_status(self, status: ArduinoStatus) -> None:
        """Rebase on a reset or a new session (RawOdometry.on_status), after the samples sent before it."""
        if starts_new_baseline(status.event):
            # Status comes through a listener, encoder samples through a queue: samples sent before the
            # reset are still queued and belong to the old baseline, so integrate them before rebasing.
            self.pump()
            self.raw.on_status(status)

    def on_encoders(self, msg: EncoderTicks) -> WheelOdom:
        """Integrate one encoder sample and publish the result."""
        self.last = self.raw.on_encoders(msg)
        out = to_message(self.last)
        self._out.publish(out)
        return out

    def pump(self) -> int:
        """Integrate and publish every encoder sample queued so far; returns how many."""
        pending = self._encoders.drain()
        for msg in pending:
            self.on_encoders(msg)
        return len(pending)

    async def run(self) -> None:
        """Consume encoder samples forever."""
        async for msg in self._encoders:
            self.on_encoders(msg)

    def close(self) -> None:
        """Unsubscribe."""
        self._encoders.close()
        self._unlisten()
