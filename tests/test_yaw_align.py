"""Heading alignment from motion (core/yaw_align.py): the offset from a track against fixes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd.core.yaw_align import YawAligner, YawAlignParams, fit_rotation, wrap


def _drive(aligner: YawAligner, offset_rad: float, rng: np.random.Generator, noise_m: float = 2.0,
           seconds: float = 200.0, rate_hz: float = 2.5, drift_rad_per_s: float = 0.0) -> float | None:
    """A gently curving drive at 0.5 m/s; IMU yaw = true yaw - offset; returns the distance when aligned."""
    dt = 0.02
    x = y = yaw = 0.0
    t = 0.0
    next_fix = 0.0
    aligned_at = None
    while t < seconds:
        off = offset_rad + drift_rad_per_s * t
        aligner.add_motion(t, 0.5, wrap(yaw - off))
        if t >= next_fix:
            next_fix += 1.0 / rate_hz
            aligner.add_fix(x + noise_m * rng.standard_normal(), y + noise_m * rng.standard_normal())
            if aligner.aligned and aligned_at is None:
                aligned_at = aligner.travelled_m
        x += 0.5 * dt * math.cos(yaw)
        y += 0.5 * dt * math.sin(yaw)
        yaw += 0.05 * math.sin(0.02 * t) * dt
        t += dt
    return aligned_at


def test_the_closed_form_fit_recovers_rotation_and_translation_and_refuses_an_outlier() -> None:
    rng = np.random.default_rng(3)
    p = np.cumsum(rng.uniform(-1, 1, (200, 2)) + [0.5, 0.1], axis=0)
    a = 2.2
    r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    g = p @ r.T + [5.0, -3.0] + 0.3 * rng.standard_normal((200, 2))
    g[50] += [40.0, 0.0]
    fit = fit_rotation(p, g)
    assert fit is not None
    assert abs(wrap(fit.angle_rad - a)) < 0.01
    assert math.hypot(fit.tx_m - 5.0, fit.ty_m + 3.0) < 0.5
    assert 196 <= fit.inliers <= 199  # the outlier out, perhaps a good point beyond 3.5 sigma too
    assert fit_rotation(p[:1], g[:1]) is None  # one point has no direction


@settings(max_examples=25, deadline=None)
@given(st.floats(-math.pi, math.pi - 1e-9), st.integers(0, 2**31))
def test_any_offset_is_recovered_from_a_synthetic_track(offset: float, seed: int) -> None:
    aligner = YawAligner(YawAlignParams())
    at = _drive(aligner, offset, np.random.default_rng(seed), seconds=120.0)
    assert at is not None and at <= 30.0
    assert abs(wrap(aligner.offset_rad - offset)) < math.radians(6.0)


def test_a_drifting_offset_is_followed() -> None:
    drift = math.radians(1.0) / 60.0
    aligner = YawAligner(YawAlignParams())
    _drive(aligner, 2.16, np.random.default_rng(7), seconds=400.0, drift_rad_per_s=drift)
    assert abs(wrap(aligner.offset_rad - (2.16 + drift * 400.0))) < math.radians(4.0)


def test_a_trusted_prior_is_aligned_at_once_and_a_loose_one_waits_for_travel() -> None:
    trusted = YawAligner(YawAlignParams(prior_rad=0.3, prior_probability=1.0))
    assert trusted.aligned and trusted.offset_rad == pytest.approx(0.3)
    loose = YawAligner(YawAlignParams(prior_rad=0.3))
    assert not loose.aligned and loose.offset_rad == pytest.approx(0.3)  # the prior is used until the fit decides
    rng = np.random.default_rng(1)
    for i in range(100):  # standing still: no direction to learn
        loose.add_motion(i * 0.4, 0.0, 0.0)
        loose.add_fix(2.0 * rng.standard_normal(), 2.0 * rng.standard_normal())
    assert not loose.aligned and loose.fit is None


def test_a_prior_that_agrees_with_the_fit_is_averaged_in_one_that_does_not_is_ignored() -> None:
    agreeing = YawAligner(YawAlignParams(prior_rad=0.5))
    _drive(agreeing, 0.5, np.random.default_rng(11), seconds=60.0)
    alone = YawAligner(YawAlignParams(prior_rad=0.5, prior_probability=0.0))
    _drive(alone, 0.5, np.random.default_rng(11), seconds=60.0)
    assert agreeing.aligned and alone.aligned
    assert abs(wrap(agreeing.offset_rad - 0.5)) <= abs(wrap(alone.offset_rad - 0.5)) + 1e-9
    assert agreeing.sigma_rad < alone.sigma_rad
    wrong = YawAligner(YawAlignParams(prior_rad=0.5))  # the phone turned round: the prior is far off
    _drive(wrong, 0.5 + 2.0, np.random.default_rng(11), seconds=60.0)
    assert abs(wrap(wrong.offset_rad - 2.5)) < math.radians(6.0)


def test_a_refined_offset_is_no_longer_moved_by_the_window_and_the_lever_is_from_the_fit_s_centroid() -> None:
    aligner = YawAligner(YawAlignParams())
    rng = np.random.default_rng(5)
    _drive(aligner, 1.0, rng, seconds=80.0)
    assert aligner.aligned and aligner.fit is not None
    # the handover variance: the fit's, floored at 0.05 rad (no prior hypothesis agrees with 1 rad)
    assert aligner.start_variance() == pytest.approx(max(aligner.fit.sigma_rad, 0.05) ** 2)
    now = aligner.position_now()
    assert now is not None
    lx, ly = aligner.lever_m()
    assert (lx, ly) == pytest.approx((now[0] - aligner.fit.cx_m, now[1] - aligner.fit.cy_m))
    assert 5.0 < math.hypot(lx, ly) < 40.0  # the robot at the window's end, its centroid half a window back
    before = aligner.offset_rad
    aligner.refine(0.02, 1e-4)
    assert aligner.offset_rad == pytest.approx(wrap(before + 0.02)) and aligner.sigma_rad == pytest.approx(0.01)
    _drive(aligner, 1.5, rng, seconds=60.0)  # the window would now see another offset: it no longer moves it
    assert aligner.offset_rad == pytest.approx(wrap(before + 0.02))
