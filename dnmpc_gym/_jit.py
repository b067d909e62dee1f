"""numba's ``njit`` with the on-disk cache where the install allows one (shared by the compiled kernels)."""

from __future__ import annotations

from collections.abc import Callable

import numba


def njit_cached(fn: Callable) -> Callable:  # pragma: no cover - depends on the environment
    """``numba.njit(cache=True, nogil=True)(fn)``; without the cache where numba finds no cache locator
    (a read-only install)."""
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # no cache locator (read-only install)
        return numba.njit(cache=False, nogil=True)(fn)
