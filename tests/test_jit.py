"""Compiled CasADi functions: compiled once into the cache, loaded from it without a compiler."""

from __future__ import annotations

import shutil
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from terrainflight._util.jit import CACHE_ENV, compiled, jit_cache_dir

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="no C compiler (gcc)")


def _function(scale: float) -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function("jit_cache_test", [x], [scale * ca.sin(x) + ca.dot(x, x)])


def test_a_function_is_compiled_once_and_then_loaded_from_the_cache_without_a_compiler(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "cache"
    monkeypatch.setenv(CACHE_ENV, str(cache))
    assert jit_cache_dir() == cache
    x = np.array([0.3, -1.2, 2.0])
    first = compiled(_function(2.0), ["-O1"])
    libs = sorted(cache.glob("jit_cache_test-*.so"))
    assert len(libs) == 1 and first.is_a("External")
    np.testing.assert_allclose(
        np.asarray(first(x)).ravel(), np.asarray(_function(2.0)(x)).ravel(), rtol=1e-15
    )
    # no compiler now: the same source loads from the cache
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    again = compiled(_function(2.0), ["-O1"])
    np.testing.assert_array_equal(np.asarray(again(x)), np.asarray(first(x)))
    assert sorted(cache.glob("jit_cache_test-*.so")) == libs and not list(cache.glob(".*tmp"))
    # another function (other source) is not in the cache, and cannot be compiled
    with pytest.raises(RuntimeError, match="Compilation failed"):
        compiled(_function(3.0), ["-O1"])


def test_an_empty_cache_setting_compiles_into_the_scratch_folder_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(CACHE_ENV, "")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert jit_cache_dir() is None
    f = compiled(_function(1.5), ["-O0"])
    assert float(f(np.zeros(3))[0]) == 0.0
    assert not (tmp_path / "xdg").exists()
