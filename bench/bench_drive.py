"""Cost of the drive maths per call: odometry update, PID step, speed limiter, pose integration, sonar range.

At 50 Hz the control loop spends (odometry + 2 x PID + 2 x limiter) per period; these numbers show that is a
negligible share of the 20 ms budget.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

from roverd.core.kinematics import integrate_pose
from roverd.core.limits import SpeedLimiter, SpeedLimits
from roverd.core.odometry import WheelOdometry
from roverd.core.pid import WheelPid
from roverd.core.sonar import SonarParams, echo_to_range_m


def _median_us(make_call: Callable[[], Callable[[int], object]], calls: int, repeats: int) -> float:
    """Median over `repeats` batches of the mean time per call, us; each batch gets fresh state."""
    per_call = []
    for _ in range(repeats):
        call = make_call()
        start = time.perf_counter_ns()
        for i in range(calls):
            call(i)
        per_call.append((time.perf_counter_ns() - start) / calls / 1e3)
    return statistics.median(per_call)


def _odometry() -> Callable[[int], object]:
    odom = WheelOdometry()
    # 0.5 m/s forward with a slight curve: ~5 ticks per 20 ms sample, a full velocity window in the history
    return lambda i: odom.update(i * 0.02, i * 5, i * 6)


def _pid() -> Callable[[int], object]:
    pid = WheelPid()
    return lambda i: pid.step(0.5, 0.45 + 0.001 * (i % 7), 0.02)


def _limiter() -> Callable[[int], object]:
    lim = SpeedLimiter(SpeedLimits(max_velocity=1.0, max_acceleration=0.8, max_jerk=5.0))
    return lambda i: lim.step(0.5 if (i // 100) % 2 else -0.5, 0.02)


def _pose() -> Callable[[int], object]:
    return lambda i: integrate_pose(1.0, 2.0, 0.3, 0.01, 1e-3 * (i % 5))


def _sonar() -> Callable[[int], object]:
    params = SonarParams()
    return lambda i: echo_to_range_m(1000 + i % 16000, params)


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Median microseconds per call of the drive and sonar maths."""
    calls, repeats = (2_000, 5) if quick else (20_000, 15)
    result: dict[str, float | int | str] = {
        "odometry_update_us": _median_us(_odometry, calls, repeats),
        "pid_step_us": _median_us(_pid, calls, repeats),
        "speed_limiter_step_us": _median_us(_limiter, calls, repeats),
        "integrate_pose_us": _median_us(_pose, calls, repeats),
        "sonar_echo_to_range_us": _median_us(_sonar, calls, repeats),
        "calls_per_batch": calls,
        "batches": repeats,
    }
    period_us = (
        float(result["odometry_update_us"])
        + 2 * float(result["pid_step_us"])
        + 2 * float(result["speed_limiter_step_us"])
    )
    result["control_period_cost_us"] = period_us
    result["control_period_share_of_20ms"] = period_us / 20_000.0
    return result


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key}: {value:.3f}" if isinstance(value, float) else f"{key}: {value}")
