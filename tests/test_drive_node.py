"""The drive node's arbitration and safety behaviour, stepped with explicit times on a VirtualClock moved by hand."""

from __future__ import annotations

import pytest

from roverd.bus import Bus
from roverd.clock import VirtualClock
from roverd.config import Config, parse
from roverd.messages import CmdVel, WheelOdom
from roverd.nodes.drive import DriveNode
from roverd.nodes.safety import Safety
from roverd.topics import CMD_VEL, MOTOR_CMD, ODOM_WHEEL, WHEEL_TARGETS

PERIOD = 0.02


class Rig:
    def __init__(self, config: Config | None = None) -> None:
        self.bus = Bus()
        self.clock = VirtualClock(start_s=100.0)
        self.safety = Safety(self.bus, clock=self.clock)
        self.node = DriveNode(self.bus, config or Config(), self.safety, clock=self.clock)
        self.targets = self.bus.get(WHEEL_TARGETS)
        self.wheels = [0.0, 0.0]

    @property
    def t(self) -> float:
        return self.clock.now()

    @t.setter
    def t(self, t_s: float) -> None:
        self.clock.advance_to(t_s)

    def odom(self, left: float = 0.0, right: float = 0.0) -> None:
        self.bus.get(ODOM_WHEEL).publish(WheelOdom(t=self.t, x_m=0, y_m=0, yaw_rad=0, vx_mps=(left + right) / 2,
                                                   vyaw_rps=0, var_vx=1e-3, var_vyaw=1e-3, left_mps=left,
                                                   right_mps=right))

    def cmd(self, v: float, w: float = 0.0, source: str = "ws") -> None:
        self.bus.get(CMD_VEL).publish(CmdVel(t=self.t, linear_mps=v, angular_rps=w, source=source))  # type: ignore[arg-type]

    def run(self, seconds: float, measured: float | None = None) -> list[tuple[float, float, float]]:
        """Step the loop against first-order wheels (tau 0.1 s, 1.26 m/s at command 1) unless measured is given."""
        out = []
        for _ in range(round(seconds / PERIOD)):
            self.t += PERIOD
            if measured is not None:
                self.wheels = [measured, measured]
            self.odom(*self.wheels)
            cmd = self.node.step(self.t)
            for i, c in enumerate((cmd.left, cmd.right)):
                self.wheels[i] += (1.26 * c - self.wheels[i]) * PERIOD / 0.1
            out.append((self.t, cmd.left, cmd.right))
        return out


def test_teleop_drives_and_deadman_stops_within_timeout_plus_one_period() -> None:
    rig = Rig()
    rig.cmd(0.5)
    t_cmd = rig.t
    trace = rig.run(1.5)
    moving = [t for t, left, _ in trace if left > 0.1]
    assert moving, "the command should drive the wheels"
    zero_after = min(t for t, left, right in trace if t > moving[-1] and left == 0.0 and right == 0.0)
    assert zero_after - t_cmd <= 0.5 + PERIOD + 1e-9
    assert all(left == 0.0 for t, left, _ in trace if t > t_cmd + 0.5 + PERIOD)
    assert rig.safety.deadman_expired


def test_estop_forces_zero_at_once_and_latches() -> None:
    rig = Rig()
    for _ in range(20):
        rig.cmd(0.5)
        rig.run(0.1)
    rig.safety.engage_estop("test")
    rig.cmd(0.5)
    trace = rig.run(0.2)
    assert all(left == 0.0 and right == 0.0 for _, left, right in trace)
    assert rig.targets.last is not None and rig.targets.last.left_mps == 0.0
    rig.safety.release_estop("test")
    rig.cmd(0.5)
    assert any(left > 0 for _, left, _ in rig.run(0.2))


@pytest.mark.parametrize("held_one_period", [True, False])
@pytest.mark.parametrize("source", ["ws", "api", "auto"])
def test_estop_release_does_not_resume_the_command_given_before(source: str, held_one_period: bool) -> None:
    rig = Rig()
    rig.cmd(0.3, source=source)
    rig.run(0.1)
    assert rig.targets.last is not None and rig.targets.last.left_mps > 0.05
    rig.safety.engage_estop("test")
    if held_one_period:
        rig.run(0.02)
    rig.t += 0.001
    rig.safety.release_estop("test")
    # Well inside both the deadman (0.5 s) and the autonomous timeout (1 s) of the old command; an e-stop
    # released before the drive node's next period still stops the rover at once, targets included.
    trace = rig.run(PERIOD)
    assert rig.targets.last.left_mps == 0.0
    trace += rig.run(0.3)
    assert all(left == 0.0 and right == 0.0 for _, left, right in trace)
    assert rig.targets.last.left_mps == 0.0 and rig.targets.last.right_mps == 0.0
    assert rig.node.select(rig.t).source == "none" and rig.safety.deadman_expired
    rig.cmd(0.3, source=source)  # a command given after the release drives again
    assert any(left > 0 for _, left, _ in rig.run(0.2))


