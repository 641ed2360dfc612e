"""The filters' kernels compiled ahead of time: bit-identical to numba's JIT of the same functions, loaded without
numba, never read for other sources; `make` builds them, so under CI a missing module is a failure."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverd.core import ekf_jit, kernels_aot, planar_jit
from roverd.core.ekf import STATE_SIZE, Ekf, EkfParams
from roverd.core.ekf2d import Ekf2d
from roverd.core.kernel_cache import kernel_fingerprint
from roverd.core.measurement import Measurement
from tests.daemon import ROOT
from tests.test_ekf_jit import _measurements as _measurements_3d
from tests.test_planar_jit import _measurements

PLANAR = kernels_aot.load("planar")
EKF = kernels_aot.load("ekf")


@pytest.mark.parametrize("kind", sorted(kernels_aot.KINDS))
def test_make_builds_the_modules(kind: kernels_aot.Kind) -> None:
    if kernels_aot.load(kind) is None and os.environ.get("CI") != "true":
        pytest.skip("not built: run `python -m roverd.core.kernels_aot` (make does)")
    assert kernels_aot.load(kind) is not None, f"the {kind} kernels are not built for these sources (make builds them)"
    assert kernels_aot.built_path(kind) is not None


needs_planar = pytest.mark.skipif(PLANAR is None or not planar_jit.AVAILABLE, reason="needs the module and numba")
needs_ekf = pytest.mark.skipif(EKF is None or not ekf_jit.AVAILABLE, reason="needs the module and numba")


def _assert_bit_for_bit(aot: Ekf | Ekf2d, jit: Ekf | Ekf2d, measurements: list[Measurement]) -> None:
    """One run without resynchronising: the two must agree in every bit at every step or they part for good."""
    assert aot.compiled and jit.compiled
    accepted = 0
    for m in measurements:
        ok = aot.process(m)
        assert ok == jit.process(m)
        accepted += ok
        assert np.array_equal(aot.state, jit.state)
        assert np.array_equal(aot.covariance, jit.covariance)
        later = m.t + 0.05
        (xa, ca), (xb, cb) = aot.estimate(later), jit.estimate(later)
        assert np.array_equal(xa, xb) and np.array_equal(ca, cb)
    assert accepted > 0


def _params(rng: np.random.Generator, two_d: bool, dynamic: bool) -> EkfParams:
    return EkfParams(two_d_mode=two_d, dynamic_process_noise_covariance=dynamic,
                     initial_estimate_covariance=tuple(10 ** rng.uniform(-3, 0, STATE_SIZE)))


@needs_planar
@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_ahead_of_time_planar_kernels_equal_the_jit_bit_for_bit(seed: int, dynamic: bool) -> None:
    rng = np.random.default_rng(seed)
    params = _params(rng, True, dynamic)
    _assert_bit_for_bit(Ekf2d(params, kernels=PLANAR), Ekf2d(params, kernels=planar_jit), _measurements(rng, 300))


@needs_ekf
@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_ahead_of_time_15_state_kernels_equal_the_jit_bit_for_bit(seed: int, dynamic: bool) -> None:
    # any mask, NaNs, gates, yaw past pi, variances from 1e-10 up, repeated times (test_ekf_jit's measurements)
    rng = np.random.default_rng(seed)
    params = _params(rng, False, dynamic)
    _assert_bit_for_bit(Ekf(params, kernels=EKF), Ekf(params, kernels=ekf_jit), _measurements_3d(rng, 300))


@needs_planar
@needs_ekf
def test_compiled_filters_take_the_modules_when_they_are_built() -> None:
    planar = EkfParams(two_d_mode=True)
    assert Ekf2d(planar, compiled=True)._jit is PLANAR
    assert Ekf2d(planar, native=True)._jit is PLANAR
    assert not Ekf2d(planar).compiled  # the reference stays numpy
    assert Ekf(EkfParams(), compiled=True)._jit is EKF
    assert not Ekf(EkfParams()).compiled


@pytest.mark.parametrize("make", ["Ekf2d(EkfParams(two_d_mode=True), native=True)",
                                  "Ekf2d(EkfParams(two_d_mode=True), compiled=True)",
                                  "Ekf(EkfParams(), compiled=True)"])
def test_a_filter_on_the_built_modules_never_imports_numba(make: str) -> None:
    code = ("import sys\n"
            "from roverd.core.ekf import Ekf, EkfParams\n"
            "from roverd.core.ekf2d import Ekf2d\n"
            f"f = {make}\n"
            "print(f.compiled, sorted(m for m in ('numba', 'llvmlite') if m in sys.modules))\n")
    if (PLANAR if make.startswith("Ekf2d") else EKF) is None:
        pytest.skip("not built")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         check=True).stdout.split(maxsplit=1)
    assert out == ["True", "[]\n"]


@pytest.mark.parametrize("kind", sorted(kernels_aot.KINDS))
def test_a_build_for_other_sources_is_not_read(kind: kernels_aot.Kind) -> None:
    assert kernels_aot.built_path(kind, "0123456789abcdef") is None
    path = kernels_aot.built_path(kind)
    if path is not None:  # kept under the digest of the kernel files' contents, for this numpy
        assert path.parent.name == f"aot-numpy-{np.__version__}"
        assert path.parent.parent.name == f"numba-{kernel_fingerprint()}"


def test_if_missing_reports_the_built_modules_without_building() -> None:
    if PLANAR is None or EKF is None:
        pytest.skip("not built")
    proc = subprocess.run([sys.executable, "-m", "roverd.core.kernels_aot", "--if-missing"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60, check=True)
    assert proc.stdout.splitlines() == [f"planar kernels: {kernels_aot.built_path('planar')}",
                                        f"15-state kernels: {kernels_aot.built_path('ekf')}"]


@pytest.mark.parametrize("kind", sorted(kernels_aot.KINDS))
def test_a_damaged_module_is_as_if_not_built(kind: kernels_aot.Kind, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    bad = tmp_path / f"{kernels_aot.KINDS[kind][0]}.cpython-311-x86_64-linux-gnu.so"
    bad.write_bytes(b"\x7fELF truncated")
    monkeypatch.setattr(kernels_aot, "built_path", lambda kind, fingerprint=None: bad)
    assert kernels_aot.load.__wrapped__(kind) is None
