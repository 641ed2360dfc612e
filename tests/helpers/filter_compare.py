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
