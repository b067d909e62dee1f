"""The group schedule's chunks of delays checked a part at a time give the whole chunk's first clear delay.

``group_schedule`` checks each chunk of 16 delays ``_SUB_CHUNK`` at a time and stops at the first part
with a clear delay; compared with one :func:`chunk_clear` call over the whole chunk (the code before)
on the chunk calls of builds and on constructed chunks, and shown to fail on a broken part check.
"""

from __future__ import annotations

import numpy as np
import pytest

import dnmpc_gym.controllers.group_schedule as gs
from dnmpc_gym import swarms
from dnmpc_gym.controllers._group_kernel import chunk_clear
from dnmpc_gym.controllers.guidance import Guidance


def _first(ok: np.ndarray) -> int:
    return int(np.argmax(ok)) if ok.any() else -1


def _chunk_calls(make, monkeypatch) -> list:
    calls = []

    def record(*args):
        calls.append([a.copy() if isinstance(a, np.ndarray) else a for a in args])
        return chunk_clear(*args)

    monkeypatch.setattr(gs, "chunk_clear", record)
    g = Guidance(make())
    return calls, g


@pytest.mark.parametrize("make", [lambda: swarms.crossing_flows(200, seed=5), lambda: swarms.crossing_flows(120, seed=2),
                                  lambda: swarms.crossing_flows(60, seed=0, n_flows=3)])
def test_parts_give_the_whole_chunks_first_clear_delay(make, monkeypatch):
    calls, _ = _chunk_calls(make, monkeypatch)
    assert calls, "the build made no group schedule"
    checked = found = 0
    for a in calls:
        lo = a[0] - (a[0] % 16)
        idx = a[7]
        n_rows = min(16, len(idx) - lo)
        whole = _first(chunk_clear(lo, n_rows, *a[2:]))
        # the parts, as group_schedule checks them
        got = -1
        for s0 in range(0, n_rows, gs._SUB_CHUNK):
            part = chunk_clear(lo + s0, min(gs._SUB_CHUNK, n_rows - s0), *a[2:])
            if part.any():
                got = s0 + _first(part)
                break
        assert got == whole
        checked += 1
        found += whole >= 0
        # every single delay's verdict is the whole chunk's
        ok = chunk_clear(lo, n_rows, *a[2:])
        for r in range(n_rows):
            assert chunk_clear(lo + r, 1, *a[2:])[0] == ok[r]
    assert checked and found


def test_the_schedule_with_parts_is_the_reference_loops(monkeypatch):
    """The whole group schedule (compiled parts) against the loop over the members (the reference)."""
    sc = swarms.crossing_flows(100, seed=4)
    fast = Guidance(sc)
    monkeypatch.setattr(gs, "_COMPILED", False)
    ref = Guidance(sc)
    assert fast.schedule_report == ref.schedule_report and fast.mode == ref.mode
    for a, b in zip(fast.paths, ref.paths, strict=True):
        assert a.times.tobytes() == b.times.tobytes() and a.points.tobytes() == b.points.tobytes()


def test_a_broken_part_check_is_caught(monkeypatch):
    """Parts that lose their first clear delay change the schedule (the comparison can fail)."""
    sc = swarms.crossing_flows(200, seed=5)
    want = Guidance(sc).schedule_report

    def late(*args):
        ok = chunk_clear(*args)
        if ok.any():
            ok[int(np.argmax(ok))] = False  # the first clear delay missed
        return ok

    monkeypatch.setattr(gs, "chunk_clear", late)
    assert Guidance(sc).schedule_report != want
