"""The compiled kernels' numba cache is keyed by the contents of every kernel file: numba itself checks only a
kernel's own file, so a kernel calling a changed helper in another file would run its stale compiled copy."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from roverd.core import jit_kernels
from roverd.core.kernel_cache import KERNEL_FILES, cache_dir, cache_dirs, kernel_fingerprint

CORE = Path(jit_kernels.__file__).parent


def _copy(tmp_path: Path) -> Path:
    for name in KERNEL_FILES:
        shutil.copy(CORE / name, tmp_path / name)
    return tmp_path


@pytest.mark.parametrize("edited", KERNEL_FILES)
def test_an_edit_to_any_kernel_file_changes_the_cache_key(tmp_path: Path, edited: str) -> None:
    directory = _copy(tmp_path)
    before = kernel_fingerprint(directory)
    assert before == kernel_fingerprint(CORE)  # the contents, not the place or the time stamps
    with (directory / edited).open("a") as handle:
        handle.write("\n# one more line\n")
    assert kernel_fingerprint(directory) != before


def test_the_cache_is_beside_the_module_when_writable_and_earlier_ones_are_removed(tmp_path: Path) -> None:
    stale = tmp_path / "__pycache__" / "numba-0123456789abcdef"
    stale.mkdir(parents=True)
    (stale / "k.nbi").write_bytes(b"old")
    got = cache_dir("fedcba9876543210", env={"XDG_CACHE_HOME": str(tmp_path / "user")}, module_dir=tmp_path)
    assert got == tmp_path / "__pycache__" / "numba-fedcba9876543210" and got.is_dir()
    assert not stale.exists()


def test_a_package_it_cannot_write_caches_in_the_users_cache(tmp_path: Path) -> None:
    # a package inside a zip file: nothing can be made beside it, whoever runs it (root included)
    package = tmp_path / "roverd.zip"
    package.write_bytes(b"PK")
    got = cache_dir("fedcba9876543210", env={"XDG_CACHE_HOME": str(tmp_path / "user")}, module_dir=package)
    assert got == tmp_path / "user" / "roverd" / "numba-fedcba9876543210" and got.is_dir()


def test_a_numba_cache_dir_the_user_set_gets_the_per_contents_subdirectory(tmp_path: Path) -> None:
    got = cache_dir("fedcba9876543210", env={"NUMBA_CACHE_DIR": str(tmp_path / "nc")}, module_dir=tmp_path)
    assert got == tmp_path / "nc" / "roverd" / "numba-fedcba9876543210"
    assert not (tmp_path / "__pycache__").exists()


def test_the_kernels_compile_into_the_directory_of_their_contents() -> None:
    numba = pytest.importorskip("numba")
    from roverd.core import planar_jit  # noqa: F401  (decorates its kernels, which reads the cache dir)

    expected = cache_dir(kernel_fingerprint())
    assert expected is not None and numba.config.CACHE_DIR == str(expected)


def test_the_lookup_finds_a_build_beside_the_package_when_the_service_sets_its_own_cache(tmp_path: Path) -> None:
    package = tmp_path / "site-packages" / "core"
    (package / "__pycache__" / "numba-fedcba9876543210").mkdir(parents=True)
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "var-cache"), "XDG_CACHE_HOME": str(tmp_path / "user")}
    assert list(cache_dirs("fedcba9876543210", env=env, module_dir=package)) == [
        package / "__pycache__" / "numba-fedcba9876543210"]
    (tmp_path / "var-cache" / "roverd" / "numba-fedcba9876543210").mkdir(parents=True)
    assert list(cache_dirs("fedcba9876543210", env=env, module_dir=package))[0] == (
        tmp_path / "var-cache" / "roverd" / "numba-fedcba9876543210")
    assert list(cache_dirs("0000000000000000", env=env, module_dir=package)) == []
