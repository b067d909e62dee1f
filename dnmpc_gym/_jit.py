"""numba's ``njit`` with the on-disk cache where the install allows one (shared by the compiled kernels).

numba's disk cache checks only the source file of the function it caches ("cache invalidation fails to
recognize changes in symbols defined in another file", numba's notes on caching): a kernel that calls
(and inlines) a compiled function of another module, or reads a constant of one, would load its stale
compiled code after that module changed. :func:`njit_cached` therefore keys each kernel's cache entry on a
digest of every source file the kernel can link: its own module and, transitively, the package modules
that module imports at its top level (``import m``, ``from m import f``; a name that is a class is not
followed: a kernel cannot call a Python class). :func:`linked_files` lists them; the digest goes into
the stamp numba compares before it loads an entry, so a change to any of them compiles the kernel anew
(and the entry is overwritten in place). Where numba's cache object does not have the expected layout
(another numba version), the kernel is compiled without the disk cache: slower to start, never stale.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import inspect
import sys
from collections.abc import Callable
from pathlib import Path

import numba

__all__ = ["njit_cached", "njit_free", "linked_files", "source_digest"]

_FILE_DIGESTS: dict[str, tuple[tuple[int, int], bytes]] = {}
_LINKED: dict[str, tuple[str, ...]] = {}  # module name -> its linked files


def _module_file(name: str) -> str | None:
    mod = sys.modules.get(name)
    path = getattr(mod, "__file__", None)
    if path is None:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            return None
        path = spec.origin if spec is not None else None
    return path if path is not None and path.endswith(".py") else None


def _top_imports(name: str, path: str) -> set[str]:
    """The package modules the module ``name`` (file ``path``) imports at its top level."""
    package = name.split(".")[0]
    try:
        tree = ast.parse(Path(path).read_text(encoding="utf-8"))
    except (OSError, SyntaxError):  # pragma: no cover - sources not on disk
        return set()
    out: set[str] = set()
    stack = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.If, ast.Try)):  # (top-level blocks; not function or class bodies)
            stack.extend(ast.iter_child_nodes(node))
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == package)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module is not None \
                and node.module.split(".")[0] == package:
            src = sys.modules.get(node.module)
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if sub in sys.modules or (src is not None and inspect.ismodule(getattr(src, a.name, None))):
                    out.add(sub)  # a module
                elif not (src is not None and inspect.isclass(getattr(src, a.name, None))):
                    out.add(node.module)  # a function or a constant of that module
    return out


def linked_files(module: str) -> tuple[str, ...]:
    """The source files a kernel defined in ``module`` can link (sorted): its own and, transitively, those of
    the package modules imported at the top level (see the module docstring)."""
    hit = _LINKED.get(module)
    if hit is not None:
        return hit
    seen: dict[str, str] = {}
    stack = [module]
    while stack:
        name = stack.pop()
        if name in seen:
            continue
        path = _module_file(name)
        if path is None:
            seen[name] = ""
            continue
        seen[name] = str(Path(path).resolve())
        stack.extend(_top_imports(name, path) - set(seen))
    files = tuple(sorted({p for p in seen.values() if p}))
    _LINKED[module] = files
    return files


def _file_digest(path: str) -> bytes:
    p = Path(path)
    try:
        st = p.stat()
        key = (st.st_mtime_ns, st.st_size)
        hit = _FILE_DIGESTS.get(path)
        if hit is not None and hit[0] == key:
            return hit[1]
        d = hashlib.sha1(p.read_bytes()).digest()
    except OSError:  # pragma: no cover - sources not on disk
        return path.encode()
    _FILE_DIGESTS[path] = (key, d)
    return d


def source_digest(files: tuple[str, ...]) -> str:
    """A digest of the contents of ``files``."""
    h = hashlib.sha1()
    for f in files:
        h.update(f.encode())
        h.update(_file_digest(f))
    return h.hexdigest()


def _njit(fn: Callable, **opts) -> Callable:  # pragma: no cover - depends on the environment
    try:
        disp = numba.njit(cache=True, nogil=True, **opts)(fn)
    except RuntimeError:  # no cache locator (read-only install)
        return numba.njit(cache=False, nogil=True, **opts)(fn)
    files = linked_files(fn.__module__)
    if len(files) > 1:  # other files can change what this kernel compiles to: they join its cache stamp
        cache_file = getattr(getattr(disp, "_cache", None), "_cache_file", None)
        if cache_file is None or not hasattr(cache_file, "_source_stamp"):  # another numba: no stale cache
            return numba.njit(cache=False, nogil=True, **opts)(fn)
        cache_file._source_stamp = (cache_file._source_stamp, source_digest(files))
    return disp


def njit_cached(fn: Callable) -> Callable:  # pragma: no cover - depends on the environment
    """``numba.njit(cache=True, nogil=True)(fn)``, its cache entry keyed on every file it can link
    (:func:`linked_files`); without the cache where numba finds no cache locator (a read-only install)."""
    return _njit(fn)


def njit_free(fn: Callable) -> Callable:  # pragma: no cover - depends on the environment
    """:func:`njit_cached` without numba's reference counts (``_nrt=False``), for a kernel that allocates
    nothing and sees only arrays its caller holds for the whole call: each array argument, view or
    tuple element of a compiled function otherwise costs two atomic updates per call (numba refuses to
    compile an allocation in such a kernel)."""
    return _njit(fn, _nrt=False)
