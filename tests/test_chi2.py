"""The daemon's chi-square quantiles equal scipy.stats' to ~1e-9 relative (the gates do not move)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

from roverd.core.chi2 import chi2_ppf
from roverd.core.ekf import chi2_threshold

REL = 1e-9


@pytest.mark.parametrize("dof", range(1, 16))
def test_grid_of_gate_probabilities_matches_scipy(dof: int) -> None:
    probabilities = np.concatenate([np.linspace(0.5, 0.9999999, 400),
                                    [0.9, 0.95, 0.99, 0.997, 0.999, 0.9999, 0.99999, 0.999999, 0.9999999]])
    for p in probabilities:
        ours, ref = chi2_ppf(float(p), dof), float(chi2.ppf(p, dof))
        assert ours == pytest.approx(ref, rel=REL), (dof, p)


@settings(max_examples=400, deadline=None)
@given(dof=st.integers(1, 15), p=st.floats(0.5, 0.9999999))
def test_any_gate_probability_matches_scipy(dof: int, p: float) -> None:
    assert chi2_ppf(p, dof) == pytest.approx(float(chi2.ppf(p, dof)), rel=REL)


@settings(max_examples=200, deadline=None)
@given(dof=st.integers(1, 40), p=st.floats(1e-9, 1.0 - 1e-12, exclude_max=True))
def test_lower_tail_and_more_dimensions_match_scipy(dof: int, p: float) -> None:
    # below the median the quantile comes from another series; high dims exercise long sums
    assert chi2_ppf(p, dof) == pytest.approx(float(chi2.ppf(p, dof)), rel=REL)


def test_known_values_and_the_filters_gate() -> None:
    # the 1-D 3-sigma gate is 9 exactly; 2 dof has the closed form -2 ln(1 - p)
    assert chi2_ppf(math.erf(3.0 / math.sqrt(2.0)), 1) == pytest.approx(9.0, rel=1e-12)
    assert chi2_ppf(0.99, 2) == pytest.approx(-2.0 * math.log(0.01), rel=1e-13)
    assert chi2_threshold(0.99, 6) == pytest.approx(float(chi2.ppf(0.99, 6)), rel=REL)
    assert chi2_threshold(1.0, 3) == math.inf


@pytest.mark.parametrize(("p", "dof"), [(0.0, 2), (1.0, 2), (-0.1, 2), (math.nan, 2), (0.9, 0), (0.9, -3)])
def test_bad_arguments_are_refused(p: float, dof: int) -> None:
    with pytest.raises(ValueError, match="must be"):
        chi2_ppf(p, dof)
