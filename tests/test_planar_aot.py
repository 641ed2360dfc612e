"""The planar kernels compiled ahead of time: bit-identical to numba's JIT of the same functions, loaded without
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

from roverd.core import planar_aot, planar_jit
from roverd.core.ekf import STATE_SIZE, EkfParams
from roverd.core.ekf2d import Ekf2d
from roverd.core.kernel_cache import kernel_fingerprint
from tests.daemon import ROOT
from tests.test_planar_jit import _measurements

BUILT = planar_aot.load()


def test_make_builds_the_module() -> None:
    if BUILT is None and os.environ.get("CI") != "true":
        pytest.skip("not built: run `python -m roverd.core.planar_aot` (make does)")
    assert BUILT is not None, "the planar kernels are not built for these sources (make builds them)"
    assert planar_aot.built_path() is not None


needs_both = pytest.mark.skipif(BUILT is None or not planar_jit.AVAILABLE, reason="needs the module and numba")


@needs_both
@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_ahead_of_time_kernels_equal_the_jit_bit_for_bit(seed: int, dynamic: bool) -> None:
    rng = np.random.default_rng(seed)
    params = EkfParams(two_d_mode=True, dynamic_process_noise_covariance=dynamic,
                       initial_estimate_covariance=tuple(10 ** rng.uniform(-3, 0, STATE_SIZE)))
    aot, jit = Ekf2d(params, kernels=BUILT), Ekf2d(params, kernels=planar_jit)
    assert aot.compiled and jit.compiled
    accepted = 0
    for m in _measurements(rng, 300):
        ok = aot.process(m)
        assert ok == jit.process(m)
        accepted += ok
        assert np.array_equal(aot.planar_state, jit.planar_state)
        assert np.array_equal(aot.covariance, jit.covariance)
        later = m.t + 0.05
        assert aot.estimate(later) == jit.estimate(later)
    assert accepted > 0


@needs_both
def test_compiled_filters_take_the_module_when_it_is_built() -> None:
    params = EkfParams(two_d_mode=True)
    assert Ekf2d(params, compiled=True)._jit is BUILT
    assert Ekf2d(params, native=True)._jit is BUILT
    assert not Ekf2d(params).compiled  # the reference stays numpy


def test_a_native_filter_never_imports_numba() -> None:
    code = ("import sys\n"
            "from roverd.core.ekf import EkfParams\n"
            "from roverd.core.ekf2d import Ekf2d\n"
            "f = Ekf2d(EkfParams(two_d_mode=True), native=True)\n"
            "print(f.compiled, sorted(m for m in ('numba', 'llvmlite') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         check=True).stdout.split(maxsplit=1)
    assert out == [str(BUILT is not None), "[]\n"]


def test_a_build_for_other_sources_is_not_read() -> None:
    assert planar_aot.built_path("0123456789abcdef") is None
    path = planar_aot.built_path()
    if path is not None:  # kept under the digest of the kernel files' contents, for this numpy
        assert path.parent.name == f"aot-numpy-{np.__version__}"
        assert path.parent.parent.name == f"numba-{kernel_fingerprint()}"


def test_if_missing_reports_the_built_module_without_building() -> None:
    if BUILT is None:
        pytest.skip("not built")
    proc = subprocess.run([sys.executable, "-m", "roverd.core.planar_aot", "--if-missing"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60, check=True)
    assert proc.stdout.strip() == f"planar kernels: {planar_aot.built_path()}"


def test_a_damaged_module_is_as_if_not_built(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bad = tmp_path / f"{planar_aot.MODULE}.cpython-311-x86_64-linux-gnu.so"
    bad.write_bytes(b"\x7fELF truncated")
    monkeypatch.setattr(planar_aot, "built_path", lambda fingerprint=None: bad)
    assert planar_aot.load.__wrapped__() is None
