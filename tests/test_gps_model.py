"""The learned GPS error model: a bank of filters over (white sigma, bias sigma, tau) weighted by likelihood.

Fed synthetic residuals fix - dead reckoning = odometry random walk + Gauss-Markov bias + white noise of
known parameters, it must find the white sigma, tell a correlated receiver from a white one and follow the
time constant; a filter fusing fixes through it must end as close to the truth as the same bank told the
true model (a bank of one), and its variance must match its errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from roverd.core.gps_model import (
    MIN_GAIN,
    GpsErrorModel,
    GpsModelParams,
    pseudo_fix,
    second_difference_sigma,
    structure_function,
)

DRIFT_M2_PER_S = 0.005  # the odometry random walk the residuals carry (the model's default assumption)


def series(white: float, bias: float, tau: float, seed: int, n: int = 600, dt: float = 1.0) -> np.ndarray:
    """(n, 5): t, d = o + b + w per axis, and the true o per axis."""
    rng = np.random.default_rng(seed)
    b = bias * rng.standard_normal(2)
    o = np.zeros(2)
    rows = []
    for k in range(n):
        a = math.exp(-dt / tau)
        b = a * b + bias * math.sqrt(1.0 - a * a) * rng.standard_normal(2)
        o = o + math.sqrt(DRIFT_M2_PER_S * dt) * rng.standard_normal(2)
        d = o + b + white * rng.standard_normal(2)
        rows.append((k * dt, d[0], d[1], o[0], o[1]))
    return np.array(rows)


def feed(white: float, bias: float, tau: float, seed: int, n: int = 600) -> GpsErrorModel:
    model = GpsErrorModel()
    for t, dx, dy, _, _ in series(white, bias, tau, seed, n):
        model.update(t, (dx, dy))
    return model


def filtered(model: GpsErrorModel, data: np.ndarray, q: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """A random-walk filter per axis (the global EKF's position) fusing each d as model's pseudo-fix.

    Its error against the true offset o per step (n, 2) and its variance per step (n,).
    """
    x, p = np.zeros(2), 1e6
    errs, variances, t_prev = [], [], None
    for t, dx, dy, ox, oy in data:
        if t_prev is not None:
            p += q * (t - t_prev)
        t_prev = t
        tx, ty, target = model.fuse(t, (dx, dy))
        zx, zy, r, p = pseudo_fix((x[0], x[1]), p, (tx, ty), target)
        k = p / (p + r)
        x = x + k * (np.array([zx, zy]) - x)
        p = (1.0 - k) * p
        errs.append(x - (ox, oy))
        variances.append(p)
    return np.array(errs), np.array(variances)


@pytest.mark.parametrize(("white", "bias", "tau"), [(2.0, 0.3, 30.0), (1.0, 1.5, 100.0), (3.0, 0.7, 60.0)])
def test_the_white_sigma_is_learned_within_a_fifth(white: float, bias: float, tau: float) -> None:
    got = [feed(white, bias, tau, seed).learned().white_sigma_m for seed in range(3)]
    assert np.median(got) == pytest.approx(white, rel=0.2)


def test_a_correlated_receiver_is_told_from_a_white_one() -> None:
    for seed in range(3):
        lw, lc = feed(2.0, 0.0, 100.0, seed).learned(), feed(0.05, 2.0, 60.0, seed).learned()
        assert lw.bias_sigma_m < 0.8 < lc.bias_sigma_m
        assert lc.bias_sigma_m == pytest.approx(2.0, rel=0.5)
        assert lw.white_sigma_m == pytest.approx(2.0, rel=0.2)
        assert lc.white_sigma_m < 0.25


def test_the_learned_time_constant_follows_the_receivers() -> None:
    short = [feed(0.2, 1.5, 10.0, seed).learned().tau_s for seed in range(3)]
    long_ = [feed(0.2, 1.5, 300.0, seed, n=900).learned().tau_s for seed in range(3)]
    assert np.median(short) < 20.0 < 100.0 < np.median(long_)


FAMILIES = [(2.5, 0.3, 30.0), (2.0, 1.5, 100.0), (0.02, 2.2, 60.0)]


@pytest.mark.parametrize(("white", "bias", "tau"), FAMILIES)
def test_a_filter_fusing_through_the_learned_model_is_as_good_as_one_told_the_truth(
    white: float, bias: float, tau: float,
) -> None:
    ours, oracle, nees = [], [], []
    for seed in range(10):
        data = series(white, bias, tau, seed, n=330)
        e, v = filtered(GpsErrorModel(), data)
        known = GpsErrorModel(GpsModelParams(white_sigmas_m=(white,), bias_sigmas_m=(bias,), taus_s=(tau,),
                                             odometry_drifts_m2_per_s=(DRIFT_M2_PER_S,)))
        e_oracle, _ = filtered(known, data)
        ours.append(float(np.hypot(*e[-1])))
        oracle.append(float(np.hypot(*e_oracle[-1])))
        nees.append(float(np.mean(np.sum(e[30:] ** 2, axis=1) / v[30:])))
    print(f"\nours {np.mean(ours):.2f} m, oracle {np.mean(oracle):.2f} m, NEES median {np.median(nees):.2f}")
    assert np.mean(ours) <= 1.15 * np.mean(oracle)
    # consistent: 2 degrees of freedom. A run's mean NEES is heavy-tailed (its errors are correlated over
    # minutes: a 330 s run holds few independent looks), so the median over the runs is held to the band
    assert 0.5 < np.median(nees) < 3.5  # (a white receiver: a little conservative, the bank keeps some doubt)


def test_the_banks_variance_matches_its_errors_once_it_has_learned() -> None:
    # Over its first minutes the bank cannot yet tell a slow bias of a metre from none (their fixes differ by
    # less than a white receiver's noise), and its variance keeps that doubt: a white receiver's NEES over the
    # first 270 s is 0.7 (docs/fusion.md). With ten more minutes the doubt is gone and the variance is the
    # error's, for every family. Mean NEES of 6 runs over 600-1200 s against the 95 % band of their
    # independent looks (about two per 600 s: a bias's error is correlated over minutes). Heading hypotheses
    # are left out: these residuals turn no dead-reckoned step, so they would be copies of the others.
    from scipy.stats import chi2

    runs, looks = 6, 2
    lo, hi = (float(chi2.ppf(q, 2 * runs * looks)) / (runs * looks) for q in (0.025, 0.975))
    for white, bias, tau in FAMILIES:
        early, late = [], []
        for seed in range(runs):
            model = GpsErrorModel(GpsModelParams(heading_sigmas_rad=(0.0,)))
            nees = []
            for t, dx, dy, ox, oy in series(white, bias, tau, 200 + seed, n=1200):
                mx, my, var = model.fuse(t, (dx, dy))
                nees.append(((mx - ox) ** 2 + (my - oy) ** 2) / var)
            early.append(np.mean(nees[1:270]))
            late.append(np.mean(nees[600:]))
        print(f"\n{white}/{bias}/{tau}: NEES first 270 s {np.mean(early):.2f}, 600-1200 s {np.mean(late):.2f}")
        assert lo < np.mean(late) < hi


def test_the_pseudo_fix_moves_a_filter_to_the_target_mean_and_variance() -> None:
    zx, zy, r, prior = pseudo_fix((1.0, 2.0), 4.0, (3.0, -2.0), 1.0)
    k = prior / (prior + r)
    assert prior == 4.0
    assert (1.0 + k * (zx - 1.0), 2.0 + k * (zy - 2.0)) == pytest.approx((3.0, -2.0))
    assert (1.0 - k) * prior == pytest.approx(1.0)
    # a filter surer than the target: its variance is raised first, then the gain is MIN_GAIN
    zx, _, r, prior = pseudo_fix((0.0, 0.0), 0.5, (1.0, 0.0), 1.0)
    k = prior / (prior + r)
    assert k == pytest.approx(MIN_GAIN) and (1.0 - k) * prior == pytest.approx(1.0)
    assert k * zx == pytest.approx(1.0)


def test_a_first_fix_places_the_offset_and_is_worth_its_total_error() -> None:
    model = GpsErrorModel()
    ox, oy, var = model.fuse(0.0, (5.0, -3.0))
    assert (ox, oy) == pytest.approx((5.0, -3.0), abs=0.01)
    assert 0.5 < var < 20.0  # the grid's mean white + bias variance
    learned = model.learned()
    assert learned.fixes == 1 and learned.best_weight == pytest.approx(1.0 / model.hypotheses)
    assert learned.as_dict()["fixes"] == 1


def test_an_out_of_order_fix_is_ignored() -> None:
    # (what a fix costs the bank is measured by `python -m bench ekf`: gps_bank_us_per_fix)
    model = feed(1.0, 1.0, 60.0, seed=0, n=50)
    before = model.learned()
    assert not model.update(10.0, (100.0, 100.0))  # older than the last (49 s)
    assert model.learned() == before
    assert model.update(50.0, (0.0, 0.0)) and model.fixes == 51


def test_offline_statistics_of_a_stationary_log() -> None:
    rng = np.random.default_rng(3)
    white = 0.5 * rng.standard_normal((20000, 2))
    assert second_difference_sigma(white) == pytest.approx(0.5, rel=0.03)
    assert structure_function(white, 5) == pytest.approx([0.25] * 5, rel=0.05)
    ramp = np.c_[np.arange(30) * 0.1, np.zeros(30)]
    assert second_difference_sigma(ramp) == pytest.approx(0.0, abs=1e-12)
    assert structure_function(ramp, 3) == pytest.approx([0.0025, 0.01, 0.0225], rel=1e-9)  # mean of both axes


def heading_drive(white: float, bias: float, tau: float, error_rad: float, seed: int, heading: bool,
                  n: int = 330) -> tuple[float, float]:
    """A 333 s loop dead-reckoned through a heading error_rad off, fixes at 1 Hz, the bank refining the
    heading (heading=True) or not. (end position error of dead reckoning + the bank's offset (m), heading
    error left at the end (rad))."""
    rng = np.random.default_rng(seed)
    model = GpsErrorModel()
    truth, dr = np.zeros(2), np.zeros(2)
    b = bias * rng.standard_normal(2)
    a = math.exp(-1.0 / tau)
    correction, o = 0.0, np.zeros(2)
    for k in range(n):
        if k:
            # 0.37 m/s round a 20 m circle; dead reckoning turns each step by its heading's error
            yaw = 0.37 * k / 20.0
            step = 0.37 * np.array([math.cos(yaw), math.sin(yaw)])
            truth = truth + step
            e = error_rad - correction
            dr = dr + np.array([math.cos(e) * step[0] + math.sin(e) * step[1],
                                -math.sin(e) * step[0] + math.cos(e) * step[1]])
            b = a * b + bias * math.sqrt(1.0 - a * a) * rng.standard_normal(2)
        fix = truth + b + white * rng.standard_normal(2)
        ox, oy, _ = model.fuse(float(k), (fix[0] - dr[0], fix[1] - dr[1]), (dr[0], dr[1]))
        o = np.array([ox, oy])
        if k == 0 and heading:
            model.begin_heading(0.05**2)
        delta, _ = model.take_heading()
        correction += delta
    return float(np.hypot(*(dr + o - truth))), error_rad - correction


@pytest.mark.parametrize(("white", "bias", "tau"), FAMILIES)
def test_the_bank_refines_a_heading_a_few_degrees_off(white: float, bias: float, tau: float) -> None:
    """3 degrees of heading error turn dead reckoning by 5 cm per metre: with the heading state the bank
    takes most of it out, and the end position is about as good as with the offset left to the odometry's
    random walk (on a circle a constant rotation stays within 3 degrees x its 40 m diameter, so that random
    walk absorbs much of it; on the simulator's loop the heading state is the better: docs/fusion.md)."""
    with_heading, without, left = [], [], []
    for seed in range(6):
        e, d = heading_drive(white, bias, tau, math.radians(3.0), seed, heading=True)
        with_heading.append(e)
        left.append(abs(d))
        without.append(heading_drive(white, bias, tau, math.radians(3.0), seed, heading=False)[0])
    print(f"\nend error {np.mean(with_heading):.2f} m with the heading state, {np.mean(without):.2f} m without; "
          f"heading error left {math.degrees(float(np.mean(left))):.2f} deg")
    assert np.mean(left) < math.radians(1.5)
    assert np.mean(with_heading) < 1.25 * np.mean(without)
