"""Matplotlib rendering of ``navigation_v0`` (Agg, no pygame) and episode videos.

:class:`Renderer` draws one frame of an environment:

* the workspace ball (its x-y disc in 3-D), the obstacles (grey), each
  agent's goal (a cross and a dashed circle of radius r_i in the agent's
  colour);
* each agent as a disc of radius r_i (red edge while it violates a spec),
  its heading (unicycle: the angle of the state; other models: the direction
  of the last applied input) and its sensing range d_i (light disc);
* a link for every neighbour pair (j in N_i or i in N_j), coloured by the
  connectivity slack: green with the pair far inside the band
  ``(r_i + r_j, d)``, red as the distance approaches the sensing range ``d``
  (the smaller d of the two directions that hold), thick red once broken;
* the trails (``env.trails``, positions at every control sample), the time,
  the step and the violated specs of the last step;
* optional overlays drawn on top (see :meth:`Renderer.draw`).

3-D scenarios are drawn as their x-y projection.

Speed: the static part (workspace, obstacles, goals, axes) is rendered once
into a background that is restored for every frame; only the moving artists
are redrawn (blitting), about 4 ms per 800-pixel frame for the paper
scenario (``bench/env_speed.py --render``).

The renderer never changes matplotlib's global backend. ``rgb_array`` frames
come from a private Agg canvas; ``human`` mode opens a pyplot window only when
the current backend is interactive and is a silent no-op otherwise (e.g. on a
headless machine, where matplotlib picks Agg).

Videos (:func:`save_video`, :func:`record_episode`) live in
:mod:`dnmpc_gym.envs.video` and are re-exported here.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, FancyArrow

from dnmpc_gym.envs._raster import FastText as _FastText
from dnmpc_gym.envs._raster import agent_colours as _agent_colours
from dnmpc_gym.envs._raster import backend_is_interactive
from dnmpc_gym.envs.video import record_episode, save_video

__all__ = ["Renderer", "save_video", "record_episode", "backend_is_interactive"]

#: above this many agents (obstacles) the renderer leaves out sensing discs (obstacle labels).
SWARM_SIZE = 20


class Renderer:
    """Draws frames of a :class:`~dnmpc_gym.envs.navigation_v0.NavigationEnv`.

    Args:
        scenario: the scenario to draw (the renderer follows ``env.scenario``
            if it changes, e.g. random scenarios at reset).
        human: draw into a window (if the backend is interactive) instead of
            returning arrays.
        fps: frames per second of the window in human mode.
        width: frame width in pixels; the height follows the view's aspect
            (both multiples of 16, which video encoders like).
        view: ``"auto"`` (starts, goals and obstacles with room around them,
            grown when an agent leaves it) or ``"workspace"`` (the whole
            workspace ball).
    """

    def __init__(
        self,
        scenario: Any,
        human: bool = False,
        fps: float = 10,
        width: int = 800,
        view: str = "auto",
    ) -> None:
        if view not in ("auto", "workspace"):
            raise ValueError(f"view must be 'auto' or 'workspace', got {view!r}")
        self.human = bool(human)
        self.fps = float(fps)
        self.width = int(width)
        self.view = view
        self.fig: Figure | None = None
        self._noop = self.human and not backend_is_interactive()
        self.scenario = None
        if not self._noop:
            self._setup(scenario)

    # -- set-up -----------------------------------------------------------
    def _view_box(self, scenario: Any) -> np.ndarray:
        """``[[xmin, ymin], [xmax, ymax]]`` of the view, metres."""
        cs = scenario.constraint_set()
        wc = cs.workspace_centre[:2]
        wr = cs.workspace_radius
        ws_box = np.array([wc - wr, wc + wr])
        if self.view == "workspace":
            return ws_box
        pad = float(np.max(cs.sensing_ranges))
        pts = [scenario.start_positions()[:, :2], scenario.goal_positions()[:, :2]]
        lo = np.min(np.vstack(pts), axis=0) - pad
        hi = np.max(np.vstack(pts), axis=0) + pad
        if len(cs.obstacle_radii):
            oc = cs.obstacle_centres[:, :2]
            orad = cs.obstacle_radii[:, None]
            lo = np.minimum(lo, np.min(oc - orad, axis=0) - 0.5)
            hi = np.maximum(hi, np.max(oc + orad, axis=0) + 0.5)
        return np.array([np.maximum(lo, ws_box[0]), np.minimum(hi, ws_box[1])])

    def _setup(self, scenario: Any) -> None:
        self.scenario = scenario
        self.cs = cs = scenario.constraint_set()
        self.N = N = scenario.n_agents
        self.colours = _agent_colours(N)
        self._box = self._view_box(scenario)
        span = self._box[1] - self._box[0]
        aspect = float(np.clip(span[1] / span[0], 0.35, 1.25))
        w = self.width
        h = int(round(w * aspect / 16.0)) * 16
        dpi = 100
        if self.fig is None:
            if self.human:
                import matplotlib.pyplot as plt

                self.fig = plt.figure(figsize=(w / dpi, h / dpi), dpi=dpi)
                self.canvas = self.fig.canvas
            else:
                self.fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
                self.canvas = FigureCanvasAgg(self.fig)
        else:
            self.fig.clear()
            self.fig.set_size_inches(w / dpi, h / dpi)
        fig = self.fig
        ax = self.ax = fig.add_axes(self._AXES_RECT)
        self._px_aspect = (self._AXES_RECT[3] * h) / (self._AXES_RECT[2] * w)
        self._box = self._fit_aspect(self._box)
        ax.tick_params(labelsize=7, direction="in", length=3)
        ax.set_facecolor("white")
        self._set_limits(self._box)

        # Static artists (part of the background).
        wc = cs.workspace_centre[:2]
        ax.add_patch(Circle(wc, cs.workspace_radius, facecolor="#f7f7f2", edgecolor="0.25", lw=1.5, zorder=0))
        # A swarm stays readable: above SWARM_SIZE agents no sensing discs, thinner lines and
        # smaller goal marks; above SWARM_SIZE obstacles no obstacle labels.
        dense = N > SWARM_SIZE
        label_obstacles = len(cs.obstacle_radii) <= SWARM_SIZE
        for k, (c, r) in enumerate(zip(cs.obstacle_centres, cs.obstacle_radii, strict=True)):
            ax.add_patch(Circle(c[:2], r, facecolor="0.55", edgecolor="0.3", lw=1.0, zorder=1))
            if label_obstacles:
                ax.text(c[0], c[1], f"O{k}", ha="center", va="center", fontsize=7, color="white", zorder=1.1)
        goals = scenario.goal_positions()[:, :2]
        for i in range(N):
            ax.add_patch(
                Circle(goals[i], cs.radii[i], fill=False, ls="--", lw=0.4 if dense else 0.8,
                       edgecolor=self.colours[i], zorder=2)
            )
        ax.scatter(goals[:, 0], goals[:, 1], marker="x", s=8 if dense else 25, c=self.colours, zorder=2,
                   linewidths=0.8 if dense else 1.2)

        # Moving artists (animated: left out of the background, drawn per frame).
        zeros = np.zeros((N, 2))
        self._sensing = EllipseCollection(
            2 * cs.sensing_ranges, 2 * cs.sensing_ranges, np.zeros(N), units="xy", offsets=zeros,
            offset_transform=ax.transData, facecolors=self._alpha(0.05), edgecolors=self._alpha(0.3),
            linewidths=0.6, zorder=3, animated=True,
        )
        self._sensing.set_visible(not dense)
        self._trails = [
            Line2D([], [], color=self.colours[i], lw=1.0, alpha=0.7, zorder=4, animated=True) for i in range(N)
        ]
        pairs = set()
        index = {a: k for k, a in enumerate(scenario.agent_names)}
        for i, a in enumerate(scenario.agent_names):
            for b in scenario.neighbour_sets[a]:
                j = index[b]
                pairs.add((min(i, j), max(i, j)))
        self._pairs = np.array(sorted(pairs), dtype=int).reshape(-1, 2)
        # colour scale of a link: from the pair's keep-out bound to the nearer of its keep-in bounds
        self._pair_limit = np.array(
            [min(cs.pair_bounds(i, j)[1], cs.pair_bounds(j, i)[1]) for i, j in self._pairs], dtype=float
        )
        self._pair_floor = np.array([cs.pair_bounds(i, j)[0] for i, j in self._pairs], dtype=float)
        self._links = LineCollection([], linewidths=1.6, zorder=5, animated=True)
        self._bodies = EllipseCollection(
            2 * cs.radii, 2 * cs.radii, np.zeros(N), units="xy", offsets=zeros, offset_transform=ax.transData,
            facecolors=self._alpha(0.85), edgecolors="k", linewidths=0.4 if dense else 0.8, zorder=6, animated=True,
        )
        self._headings = LineCollection([], colors="k", linewidths=1.6, zorder=7, animated=True)
        self._heads = PolyCollection([], facecolors="k", edgecolors="none", zorder=7, animated=True)
        self._text = ax.text(
            0.01, 0.985, "", transform=ax.transAxes, ha="left", va="top", fontsize=8, zorder=10, animated=True,
        )
        self._vtext = ax.text(
            0.99, 0.985, "", transform=ax.transAxes, ha="right", va="top", fontsize=8, color="#c00000",
            zorder=10, animated=True,
        )
        for art in (self._sensing, self._links, self._bodies, self._headings, self._heads):
            ax.add_collection(art, autolim=False)
        for line in self._trails:
            ax.add_line(line)
        self._fast_text = None
        if not self.human:
            try:
                self._fast_text = _FastText(8.0, dpi)
            except Exception:  # noqa: BLE001 - any FreeType trouble: use Text artists
                self._fast_text = None
        self._plan_lines: dict[str, Line2D] = {}
        self._link_cmap = matplotlib.colormaps["RdYlGn"]
        self._background = None
        self._shown = False

    _AXES_RECT = (0.055, 0.06, 0.935, 0.925)

    def _fit_aspect(self, box: np.ndarray) -> np.ndarray:
        """Grow ``box`` symmetrically so that one metre is as many pixels on both axes."""
        box = np.array(box, dtype=float)
        span = box[1] - box[0]
        centre = box.mean(axis=0)
        if span[1] / span[0] < self._px_aspect:
            span[1] = span[0] * self._px_aspect
        else:
            span[0] = span[1] / self._px_aspect
        return np.array([centre - span / 2, centre + span / 2])

    def _alpha(self, alpha: float) -> np.ndarray:
        c = self.colours.copy()
        c[:, 3] = alpha
        return c

    def _set_limits(self, box: np.ndarray) -> None:
        self._box = box
        self.ax.set_xlim(box[0, 0], box[1, 0])
        self.ax.set_ylim(box[0, 1], box[1, 1])
        self._background = None

    def _ensure_visible(self, P: np.ndarray) -> None:
        """Grow the view (within the workspace) when an agent leaves it."""
        r = self.cs.radii[:, None]
        lo = np.min(P - r, axis=0)
        hi = np.max(P + r, axis=0)
        if np.all(lo >= self._box[0]) and np.all(hi <= self._box[1]):
            return
        wc, wr = self.cs.workspace_centre[:2], self.cs.workspace_radius
        new_lo = np.maximum(np.minimum(self._box[0], lo - 1.0), wc - wr - 1.0)
        new_hi = np.minimum(np.maximum(self._box[1], hi + 1.0), wc + wr + 1.0)
        new = self._fit_aspect(np.array([new_lo, new_hi]))
        if np.allclose(new, self._box):
            return
        self._set_limits(new)

    # -- drawing ----------------------------------------------------------
    def draw(self, env: Any, overlays: Mapping[str, Any] | None = None) -> np.ndarray | None:
        """Draw the env's current state and return an ``(H, W, 3)`` uint8 frame.

        Args:
            env: the environment (``scenario``, ``positions()``,
                ``agent_states()``, ``trails``, ``t``, ``steps``,
                ``max_steps``, ``last_actions``, ``last_violations``).
            overlays: drawn on top, all keys optional:

                * ``"plans"``: ``{agent: (K, n) array}`` predicted positions
                  per agent (e.g. the DNMPC's plan), dashed in its colour;
                * ``"arrows"``: ``[(start (n,), vec (n,), colour, label)]``
                  (e.g. an RL action and its safety-filtered version);
                * ``"text"``: a line of text under the time.

        In human mode the frame goes to the window and ``None`` is returned
        (always ``None`` when the backend is not interactive).
        """
        if self._noop:
            return None
        if env.scenario is not self.scenario:
            self._setup(env.scenario)
        overlays = overlays or {}
        ax = self.ax
        P = np.asarray(env.positions())[:, :2]
        if self.view == "auto":
            self._ensure_visible(P)
        if self._background is None:
            self.canvas.draw()
            self._background = self.canvas.copy_from_bbox(self.fig.bbox)
        self.canvas.restore_region(self._background)

        # Sensing ranges, trails, links, bodies, headings.
        self._sensing.set_offsets(P)
        ax.draw_artist(self._sensing)
        trails = getattr(env, "trails", None)
        if trails:
            T = np.asarray(trails)[..., :2]
            for i, line in enumerate(self._trails):
                line.set_data(T[:, i, 0], T[:, i, 1])
                ax.draw_artist(line)
        if len(self._pairs):
            a, b = self._pairs[:, 0], self._pairs[:, 1]
            full = np.asarray(env.positions())
            dist = np.linalg.norm(full[a] - full[b], axis=1)
            slack = (self._pair_limit - dist) / np.maximum(self._pair_limit - self._pair_floor, 1e-9)
            colours = self._link_cmap(np.clip(slack, 0.0, 1.0))
            broken = dist >= self._pair_limit
            self._links.set_segments(np.stack([P[a], P[b]], axis=1))
            self._links.set_colors(colours)
            self._links.set_linewidths(np.where(broken, 3.0, 1.6))
            ax.draw_artist(self._links)
        violating = set(getattr(env, "last_violations", {}) or {})
        names = self.scenario.agent_names
        self._bodies.set_offsets(P)
        self._bodies.set_edgecolors(["#d00000" if n in violating else "k" for n in names])
        self._bodies.set_linewidths([2.0 if n in violating else 0.8 for n in names])
        ax.draw_artist(self._bodies)
        shafts, heads = self._heading_arrows(env, P)
        self._headings.set_segments(shafts)
        ax.draw_artist(self._headings)
        self._heads.set_verts(heads)
        ax.draw_artist(self._heads)

        # Overlays.
        temporary = self._draw_overlays(overlays)

        # Text.
        t = float(getattr(env, "t", 0.0))
        steps = getattr(env, "steps", 0)
        max_steps = getattr(env, "max_steps", None)
        line = f"t = {t:.2f} s  step {steps}" + (f"/{max_steps}" if max_steps else "")
        if overlays.get("text"):
            line += "\n" + str(overlays["text"])
        vline = ""
        if violating:
            viol = env.last_violations
            vline = "violated: " + ", ".join(sorted({v["spec"] for vs in viol.values() for v in vs}))
        fast = self._fast_text
        if fast is None:
            self._text.set_text(line)
            ax.draw_artist(self._text)
            if vline:
                self._vtext.set_text(vline)
                ax.draw_artist(self._vtext)
        for art in temporary:
            art.remove()

        if self.human:
            self.canvas.blit(self.fig.bbox)
            self.canvas.flush_events()
            if not self._shown:
                import matplotlib.pyplot as plt

                plt.show(block=False)
                self._shown = True
            import matplotlib.pyplot as plt

            plt.pause(1.0 / max(self.fps, 1e-3))
            return None
        buf = np.asarray(self.canvas.buffer_rgba())
        # Stacking the three planes is ~6x faster than copying the strided RGB view.
        frame = np.stack([buf[..., 0], buf[..., 1], buf[..., 2]], axis=-1)
        if fast is not None:
            H, W = frame.shape[:2]
            x0, x1, y1 = self._AXES_RECT[0], self._AXES_RECT[0] + self._AXES_RECT[2], self._AXES_RECT[1] + self._AXES_RECT[3]
            top = int(round((1 - y1) * H)) + 5
            fast.paste(frame, line, int(round(x0 * W)) + 6, top, "black")
            if vline:
                fast.paste(frame, vline, int(round(x1 * W)) - 6, top, "#c00000", align="right")
        return frame

    def _heading_arrows(self, env: Any, P: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """Shafts ``(N, 2, 2)`` and arrowheads (triangles) from each centre to its rim.

        Unicycle-like models (an angle in 2-D): the heading; other models: the
        direction of the last applied input (nothing before the first step).
        """
        shafts = np.repeat(P[:, None, :], 2, axis=1)
        heads: list[np.ndarray] = []
        states = env.agent_states()
        last = getattr(env, "last_actions", {}) or {}
        for i, (dyn, x) in enumerate(zip(self.scenario.dynamics, states, strict=True)):
            r = self.cs.radii[i]
            direction = None
            if dyn.angle_indices and dyn.position_dim == 2:
                th = float(x[dyn.angle_indices[0]])
                direction = np.array([np.cos(th), np.sin(th)])
            else:
                u = last.get(self.scenario.agent_names[i])
                if u is not None and dyn.input_dim >= 2:
                    v = np.asarray(u, dtype=float)[:2]
                    nv = float(np.linalg.norm(v))
                    if nv > 1e-9:
                        direction = v / nv
            if direction is None:
                continue
            normal = np.array([-direction[1], direction[0]])
            base = P[i] + 0.45 * r * direction
            shafts[i, 1] = base
            heads.append(np.array([P[i] + r * direction, base + 0.28 * r * normal, base - 0.28 * r * normal]))
        return shafts, heads

    def _draw_overlays(self, overlays: Mapping[str, Any]) -> list[Any]:
        ax = self.ax
        names = self.scenario.agent_names
        temporary: list[Any] = []
        plans = overlays.get("plans") or {}
        for name, line in self._plan_lines.items():
            if name not in plans:
                line.set_visible(False)
        for name, plan in plans.items():
            plan = np.asarray(plan, dtype=float)
            if plan.ndim != 2 or plan.shape[0] == 0:
                continue
            line = self._plan_lines.get(name)
            if line is None:
                colour = self.colours[names.index(name)] if name in names else (0, 0, 0, 1)
                line = Line2D([], [], color=colour, ls="--", lw=1.2, marker="o", ms=2.5, zorder=8, animated=True)
                ax.add_line(line)
                self._plan_lines[name] = line
            line.set_visible(True)
            line.set_data(plan[:, 0], plan[:, 1])
            ax.draw_artist(line)
        span = float(self._box[1, 0] - self._box[0, 0])
        for item in overlays.get("arrows") or ():
            start, vec, colour, label = (list(item) + [None, None])[:4]
            start = np.asarray(start, dtype=float)[:2]
            vec = np.asarray(vec, dtype=float)[:2]
            if not np.all(np.isfinite(vec)) or np.linalg.norm(vec) < 1e-12:
                continue
            arrow = FancyArrow(
                start[0], start[1], vec[0], vec[1], width=0.006 * span, head_width=0.02 * span,
                head_length=0.02 * span, length_includes_head=True, color=colour or "k", zorder=9, animated=True,
            )
            ax.add_patch(arrow)
            ax.draw_artist(arrow)
            temporary.append(arrow)
            if label:
                tip = start + vec
                txt = ax.text(tip[0], tip[1], f" {label}", color=colour or "k", fontsize=7, zorder=9, animated=True)
                ax.draw_artist(txt)
                temporary.append(txt)
        return temporary

    def close(self) -> None:
        if self.fig is not None and self.human:
            import matplotlib.pyplot as plt

            plt.close(self.fig)
        self.fig = None
        self._background = None
