"""The FHOCP's shared pieces: the solve result, the shared structure and its key, the constraint points'
times, the parked-slot distance and the stdout guard (moved out of :mod:`dnmpc_gym.controllers.ocp`,
which re-exports them)."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from dnmpc_gym.controllers.memo import BoundedMemo
from dnmpc_gym.scenario import Scenario

__all__ = ["FAR", "FHOCPStructure", "SolveResult", "constraint_point_times", "quiet_stdout", "structure_key"]


class quiet_stdout:  # noqa: N801 - used like contextlib helpers
    """Silence C-level stdout for a block (qpOASES prints its errors and banner with
    printf whatever ``printLevel`` says: casadi/casadi#3522). Costs a few microseconds."""

    _libc = None
    _devnull = -1  # one descriptor of os.devnull, opened on first use and kept

    def __enter__(self):
        import ctypes
        import os
        import sys

        if quiet_stdout._libc is None:
            quiet_stdout._libc = ctypes.CDLL(None)
            quiet_stdout._devnull = os.open(os.devnull, os.O_WRONLY)
        sys.stdout.flush()
        self._saved = os.dup(1)
        os.dup2(quiet_stdout._devnull, 1)
        return self

    def __exit__(self, *exc):
        import os

        quiet_stdout._libc.fflush(None)
        os.dup2(self._saved, 1)
        os.close(self._saved)
        return False

#: held while a shared solver hands out a memory or is rebuilt (the coordinators may solve
#: agents of one structure in parallel threads)
_SHARED_LOCK = threading.Lock()

#: distance (m) at which unused slots are parked; their rows are then inactive.
FAR = 1.0e3


@dataclass
class SolveResult:
    """One solve: inputs ``(K, m)``, success flag, solver status, time (ms), iterations."""

    inputs: np.ndarray
    success: bool
    status: str
    solve_ms: float
    iterations: int
    lam_g: np.ndarray | None = None


@dataclass
class FHOCPStructure:
    """What agents of one structure share: the NLP, the compiled solver and helper functions."""

    solver: Any
    plugin: str
    opts: dict[str, Any]
    g_fun: Any
    traj_fun: Any
    kinds: list
    keep: np.ndarray
    point_times: np.ndarray
    n_g: int
    n_p: int
    n_slack: int
    build_s: float
    #: the own tube at the constraint points, ``tube_fun(vec(U), vec(c)) -> (P,)`` metres
    tube_fun: Any = None
    #: retired memories of the current solver, over all agents sharing it (see AgentOCP.reset_memory)
    n_retired: int = 0


def structure_key(scenario: Scenario, index: int, **options: Any) -> tuple:
    """The key under which agent ``index``'s FHOCP is shared: its dynamics, the scenario's
    obstacle and workspace centres, the sampling time and every :class:`AgentOCP` option."""
    cs = scenario.constraint_set()
    dyn = scenario.agents[index].dynamics
    return (
        repr(sorted(dyn.to_dict().items())),
        scenario.sampling_time,
        scenario.margin,
        cs.obstacle_centres.tobytes(),
        cs.workspace_centre.tobytes(),
        _options_repr(options),
    )


#: :func:`_options_repr` per options (their names, value types and values or, for other types, reprs)
_OPTIONS_REPR = BoundedMemo(256)
_EXACT_TYPES = (int, str, bool, type(None))


def _options_repr(options: dict[str, Any]) -> str:
    """``repr(sorted((k, repr(v)) for k, v in options.items()))``, remembered per the options: values of
    ``int``, ``str``, ``bool`` or ``None`` (whose repr their type and value decide) by value, any other by
    its repr (every agent of a build passes the same options)."""
    key = tuple((k, type(v), v) if type(v) in _EXACT_TYPES else (k, type(v), repr(v)) for k, v in options.items())
    return _OPTIONS_REPR.get_or_make(key, lambda: repr(sorted((k, repr(v)) for k, v in options.items())))


#: :func:`constraint_point_times` per ``(h, K, points_first, points_later)`` (a pure function of them:
#: every agent of a build asks for the same; each caller gets its own copy)
_POINT_TIMES = BoundedMemo(64)


def constraint_point_times(h: float, K: int, points_first: int, points_later: int) -> np.ndarray:
    """The FHOCP's constraint points (s after now): ``points_first`` in the applied interval,
    ``points_later`` in each later one, each interval's last point at its end (a new array)."""
    key = (type(h), h, type(K), K, type(points_first), points_first, type(points_later), points_later)
    return _POINT_TIMES.get_or_make(key, lambda: np.concatenate(
        [h / points_first * np.arange(1, points_first + 1)]
        + [k * h + h / points_later * np.arange(1, points_later + 1) for k in range(1, K)]
    )).copy()
