"""Small helpers of the renderer: the backend test, agent colours, and status text pasted into
frames with FreeType directly (:class:`FastText`)."""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any

import matplotlib
import numpy as np
from matplotlib.colors import LinearSegmentedColormap

__all__ = ["FastText", "agent_colours", "backend_is_interactive"]

_NON_INTERACTIVE = {"agg", "cairo", "pdf", "pgf", "ps", "svg", "template", "module://matplotlib_inline.backend_inline"}


def backend_is_interactive() -> bool:
    """Whether matplotlib's current backend can open a window."""
    try:
        from matplotlib.backends import BackendFilter, backend_registry

        non_interactive = set(backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE))
    except ImportError:  # matplotlib < 3.9
        non_interactive = set(_NON_INTERACTIVE)
    backend = str(matplotlib.get_backend()).lower()
    return backend not in non_interactive and backend not in _NON_INTERACTIVE



def agent_colours(n: int) -> np.ndarray:
    """``(n, 4)`` RGBA colours, one per agent: tab10 up to 10 agents, tab20 up to 20; beyond, the
    perceptually ordered ``turbo`` map at golden-ratio steps (``k * 0.618... mod 1``), so that no two
    agents share a colour and agents of nearby indices (often neighbours in a swarm) differ."""
    if n <= 20:
        cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
        return np.array([cmap(k) for k in range(n)])
    # turbo's 256 entries interpolated, so that more than 256 agents still get distinct colours
    cmap = LinearSegmentedColormap.from_list("turbo_fine", matplotlib.colormaps["turbo"].colors, N=4096)
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    return np.array([cmap(0.05 + 0.9 * ((k * golden) % 1.0)) for k in range(n)])



class FastText:
    """Status text pasted into finished frames, rendered with FreeType directly.

    Matplotlib's Text artist costs about 2-3 ms per short line per frame; one
    FreeType call costs about 0.4 ms and repeated strings come from a cache.
    Used for the status lines of ``rgb_array`` frames only; if FreeType is not
    usable the renderer falls back to Text artists.
    """

    def __init__(self, size: float = 8.0, dpi: float = 100.0) -> None:
        from matplotlib import font_manager, ft2font

        path = font_manager.findfont(font_manager.FontProperties(size=size))
        self.font = ft2font.FT2Font(path)  # a private instance: matplotlib's own is shared
        self.size, self.dpi = float(size), float(dpi)
        self.cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self.mask("t = 0.00 s")  # fail now, not while drawing, if FreeType is unusable

    def mask(self, line: str) -> np.ndarray:
        """``(h, w)`` float coverage in [0, 1] of one line of text."""
        hit = self.cache.get(line)
        if hit is not None:
            self.cache.move_to_end(line)
            return hit
        font = self.font
        font.set_size(self.size, self.dpi)
        font.set_text(line, 0.0)
        font.draw_glyphs_to_bitmap(antialiased=True)
        m = np.asarray(font.get_image(), dtype=float) / 255.0
        self.cache[line] = m
        if len(self.cache) > 512:
            self.cache.popitem(last=False)
        return m

    def paste(self, frame: np.ndarray, text: str, x: int, y: int, colour: Any, align: str = "left") -> None:
        """Blend ``text`` into ``frame`` (in place), top edge at row ``y``, left (or right) edge at ``x``."""
        rgb = np.asarray(matplotlib.colors.to_rgb(colour)) * 255.0
        H, W = frame.shape[:2]
        line_h = int(round(self.size * self.dpi / 72.0 * 1.3))
        for k, line in enumerate(text.split("\n")):
            if not line:
                continue
            m = self.mask(line)
            h, w = m.shape
            x0 = x - w if align == "right" else x
            y0 = y + k * line_h
            xa, ya = max(x0, 0), max(y0, 0)
            xb, yb = min(x0 + w, W), min(y0 + h, H)
            if xb <= xa or yb <= ya:
                continue
            a = m[ya - y0 : yb - y0, xa - x0 : xb - x0, None]
            region = frame[ya:yb, xa:xb]
            region[...] = (region * (1.0 - a) + rgb * a + 0.5).astype(np.uint8)
