"""Odometry node: `arduino/encoders` -> `odom/wheel`; rebases on firmware resets and reconnects."""

from __future__ import annotations

from roverd.bus import Bus
from roverd.core.odometry import OdometryParams, OdometryResult, WheelOdometry
from roverd.messages import ArduinoStatus, EncoderTicks, WheelOdom
from roverd.topics import ARDUINO_ENCODERS, ARDUINO_STATUS, ODOM_WHEEL


def to_message(r: OdometryResult) -> WheelOdom:
    """The bus message of one odometry result (positional: the fields in WheelOdom's order)."""
    return WheelOdom(r.t, r.x_m, r.y_m, r.yaw_rad, r.vx_mps, r.vyaw_rps, r.var_vx, r.var_vyaw, r.left_mps,
                     r.right_mps, r.pose_cov)


class OdometryNode:
    """Wheel odometry on the bus. A new session or reset of the firmware restarts the count baseline."""

    def __init__(self, bus: Bus, params: OdometryParams) -> None:
        self.odometry = WheelOdometry(params)
        self.last: OdometryResult | None = None
        self._out = bus.get(ODOM_WHEEL)
        self._encoders = bus.get(ARDUINO_ENCODERS).subscribe("odometry", policy="all", maxlen=1024)
        self._unlisten = bus.get(ARDUINO_STATUS).listen("odometry", self.on_status)

    def on_status(self, status: ArduinoStatus) -> None:
        """A reset or a new session means counts restart near zero: rebase so the pose does not jump."""
        if status.event in ("hello", "reset", "disconnected"):
            # Status comes through a listener, encoder samples through a queue: samples sent before the
            # reset are still queued and belong to the old baseline, so integrate them before rebasing.
            for msg in self._encoders.drain():
                self.on_encoders(msg)
            self.odometry.rebase()

    def on_encoders(self, msg: EncoderTicks) -> WheelOdom:
        """Integrate one encoder sample and publish the result."""
        self.last = self.odometry.update(msg.t, msg.left_ticks, msg.right_ticks)
        out = to_message(self.last)
        self._out.publish(out)
        return out

    async def run(self) -> None:
        """Consume encoder samples forever."""
        async for msg in self._encoders:
            self.on_encoders(msg)

    def close(self) -> None:
        """Unsubscribe."""
        self._encoders.close()
        self._unlisten()
