"""numba's disk cache never serves a kernel compiled against an older version of a function it calls.

numba checks only the cached function's own file; :mod:`dnmpc_gym._jit` adds a digest of every file the
kernel can link to the cache stamp. The first test edits a callee in another module of a small package
between two processes and checks the caller's result changes (and that an unchanged package still loads
from the cache); the second walks every cached kernel of the package and checks that each file whose
compiled functions it calls is covered by its cache key.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import numpy as np
import pytest
from numba.core.registry import CPUDispatcher

import dnmpc_gym
from dnmpc_gym import _jit
from dnmpc_gym.envs import _ct_loops, navigation_v0

ROOT = Path(dnmpc_gym.__file__).resolve().parent.parent

CALLER = """
from toypkg import callee
from toypkg.consts import SCALE
from dnmpc_gym._jit import njit_cached


@njit_cached
def g(x):
    return callee.f(x) * SCALE
"""

RUN = """
import sys
from toypkg import caller
v = caller.g(1.0)
print(v, caller.g.stats.cache_hits.get(caller.g.signatures[0], 0) if caller.g.signatures else 0)
"""


def _run(tmp: Path) -> tuple[float, int]:
    env = dict(os.environ, PYTHONPATH=f"{tmp}{os.pathsep}{ROOT}", NUMBA_CACHE_DIR=str(tmp / "cache"))
    out = subprocess.run([sys.executable, "-c", RUN], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    v, hits = out.stdout.split()
    return float(v), int(hits)


def test_editing_a_callee_in_another_module_recompiles_the_caller(tmp_path):
    pkg = tmp_path / "toypkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "callee.py").write_text("from dnmpc_gym._jit import njit_cached\n\n\n@njit_cached\ndef f(x):\n"
                                   "    return x + 1.0\n")
    (pkg / "consts.py").write_text("SCALE = 2.0\n")
    (pkg / "caller.py").write_text(textwrap.dedent(CALLER))
    assert _run(tmp_path) == (4.0, 0)  # compiled
    assert _run(tmp_path) == (4.0, 1)  # loaded from the disk cache
    (pkg / "callee.py").write_text("from dnmpc_gym._jit import njit_cached\n\n\n@njit_cached\ndef f(x):\n"
                                   "    return x + 10.0\n")  # the callee changes, the caller's file does not
    assert _run(tmp_path) == (22.0, 0)
    assert _run(tmp_path) == (22.0, 1)
    (pkg / "consts.py").write_text("SCALE = 3.0\n")  # a constant the kernel froze at compile time
    assert _run(tmp_path) == (33.0, 0)


_CT_FILES = ("_ct_loops.py", "_ct_core.py", "_ct_scalar.py", "_ct_search.py", "_ct_taylor.py")


def _codes(code: types.CodeType):
    yield code
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            yield from _codes(c)


def _called_files(disp, seen: dict) -> set[str]:
    """The source files of every compiled function ``disp`` calls (directly, through a module attribute,
    transitively)."""
    key = id(disp)
    if key in seen:
        return seen[key]
    seen[key] = out = {str(Path(disp.py_func.__code__.co_filename).resolve())}
    names = {n for c in _codes(disp.py_func.__code__) for n in c.co_names}
    glb = disp.py_func.__globals__
    for n in names:
        v = glb.get(n)
        cands = [v] if isinstance(v, CPUDispatcher) else (
            [getattr(v, m, None) for m in names] if isinstance(v, types.ModuleType) else [])
        for c in cands:
            if isinstance(c, CPUDispatcher) and c is not disp:
                out |= _called_files(c, seen)
    return out


def _covered_files(disp) -> set[str]:
    """The files whose changes reach ``disp``'s cache key."""
    own = {str(Path(disp.py_func.__code__.co_filename).resolve())}
    cache_file = getattr(getattr(disp, "_cache", None), "_cache_file", None)
    stamp = getattr(cache_file, "_source_stamp", None)
    files = _jit.linked_files(disp.py_func.__module__)
    if isinstance(stamp, tuple) and stamp[1] == _jit.source_digest(files):
        return set(files) | own
    if disp.py_func.__qualname__.endswith(_ct_loops._digest()):  # the continuous check's own digest in its names
        return {str(Path(_ct_loops.__file__).with_name(f).resolve()) for f in _CT_FILES}
    return own


def test_every_cached_kernel_is_keyed_on_the_files_it_calls():
    for acc_env in (navigation_v0.vector_env(num_envs=2, scenario="paper"),
                    navigation_v0.vector_env(num_envs=2, scenario="random", random_kwargs={"n_agents": 4})):
        acc_env.reset(seed=0)
        acc_env.step(np.zeros((2, acc_env.num_agents, 2)))
    import dnmpc_gym.training._prior_kernel  # noqa: F401  (its kernels too)

    found, seen = [], {}
    for name, mod in list(sys.modules.items()):
        if not name.startswith("dnmpc_gym"):
            continue
        for v in list(vars(mod).values()):
            if isinstance(v, CPUDispatcher) and type(getattr(v, "_cache", None)).__name__ == "FunctionCache":
                found.append(v)
    if not found:  # pragma: no cover - a read-only install compiles without the disk cache
        pytest.skip("no kernel is cached on disk in this install")
    assert len(found) > 30
    names = {d.py_func.__qualname__ for d in found}
    assert {"post_rows", "geometry_kernel", "vector_outputs"} <= names
    bad = []
    for d in found:
        missing = _called_files(d, seen) - _covered_files(d)
        if missing:
            bad.append((d.py_func.__qualname__, sorted(Path(m).name for m in missing)))
    assert not bad, f"kernels whose cache ignores files they call: {bad}"