def test_teleop_beats_autonomous_and_autonomous_resumes_after_deadman() -> None:
    rig = Rig()
    rig.cmd(0.3, source="auto")
    rig.cmd(-0.2, source="ws")
    rig.run(0.1)
    assert rig.node.select(rig.t).source == "ws"
    for _ in range(10):
        rig.cmd(0.3, source="auto")  # the autonomous source keeps publishing
        rig.run(0.1)
    assert rig.node.select(rig.t).source == "auto"
    assert rig.targets.last is not None and rig.targets.last.left_mps > 0


def test_obstacle_hold_forbids_forward_allows_turning_and_reverse() -> None:
    rig = Rig()
    rig.safety.set_obstacle_hold(True)
    rig.cmd(0.5, 0.0)
    rig.run(0.3)
    assert rig.targets.last is not None and rig.targets.last.left_mps == pytest.approx(0.0, abs=1e-9)
    rig.cmd(-0.3, 0.0)
    rig.run(0.3)
    assert rig.targets.last.left_mps < -0.1
    rig.cmd(0.5, 1.0)
    rig.run(0.5)
    t = rig.targets.last
    assert t.right_mps > 0 > t.left_mps and t.right_mps == pytest.approx(-t.left_mps)


def test_no_wheel_speeds_means_no_drive() -> None:
    rig = Rig()
    rig.cmd(0.5)
    cmd = rig.node.step(rig.t + PERIOD)  # no odom/wheel was ever published
    assert (cmd.left, cmd.right) == (0.0, 0.0)


def test_acceleration_limit_ramps_targets() -> None:
    rig = Rig(parse({"drive": {"max_linear_accel_mps2": 1.0}}))
    rig.cmd(1.0)
    rig.run(0.2)
    # 0.2 s at 1 m/s^2: about 0.2 m/s.
    assert rig.targets.last is not None and rig.targets.last.left_mps == pytest.approx(0.2, abs=0.03)


def test_pid_closes_the_loop_against_a_slow_wheel() -> None:
    rig = Rig()
    rig.odom(0.0, 0.0)
    rig.cmd(0.5)
    low = rig.run(0.3, measured=0.2)  # the wheel lags: the command must rise above feed-forward
    assert low[-1][1] > 0.79 * 0.5 + 0.05
    assert rig.bus.get(MOTOR_CMD).last is not None


def test_drive_status_on_every_change_and_every_status_period() -> None:
    """drive/status goes out at the first period, again at once when anything but its stamp changes (a teleop
    command, then its deadman), and otherwise every STATUS_PERIOD_S while nothing changes."""
    from roverd.nodes.drive import STATUS_PERIOD_S
    from roverd.topics import DRIVE_STATUS

    rig = Rig()
    sent: list[tuple[float, str, tuple[str, ...]]] = []
    rig.bus.get(DRIVE_STATUS).listen("t", lambda s: sent.append((round(s.t - 100.0, 6), s.mode, s.holds)))
    rig.run(1.0)  # idle: one status at the first period, then one at the first period STATUS_PERIOD_S later
    times = [t for t, _, _ in sent]
    assert times[0] == pytest.approx(PERIOD) and len(times) >= 4
    assert all(STATUS_PERIOD_S - 1e-9 <= b - a <= STATUS_PERIOD_S + PERIOD + 1e-9
               for a, b in zip(times, times[1:], strict=False))
    assert {m for _, m, _ in sent} == {"idle"}
    sent.clear()
    rig.cmd(0.3)
    rig.run(0.1)
    assert sent[0] == (pytest.approx(1.0 + PERIOD), "teleop", ())  # the command's period, not the next 0.2 s
    rig.run(0.6)  # the deadman (0.5 s) runs out: at once, "idle" with the deadman hold
    expired = [(t, m) for t, m, h in sent if "deadman" in h]
    assert expired and expired[0] == (pytest.approx(1.0 + 0.5 + PERIOD, abs=PERIOD + 1e-9), "idle")
    changes = [t for (t, m, h), (_, m0, h0) in zip(sent[1:], sent, strict=False) if (m, h) != (m0, h0)]
    assert changes == [expired[0][0]]
