"""The copies' random streams: one ``numpy.random.Generator`` per copy, and their raw PCG64 states.

With the numba back-end the ``"ball"`` draws run on the copies' PCG64 states
held as a ``(B, 4)`` ``uint64`` array (:mod:`dnmpc_gym.envs._pcg`): a copy is
*hot* while that array is authoritative for it. :meth:`CopyStreams.generators`
writes the hot states back first, so the ``Generator`` objects a caller sees
are always up to date.
"""

from __future__ import annotations

import numpy as np

from dnmpc_gym.envs import _pcg

__all__ = ["CopyStreams"]


class CopyStreams:
    """``B`` independent streams (a fresh ``SeedSequence`` unless reseeded)."""

    def __init__(self, num_envs: int) -> None:
        self.B = int(num_envs)
        self._gens = [np.random.default_rng(s) for s in np.random.SeedSequence().spawn(self.B)]
        #: the copies' PCG64 states for the compiled draws (authoritative where ``hot``)
        self.st = np.zeros((self.B, 4), np.uint64)
        self.hot = np.zeros(self.B, bool)
        self.all_hot = False

    @property
    def raw(self) -> list[np.random.Generator]:
        """The generator objects as they are (for draws that use no random numbers)."""
        return self._gens

    def generators(self) -> list[np.random.Generator]:
        """The copies' generators, brought up to date with the compiled draws."""
        self.cool(np.flatnonzero(self.hot))
        return self._gens

    def replace(self, gens: list[np.random.Generator]) -> None:
        self._gens = list(gens)
        self.hot[...] = False
        self.all_hot = False

    def fresh(self) -> None:
        """New independent streams for every copy."""
        self.replace([np.random.default_rng(s) for s in np.random.SeedSequence().spawn(self.B)])

    def seed(self, b: int, seed: int) -> None:
        """Copy ``b`` draws from ``numpy.random.default_rng(seed)`` from now on."""
        self._gens[b] = np.random.default_rng(seed)
        self.hot[b] = False
        self.all_hot = False

    def generator(self, b: int) -> np.random.Generator:
        """Copy ``b``'s generator, up to date."""
        if self.hot[b]:
            self.cool(np.array([b]))
        return self._gens[b]

    def cool(self, idx: np.ndarray) -> None:
        """Write the PCG64 states of the copies ``idx`` back into their generators."""
        if idx.size:
            _pcg.store_states(self._gens, idx, self.st)
            self.hot[idx] = False
            self.all_hot = False

    def heat(self) -> bool:
        """Load every cold copy's PCG64 state into :attr:`st`; False if a generator is not PCG64."""
        if not self.all_hot:
            cold = np.flatnonzero(~self.hot)
            if not all(_pcg.usable(self._gens[b]) for b in cold.tolist()):
                return False
            _pcg.load_states(self._gens, cold, self.st)
            self.hot[cold] = True
            self.all_hot = True
        return True

    def __getstate__(self) -> dict:
        self.cool(np.flatnonzero(self.hot))
        return self.__dict__.copy()
