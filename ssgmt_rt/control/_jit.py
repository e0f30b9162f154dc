"""``kernel(signature)``: how the control core compiles its per-tick kernels with numba.

- eager: an explicit signature, so each kernel is compiled, or loaded from numba's on-disk cache, when
  its module is imported, and compilation is then disabled (a call with other types is a TypeError,
  never a compilation): no JIT pause can hit the loop's first tick;
- ``cache=True``: the compiled code is kept next to the source (``__pycache__``) or, where that is
  not writable, in numba's user-wide cache (``NUMBA_CACHE_DIR``, default ``~/.cache/numba``);
- no fastmath (IEEE arithmetic, in the order written), no parallel (no threads);
- numpy's error model: a float division by zero gives inf/NaN as numpy does, not ZeroDivisionError.

Where numba finds no writable cache location at all (a read-only install run as a user without a
writable home, e.g. a service with ``ProtectSystem=strict`` and ``ProtectHome=yes`` and no
``NUMBA_CACHE_DIR``), the kernels are compiled at import without a cache (a second or two longer to
start; still before any tick) and a warning says so once.
"""

from __future__ import annotations

import warnings

import numba

__all__ = ["kernel"]

_OPTIONS = dict(error_model="numpy", fastmath=False, parallel=False, nogil=False)
_warned = False


def kernel(signature):
    """Decorator: ``numba.njit(signature, cache=True, ...)`` (see the module docstring)."""

    def decorate(fn):
        global _warned
        try:
            return numba.njit(signature, cache=True, **_OPTIONS)(fn)
        except RuntimeError as exc:          # "cannot cache function ...: no locator available"
            if "cannot cache" not in str(exc):
                raise
            if not _warned:
                _warned = True
                warnings.warn(f"numba found no writable cache location ({exc}); the control kernels are "
                              "compiled at every start (set NUMBA_CACHE_DIR to a writable directory)",
                              RuntimeWarning, stacklevel=2)
            return numba.njit(signature, cache=False, **_OPTIONS)(fn)

    return decorate
