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


def njit_free(fn: Callable) -> Callable:  # pragma: no cover - depends on the environment
    """:func:`njit_cached` without numba's reference counts (``_nrt=False``), for a kernel that allocates
    nothing and sees only arrays its caller holds for the whole call: each array argument, view or
    tuple element of a compiled function otherwise costs two atomic updates per call (numba refuses to
    compile an allocation in such a kernel)."""
    try:
        return numba.njit(cache=True, nogil=True, _nrt=False)(fn)
    except RuntimeError:  # no cache locator (read-only install)
        return numba.njit(cache=False, nogil=True, _nrt=False)(fn)
