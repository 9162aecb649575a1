"""Top-down matplotlib rendering of site layouts, imported maps and episodes (PNG and GIF).

Figures are built on :class:`matplotlib.figure.Figure` with the Agg canvas directly (no pyplot,
no global backend switch, no display needed). Colours: boundary walls black, the formwork wall
brown, work zones orange (numbered in sequence, access points as crosses), the workbench blue,
tall clutter in greys and browns, low clutter in yellows (cables as yellow lines), the robot green
with its heading and optional field-of-view wedge, workers red.

* :func:`render_layout` - one layout (optionally robot, workers, trajectories, FoV) to a PNG.
* :func:`render_gallery` - a grid of layouts (a batched :class:`~envs.site_layout.SiteLayout`).
* :func:`render_grid_map` - an imported :class:`~jaxnav.maps.GridMap` / ``OccupancyGrid``.
* :func:`save_episode_gif` - an episode from arrays of robot and worker positions over time.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon, Wedge

from envs.site_layout import OBJECT_KINDS, Kind, SiteLayout

WALL_COLOUR, FORMWORK_COLOUR, ZONE_COLOUR, BENCH_COLOUR = "black", "#8b4513", "#ff8c00", "#1f5fbf"
TALL_COLOUR, LOW_COLOUR, ROBOT_COLOUR, WORKER_COLOUR = "#5a5a5a", "#e6b800", "#2e8b57", "#d62728"
KIND_COLOURS = {
    Kind.LADDER: "#6e6e6e",
    Kind.COLUMN: "#3a3a3a",
    Kind.FRAME: "#8c7565",
    Kind.STACK: "#7a5c3a",
    Kind.BOX: "#9a8a78",
    Kind.TOOL: "#f0c419",
    Kind.PILE: "#e3a82b",
    Kind.WASTE: "#c8b560",
    Kind.SOCKET: "#ffd84d",
    Kind.CABLE: "#e6b800",
}
_TRAJECTORY_COLOURS = ("#2e8b57", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def _host(layout: SiteLayout) -> SiteLayout:
    layout = jax.device_get(layout)
    if np.ndim(layout.area_size) != 1:
        raise ValueError(f"expected one layout, got a batch of shape {np.shape(layout.area_size)[:-1]}; index it first")
    return jax.tree.map(np.asarray, layout)


def _box_corners(center, half, angle) -> np.ndarray:
    c, s = math.cos(float(angle)), math.sin(float(angle))
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * np.asarray(half, float)
    return np.asarray(center, float) + local @ np.array([[c, s], [-s, c]])


def _new_figure(figsize, dpi):
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def draw_layout(ax, layout: SiteLayout, *, legend: bool = True, labels: bool = True) -> None:
    """Draw one (host or device) layout onto a matplotlib ``Axes``."""
    lay = _host(layout)
    width, height = (float(v) for v in lay.area_size)
    ax.set_facecolor("#f7f5f0")
    for start, end in zip(lay.walls_start, lay.walls_end):
        ax.plot([start[0], end[0]], [start[1], end[1]], color=WALL_COLOUR, lw=2.5, solid_capstyle="butt", zorder=3)
    ax.plot(
        *np.stack([lay.formwork_start, lay.formwork_end], 1),
        color=FORMWORK_COLOUR,
        lw=5,
        zorder=3,
        solid_capstyle="butt",
    )
    for i in np.flatnonzero(lay.zone_mask):
        cx, cy = lay.zone_centers[i]
        ax.add_patch(Circle((cx, cy), 1.0, color=ZONE_COLOUR, alpha=0.3, lw=0, zorder=1))
        ax.plot(*lay.zone_access[i], marker="x", color=ZONE_COLOUR, ms=6, mew=2, zorder=4)
        if labels:
            ax.text(cx, cy, str(i + 1), ha="center", va="center", fontsize=7, color="#7a3d00", zorder=5)
    ax.add_patch(
        Polygon(
            _box_corners(lay.bench_center, lay.bench_half_extent, lay.bench_angle),
            closed=True,
            color=BENCH_COLOUR,
            zorder=2,
        )
    )
    ax.plot(*lay.bench_access, marker="x", color=BENCH_COLOUR, ms=6, mew=2, zorder=4)
    obj = lay.objects
    for i in np.flatnonzero(obj.mask):
        spec = next(s for s in OBJECT_KINDS if s.kind == int(obj.kind[i]))
        colour = KIND_COLOURS.get(spec.kind, TALL_COLOUR if spec.tall else LOW_COLOUR)
        if spec.group == "box":
            ax.add_patch(
                Polygon(_box_corners(obj.center[i], obj.size[i], obj.angle[i]), closed=True, color=colour, zorder=2)
            )
        elif spec.group == "circle":
            ax.add_patch(Circle(obj.center[i], float(obj.size[i, 0]), color=colour, zorder=2))
        else:
            d = float(obj.size[i, 0]) * np.array([math.cos(obj.angle[i]), math.sin(obj.angle[i])])
            ax.plot(*np.stack([obj.center[i] - d, obj.center[i] + d], 1), color=colour, lw=1.8, zorder=2)
    ax.set_xlim(-0.5, width + 0.5)
    ax.set_ylim(-0.5, height + 0.5)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6)
    if legend:
        handles = [
            Line2D([], [], color=WALL_COLOUR, lw=2.5, label="walls"),
            Line2D([], [], color=FORMWORK_COLOUR, lw=5, label="formwork wall"),
            Patch(color=ZONE_COLOUR, alpha=0.4, label="work zones"),
            Patch(color=BENCH_COLOUR, label="workbench"),
            Patch(color=TALL_COLOUR, label="tall clutter"),
            Patch(color=LOW_COLOUR, label="low clutter"),
        ]
        ax.legend(
            handles=handles,
            loc="upper center",
            bbox_to_anchor=(0.5, -0.045),
            ncol=len(handles),
            fontsize=6,
            frameon=False,
            handlelength=1.5,
            columnspacing=1.0,
        )


def draw_agents(
    ax,
    *,
    robot=None,
    robot_heading=None,
    robot_radius: float = 0.6,
    workers=None,
    worker_radius=0.3,
    worker_mask=None,
    trajectories=None,
    fov=None,
) -> dict:
    """Draw the optional robot (2,), workers (N, 2), trajectories (list of (T, 2)) and FoV wedge.

    ``fov`` is ``(total_angle_rad, range_m)``, centred on ``robot_heading``. Returns the artists.
    """
    artists: dict = {}
    for k, path in enumerate(trajectories or []):
        path = np.asarray(path, float)
        artists.setdefault("trajectories", []).append(
            ax.plot(
                path[:, 0],
                path[:, 1],
                color=_TRAJECTORY_COLOURS[k % len(_TRAJECTORY_COLOURS)],
                lw=1.2,
                alpha=0.8,
                zorder=6,
            )[0]
        )
    if workers is not None:
        workers = np.asarray(workers, float).reshape(-1, 2)
        mask = np.ones(len(workers), bool) if worker_mask is None else np.asarray(worker_mask, bool).reshape(-1)
        radii = np.broadcast_to(np.asarray(worker_radius, float), (len(workers),))
        artists["workers"] = [
            ax.add_patch(Circle(p, r, color=WORKER_COLOUR, alpha=0.85, zorder=7, visible=bool(m)))
            for p, r, m in zip(workers, radii, mask)
        ]
    if robot is not None:
        robot = np.asarray(robot, float)
        heading = 0.0 if robot_heading is None else float(robot_heading)
        if fov is not None:
            angle, reach = (float(v) for v in fov)
            artists["fov"] = ax.add_patch(
                Wedge(
                    robot,
                    reach,
                    math.degrees(heading - angle / 2),
                    math.degrees(heading + angle / 2),
                    color=ROBOT_COLOUR,
                    alpha=0.12,
                    zorder=5,
                )
            )
        artists["robot"] = ax.add_patch(Circle(robot, robot_radius, color=ROBOT_COLOUR, alpha=0.9, zorder=8))
        tip = robot + robot_radius * np.array([math.cos(heading), math.sin(heading)])
        artists["heading"] = ax.plot(*np.stack([robot, tip], 1), color="white", lw=1.5, zorder=9)[0]
    return artists


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def render_layout(
    layout: SiteLayout,
    path=None,
    *,
    title: str | None = None,
    dpi: int = 100,
    figsize=None,
    legend: bool = True,
    **agents,
) -> Figure:
    """Render one layout (plus the optional ``draw_agents`` keywords) and save it as PNG if ``path``."""
    width, height = (float(v) for v in np.asarray(jax.device_get(layout.area_size)).reshape(-1)[:2])
    figsize = figsize or (7.0, 7.0 * height / width + (0.7 if legend else 0.4))
    fig = _new_figure(figsize, dpi)
    ax = fig.add_subplot()
    draw_layout(ax, layout, legend=legend)
    draw_agents(ax, **agents)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    if path is not None:
        _save(fig, path)
    return fig


def render_gallery(
    layouts: SiteLayout, path=None, *, ncols: int | None = None, titles=None, dpi: int = 80, panel_width: float = 3.2
) -> Figure:
    """A grid of the layouts of a batched :class:`SiteLayout` (leading axis = layouts)."""
    layouts = jax.device_get(layouts)
    count = int(np.shape(layouts.area_size)[0]) if np.ndim(layouts.area_size) == 2 else 0
    if count == 0:
        raise ValueError("render_gallery needs a batched layout (e.g. from generate_layouts)")
    ncols = ncols or min(count, 4)
    nrows = math.ceil(count / ncols)
    aspect = float(np.max(layouts.area_size[:, 1] / layouts.area_size[:, 0]))
    fig = _new_figure((panel_width * ncols, panel_width * aspect * nrows + 0.35 * nrows), dpi)
    for i in range(nrows * ncols):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        if i >= count:
            ax.axis("off")
            continue
        one = jax.tree.map(lambda x, i=i: x[i], layouts)
        draw_layout(ax, one, legend=False, labels=False)
        ax.set_xticks([])
        ax.set_yticks([])
        if titles is not None:
            ax.set_title(titles[i], fontsize=7)
    fig.tight_layout(pad=0.4)
    if path is not None:
        _save(fig, path)
    return fig


def render_grid_map(grid, path=None, *, title: str | None = None, dpi: int = 100, max_size: float = 8.0) -> Figure:
    """Render a :class:`~jaxnav.maps.GridMap` or ``OccupancyGrid``: free white, occupied black, unknown grey."""
    from jaxnav.maps import _as_grid_map

    grid = _as_grid_map(grid)
    image = np.full(grid.shape, 1.0)
    image[grid.unknown] = 0.6
    image[grid.occupied] = 0.0
    x0, x1, y0, y1 = grid.extent
    scale = max_size / max(x1 - x0, y1 - y0)
    fig = _new_figure((max((x1 - x0) * scale, 2.0), max((y1 - y0) * scale, 2.0) + 0.4), dpi)
    ax = fig.add_subplot()
    ax.imshow(image, cmap="gray", vmin=0, vmax=1, origin="lower", extent=(x0, x1, y0, y1), interpolation="nearest")
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    if path is not None:
        _save(fig, path)
    return fig


def save_episode_gif(
    layout: SiteLayout,
    robot_positions,
    path,
    *,
    worker_positions=None,
    robot_headings=None,
    worker_mask=None,
    robot_radius: float = 0.6,
    worker_radius=0.3,
    fov=None,
    fps: int = 8,
    stride: int = 1,
    dpi: int = 70,
    trail: bool = True,
    title: str | None = None,
) -> Path:
    """Write an animated GIF of an episode (matplotlib ``FuncAnimation`` + ``PillowWriter``).

    ``robot_positions`` (T, 2); ``worker_positions`` (T, N, 2); ``robot_headings`` (T,) (default:
    direction of motion); ``worker_mask`` (N,) or (T, N); ``fov`` ``(total_angle, range)``. Every
    ``stride``-th step becomes a frame.
    """
    from matplotlib.animation import FuncAnimation, PillowWriter

    robot = np.asarray(robot_positions, float)
    if robot.ndim != 2 or robot.shape[1] != 2 or len(robot) == 0:
        raise ValueError(f"robot_positions must have shape (T, 2) with T >= 1, got {robot.shape}")
    steps = len(robot)
    workers = None if worker_positions is None else np.asarray(worker_positions, float)
    if workers is not None and (workers.ndim != 3 or workers.shape[0] != steps or workers.shape[2] != 2):
        raise ValueError(f"worker_positions must have shape (T={steps}, N, 2), got {workers.shape}")
    if robot_headings is None:
        delta = np.diff(robot, axis=0, prepend=robot[:1])
        moving = np.linalg.norm(delta, axis=1) > 1e-6
        headings = np.arctan2(delta[:, 1], delta[:, 0])
        for t in range(steps):  # hold the last heading while standing still
            if not moving[t]:
                headings[t] = headings[t - 1] if t else 0.0
    else:
        headings = np.asarray(robot_headings, float).reshape(steps)
    if worker_mask is not None and workers is not None:
        worker_mask = np.broadcast_to(np.asarray(worker_mask, bool), (steps, workers.shape[1]))
    width, height = (float(v) for v in np.asarray(jax.device_get(layout.area_size)).reshape(-1)[:2])
    fig = _new_figure((6.0, 6.0 * height / width + 0.4), dpi)
    ax = fig.add_subplot()
    draw_layout(ax, layout, legend=False)
    art = draw_agents(
        ax,
        robot=robot[0],
        robot_heading=headings[0],
        robot_radius=robot_radius,
        workers=None if workers is None else workers[0],
        worker_radius=worker_radius,
        worker_mask=None if worker_mask is None else worker_mask[0],
        fov=fov,
    )
    robot_trail = ax.plot([], [], color=ROBOT_COLOUR, lw=1.0, alpha=0.7, zorder=6)[0] if trail else None
    clock = ax.text(0.01, 0.99, "", transform=ax.transAxes, ha="left", va="top", fontsize=7)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()

    def update(t):
        p, h = robot[t], headings[t]
        art["robot"].center = tuple(p)
        art["heading"].set_data(*np.stack([p, p + robot_radius * np.array([math.cos(h), math.sin(h)])], 1))
        if "fov" in art:
            art["fov"].set_center(tuple(p))
            half = math.degrees(float(fov[0])) / 2
            art["fov"].set_theta1(math.degrees(h) - half)
            art["fov"].set_theta2(math.degrees(h) + half)
        for j, patch in enumerate(art.get("workers", [])):
            patch.center = tuple(workers[t, j])
            if worker_mask is not None:
                patch.set_visible(bool(worker_mask[t, j]))
        if robot_trail is not None:
            robot_trail.set_data(robot[: t + 1, 0], robot[: t + 1, 1])
        clock.set_text(f"step {t}")
        return []

    frames = list(range(0, steps, max(int(stride), 1)))
    animation = FuncAnimation(fig, update, frames=frames, blit=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    animation.save(path, writer=PillowWriter(fps=fps), dpi=dpi)
    return path
