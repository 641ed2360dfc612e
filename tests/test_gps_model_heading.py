"""The GPS error model's heading error: a constant plus a Gauss-Markov part whose size and time constant the
bank learns from the fixes.

Each hypothesis is a plain linear Kalman filter, so a bank of one must equal the textbook filter written with
full matrices, and the bank's weights must be the normalised likelihoods of those filters' innovations. Fed a
drive whose dead reckoning is turned by a heading error of known sigma and tau, the bank must learn them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd.core.gps_model import GpsErrorModel, GpsModelParams


def one(white: float, bias: float, tau: float, q: float, sigma_h: float, tau_h: float) -> GpsModelParams:
    return GpsModelParams(white_sigmas_m=(white,), bias_sigmas_m=(bias,), taus_s=(tau,),
                          odometry_drifts_m2_per_s=(q,), heading_sigmas_rad=(sigma_h,), heading_taus_s=(tau_h,))


class Reference:
    """The same model as a textbook Kalman filter: state (ox, oy, bx, by, c, m), full matrices."""

    def __init__(self, white: float, bias: float, tau: float, q: float, sigma_h: float, tau_h: float) -> None:
        self.sw2, self.sb2, self.tau, self.q, self.sh2, self.tau_h = white**2, bias**2, tau, q, sigma_h**2, tau_h
        self.x = np.zeros(6)
        self.p = np.diag([1e6, 1e6, self.sb2, self.sb2, 0.0, 0.0])
        self.t: float | None = None
        self.dr: np.ndarray | None = None
        self.applied = 0.0
        self.heading = False
        self.loglik = 0.0
        self.fixes = 0

    def begin_heading(self, var: float) -> None:
        self.p[4, 4], self.p[5, 5] = var, self.sh2
        self.heading = True

    def update(self, t: float, d: tuple[float, float], dr: tuple[float, float]) -> None:
        drv = np.array(dr)
        if self.t is not None:
            dt = t - self.t
            f = np.eye(6)
            u = np.zeros(6)
            if self.heading and self.dr is not None:
                step = drv - self.dr
                js = np.array([-step[1], step[0]])
                f[0:2, 4] = f[0:2, 5] = js  # o += (c + m) J step ...
                u[0:2] = -self.applied * js  # ... minus what was applied already
            a, ah = math.exp(-dt / self.tau), math.exp(-dt / self.tau_h)
            decay = np.diag([1.0, 1.0, a, a, 1.0, ah])
            f = decay @ f
            qm = np.diag([self.q * dt, self.q * dt, self.sb2 * (1 - a * a), self.sb2 * (1 - a * a), 0.0,
                          self.sh2 * (1 - ah * ah)])
            self.x = f @ self.x + decay @ u
            self.p = f @ self.p @ f.T + qm
        self.t, self.dr = t, drv
        h = np.array([[1.0, 0, 1, 0, 0, 0], [0, 1.0, 0, 1, 0, 0]])
        s = h @ self.p @ h.T + self.sw2 * np.eye(2)
        y = np.array(d) - h @ self.x
        if self.fixes:
            self.loglik += -0.5 * float(y @ np.linalg.solve(s, y) + math.log(np.linalg.det(s)))
        k = self.p @ h.T @ np.linalg.inv(s)
        self.x = self.x + k @ y
        self.p = self.p - k @ h @ self.p
        self.fixes += 1

    def take_heading(self) -> float:
        total = self.x[4] + self.x[5]
        delta, self.applied = total - self.applied, total
        return float(delta)


HYPOTHESES = [(1.0, 0.0, 30.0, 0.004, 0.0, 30.0), (0.3, 1.5, 60.0, 0.002, math.radians(3.0), 120.0),
              (2.0, 0.7, 100.0, 0.016, math.radians(1.5), 30.0)]


def drive(seed: int, n: int, heading_at: int = 3) -> list[tuple[float, tuple[float, float], tuple[float, float]]]:
    """(t, d, dead reckoning) of a random walk at ~0.4 m/s with irregular fix times and arbitrary residuals."""
    rng = np.random.default_rng(seed)
    t, dr, out = 0.0, np.zeros(2), []
    yaw = 0.0
    for _ in range(n):
        dt = float(rng.uniform(0.3, 1.5))
        yaw += float(rng.normal(0.0, 0.3))
        dr = dr + 0.4 * dt * np.array([math.cos(yaw), math.sin(yaw)])
        t += dt
        out.append((t, (float(rng.normal(0, 2)), float(rng.normal(0, 2))), (float(dr[0]), float(dr[1]))))
    return out


@pytest.mark.parametrize("hyp", HYPOTHESES)
def test_a_bank_of_one_is_the_textbook_kalman_filter(hyp: tuple[float, ...]) -> None:
    model, ref = GpsErrorModel(one(*hyp)), Reference(*hyp)
    assert model.hypotheses == 1
    taken = []
    for k, (t, d, dr) in enumerate(drive(1, 120)):
        model.update(t, d, dr)
        ref.update(t, d, dr)
        if k == 2:
            model.begin_heading(0.05**2)
            ref.begin_heading(0.05**2)
        if k > 2:
            delta, var = model.take_heading()
            taken.append(delta - ref.take_heading())
            # the heading's error left: c + m less what was applied, whose variance is c's + m's + 2 cov
            assert var == pytest.approx(ref.p[4, 4] + ref.p[5, 5] + 2 * ref.p[4, 5], rel=1e-9, abs=1e-15)
    np.testing.assert_allclose(model._x[:, 0], ref.x, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(model._p[:, :, 0], ref.p, rtol=1e-7, atol=1e-9)
    assert max(abs(v) for v in taken) < 1e-9


def test_the_weights_are_the_normalised_innovation_likelihoods() -> None:
    grid = GpsModelParams(white_sigmas_m=(1.7, 2.2), bias_sigmas_m=(0.7,), taus_s=(60.0,),
                          odometry_drifts_m2_per_s=(0.004,), heading_sigmas_rad=(0.0, math.radians(3.0)),
                          heading_taus_s=(120.0,))
    model = GpsErrorModel(grid)
    assert model.hypotheses == 4
    rows = [(w, 0.7, 60.0, 0.004, sh, 120.0 if sh else math.inf) for w in (1.7, 2.2)
            for sh in (0.0, math.radians(3.0))]
    refs = [Reference(*r) for r in rows]
    for k, (t, d, dr) in enumerate(drive(2, 30)):
        model.update(t, d, dr)
        for r in refs:
            r.update(t, d, dr)
        if k == 0:
            model.begin_heading(0.05**2)
            for r in refs:
                r.begin_heading(0.05**2)
        applied = model.take_heading()[0]
        for r in refs:  # the caller turns its heading by the bank's (weighted) correction, for every one
            r.applied += applied
    ll = np.array([r.loglik for r in refs])
    expected = np.exp(ll - ll.max())
    expected /= expected.sum()
    assert expected.min() > 1e-5  # the weight floor does not enter
    np.testing.assert_allclose(model._weights(), expected, rtol=1e-6)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.floats(0.05, 50.0))
def test_every_hypothesis_covariance_stays_symmetric_and_positive(seed: int, scale: float) -> None:
    """Whatever the residuals and steps (here up to 50x the drive's), each hypothesis' covariance stays a
    covariance: symmetric and positive semi-definite, its heading variance never negative."""
    model = GpsErrorModel()
    rng = np.random.default_rng(seed)
    for k, (t, d, dr) in enumerate(drive(seed, 60)):
        model.update(t, (scale * d[0], scale * d[1]), (scale * dr[0], scale * dr[1]))
        if k == 1:
            model.begin_heading(float(rng.uniform(1e-4, 0.1)), (float(rng.normal(0, 10)), 0.0))
        _, var = model.take_heading()
        assert var >= 0.0
    p = np.moveaxis(model._p, 2, 0)
    assert np.array_equal(p, np.swapaxes(p, 1, 2))
    eig = np.linalg.eigvalsh(p)
    assert eig.min() > -1e-9 * max(1.0, float(eig.max()))


def heading_run(sigma_h: float, tau_h: float, seed: int, n: int = 900) -> GpsErrorModel:
    """900 s of a 0.5 m/s drive round 30 m squares, fixes at 1 Hz from a receiver of 0.2 m white error and
    no bias; dead reckoning is turned by a heading error of sigma_h, tau_h (Gauss-Markov) plus a constant
    2 degrees, and the caller turns it back by what the bank takes (as the fusion node does)."""
    rng = np.random.default_rng(seed)
    model = GpsErrorModel()
    truth, dr = np.zeros(2), np.zeros(2)
    m = sigma_h * rng.standard_normal()
    a = math.exp(-1.0 / tau_h) if sigma_h else 1.0
    correction = 0.0
    for k in range(n):
        if k:
            yaw = (math.pi / 2) * ((k // 60) % 4)  # 30 m sides at 0.5 m/s
            step = 0.5 * np.array([math.cos(yaw), math.sin(yaw)])
            truth = truth + step
            e = math.radians(2.0) + m - correction
            # a heading e too small turns each dead-reckoned step by -e (o then grows by e J step)
            dr = dr + np.array([math.cos(e) * step[0] + math.sin(e) * step[1],
                                -math.sin(e) * step[0] + math.cos(e) * step[1]])
            m = a * m + sigma_h * math.sqrt(1.0 - a * a) * rng.standard_normal()
        fix = truth + 0.2 * rng.standard_normal(2)
        model.fuse(float(k), (fix[0] - dr[0], fix[1] - dr[1]), (dr[0], dr[1]))
        if k == 0:
            model.begin_heading(0.05**2)
        correction += model.take_heading()[0]
    return model


def test_a_steady_heading_is_learned_as_one() -> None:
    got = [heading_run(0.0, 60.0, seed).learned().heading_sigma_rad for seed in range(3)]
    assert np.median(got) < math.radians(0.5)  # 0.05-0.06 degrees measured


@pytest.mark.parametrize(("sigma_h", "tau_h", "rel"), [(math.radians(3.0), 30.0, 0.2), (math.radians(3.0), 300.0, 0.5)])
def test_a_wandering_heading_is_learned_with_its_size_and_time_constant(sigma_h: float, tau_h: float,
                                                                        rel: float) -> None:
    """Within a fifth for a 30 s time constant (900 s hold 30 independent looks at it), within a half for a
    300 s one (3 looks: 1.2-3.0 degrees measured over the seeds for a true 3)."""
    learned = [heading_run(sigma_h, tau_h, seed).learned() for seed in range(3)]
    sigma = float(np.median([m.heading_sigma_rad for m in learned]))
    tau = float(np.median([m.heading_tau_s for m in learned]))
    assert sigma == pytest.approx(sigma_h, rel=rel)
    # the grid's two time constants (30 and 300 s) are told apart
    assert (tau < 100.0) if tau_h < 100.0 else (tau > 100.0)
