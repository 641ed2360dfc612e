"""How closely two filters that compute the same step in different orders must agree."""

from __future__ import annotations

import numpy as np

from roverd.core.measurement import Measurement


def step_state_tolerance(p_pred: np.ndarray, m: Measurement) -> float:
    """The state tolerance of one correction of m after the prediction p_pred (15x15).

    The gain K = P H' S^-1 solves with S = P + R on the measured values: two summation orders agree to about
    machine epsilon x cond(S) x the largest covariance entry the step works with (a predicted 1e6 that the
    correction brings back to 0.3 leaves 1e-10 of it; a step with cond(S) 1.4e6 after predicted variances of
    6e4 parted two orders by 4e-8). Compared over a whole run instead, such steps compound: two orders part for
    good after one, whichever is "right", so runs are compared step by step from the same state.
    """
    scale = max(1.0, float(np.abs(p_pred).max()))
    idx = np.flatnonzero(m.update_mask & np.isfinite(m.vector) & np.isfinite(np.diag(m.covariance)))
    s_cov = p_pred[np.ix_(idx, idx)] + m.covariance[np.ix_(idx, idx)]
    cond = float(np.linalg.cond(s_cov)) if idx.size and np.isfinite(s_cov).all() else 1.0
    return max(1e-9, 1e-16 * cond * scale)


def assert_close(actual: np.ndarray, desired: np.ndarray, rtol: float, atol: float) -> None:
    """np.testing.assert_allclose(actual, desired, rtol, atol), for comparisons made at every filter step.

    The element-wise bound is numpy's own (|actual - desired| <= atol + rtol |desired|), checked first on plain
    arrays: where every entry is finite and within it, assert_allclose would pass too. Anything else (an entry
    outside the bound, a NaN or an infinity, shapes that differ) goes to assert_allclose itself, which decides
    and explains. assert_allclose alone costs ~1 ms a call in its bookkeeping, a quarter of such a test's time.
    """
    a, d = np.asarray(actual), np.asarray(desired)
    if a.shape == d.shape:
        with np.errstate(invalid="ignore", over="ignore"):
            bound = atol + rtol * np.abs(d)
            # a finite bound: an infinite desired entry (which only an equal one matches) is left to numpy
            if bool(np.all(np.isfinite(bound))) and bool(np.all(np.abs(a - d) <= bound)):
                return
    np.testing.assert_allclose(a, d, rtol=rtol, atol=atol)
