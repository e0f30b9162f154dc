"""The control core's numba kernels: eager, cached, and still compiled eagerly where no cache can be written."""

import warnings

import numba
import numpy as np
import pytest
from numba import float64

from ssgmt_rt.control import _jit, grnn, hysteresis, nlms


def _kernels():
    for mod in (hysteresis, nlms, grnn):
        for name in dir(mod):
            obj = getattr(mod, name)
            if isinstance(obj, numba.core.registry.CPUDispatcher) and obj.__module__ == mod.__name__:
                yield obj


def test_every_kernel_is_compiled_at_import_with_a_cache():
    kernels = list(_kernels())
    assert len(kernels) >= 11
    for k in kernels:
        assert len(k.signatures) == 1 and k.overloads, k          # compiled (or loaded) already
        assert type(k._cache).__name__ != "NullCache", k
        assert not k.targetoptions.get("fastmath") and not k.targetoptions.get("parallel"), k


def test_no_writable_cache_location_compiles_eagerly_without_one(monkeypatch):
    def no_locator(self):
        raise RuntimeError("cannot cache function 'f': no locator available for file 'x.py'")

    monkeypatch.setattr(numba.core.dispatcher.Dispatcher, "enable_caching", no_locator)
    monkeypatch.setattr(_jit, "_warned", False)
    with pytest.warns(RuntimeWarning, match="NUMBA_CACHE_DIR"):
        @_jit.kernel(float64(float64[:]))
        def total(a):
            s = 0.0
            for v in a:
                s += v
            return s

    assert len(total.signatures) == 1 and type(total._cache).__name__ == "NullCache"
    assert total(np.arange(4.0)) == 6.0
    with pytest.raises(TypeError):                 # compilation is disabled: eager, not lazy
        total(np.arange(4))
    with warnings.catch_warnings():
        warnings.simplefilter("error")             # the warning is given once
        _jit.kernel(float64(float64))(lambda x: x + 1.0)


def test_other_errors_are_not_hidden(monkeypatch):
    def broken(self):
        raise RuntimeError("something else")

    monkeypatch.setattr(numba.core.dispatcher.Dispatcher, "enable_caching", broken)
    with pytest.raises(RuntimeError, match="something else"):
        _jit.kernel(float64(float64))(lambda x: x)


def test_division_by_zero_follows_numpy():
    f = _jit.kernel(float64(float64, float64))(lambda a, b: a / b)
    assert f(1.0, 0.0) == np.inf and np.isnan(f(0.0, 0.0))
