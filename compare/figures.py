"""Figures of a comparison, drawn from run records (``records.run_record``) and the scenario.

- :func:`plot_paths`: the map with each method's path and the ego / moving-car rectangles at equal
  time steps, coloured by time (the paper's Fig. 3), one panel per method.
- :func:`plot_field_slice`: a trained field's predicted collision probability over (x, y) at one
  heading and time, with the exact collision boundary outlined (the paper's Fig. 1).
- :func:`plot_convergence`: objective and constraint violation against wall time, every method.
- :func:`plot_speeds`: speed against time per method, the desired speed dashed.
- :func:`animate`: a GIF of the ego cars and the moving obstacles.

Units: metres, seconds, m/s. Every function writes one file and returns its path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch, Polygon, Rectangle  # noqa: E402

from compare.records import atomic_path  # noqa: E402
from dnfomp_nlp.geometry import clearances, collision_mask, rectangle_corners  # noqa: E402
from dnfomp_nlp.trajectory import Trajectory  # noqa: E402

Record = dict[str, Any]
_MAP_GREY = "#b5b5b5"
_ZONE_GREY = "#8c8c8c"
_TIME_CMAP = "viridis"
_DPI = 130


def method_colors(methods: Sequence[str]) -> dict[str, Any]:
    """A fixed colour per method (tab10 in the given order)."""
    cmap = plt.get_cmap("tab10")
    return {m: cmap(i % 10) for i, m in enumerate(methods)}


def _trajectory(record: Record) -> Trajectory | None:
    tr = record.get("trajectory")
    return Trajectory.from_dict(tr) if tr else None


def _save(fig, path: Path) -> Path:
    """Save ``fig`` atomically (an interrupted save leaves no truncated image) and close it."""
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=_DPI, bbox_inches="tight")
    finally:
        plt.close(fig)
    return Path(path)


def draw_map(ax, scenario) -> None:
    """Bounds (black frame), drivable area white on grey when the scenario has one, static zones grey."""
    xmin, ymin, xmax, ymax = scenario.bounds
    if scenario.drivable is not None:
        ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, facecolor=_MAP_GREY, edgecolor="none",
                               zorder=0))
        for poly in scenario.drivable:
            ax.add_patch(Polygon(poly, closed=True, facecolor="white", edgecolor="none", zorder=0.5))
    for poly in scenario.static_obstacles:
        ax.add_patch(Polygon(poly, closed=True, facecolor=_ZONE_GREY, edgecolor="#555555", lw=0.5, zorder=1))
    ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False, edgecolor="black", lw=1.2,
                           zorder=1.5))
    pad = 0.02 * max(xmax - xmin, ymax - ymin)
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _rectangles(ax, poses: np.ndarray, length: float, width: float, colors, filled: bool,
                zorder: float) -> None:
    corners = rectangle_corners(poses[:, 0], poses[:, 1], poses[:, 2], length, width)
    for c, col in zip(corners, colors, strict=True):
        if filled:
            ax.add_patch(Polygon(c, closed=True, facecolor=col, edgecolor="black", lw=0.5, alpha=0.8,
                                 zorder=zorder))
        else:
            ax.add_patch(Polygon(c, closed=True, fill=False, edgecolor=col, lw=1.4, ls="--", zorder=zorder))


def _snapshot_times(t_end: float, count: int = 12) -> tuple[np.ndarray, float]:
    """Equal time steps (a round step, s) covering [0, t_end] with about ``count`` snapshots."""
    raw = max(t_end, 1e-3) / count
    step = min((s for s in (0.1, 0.2, 0.5, 1.0, 2.0, 2.5, 5.0, 10.0, 20.0, 50.0) if s >= raw), default=raw)
    return np.arange(0.0, t_end + 1e-9, step), step


def _mark_start_goal(ax, scenario) -> None:
    for pose, marker, label in ((scenario.start, "o", "start"), (scenario.goal, "*", "goal")):
        ax.plot(pose.x, pose.y, marker=marker, color="black", ms=9 if marker == "*" else 6, zorder=6,
                ls="none", label=label)


def _run_title(record: Record) -> str:
    if record["status"] == "error":
        return f"{record['method']} (seed {record['seed']}): raised"
    verdict = "collision-free" if record["collision_free"] else "COLLIDES"
    first = record.get("first_collision")
    if first:
        verdict += f" ({first['what']}, t = {first['t']:.1f} s)"
    m = record["metrics"]
    return (f"{record['method']} (seed {record['seed']}): {record['status']}, {verdict}\n"
            f"{m['length']:.0f} m in {m['duration']:.1f} s")


def _draw_run(ax, scenario, record: Record, traj: Trajectory | None, times: np.ndarray, norm, cmap,
              initial: Trajectory | None) -> None:
    """One run on one axis: A* start, moving cars and ego at ``times`` (s), the path coloured by time."""
    draw_map(ax, scenario)
    t_end = norm.vmax
    if initial is not None:
        ax.plot(initial.x, initial.y, ls=":", color="black", lw=1.0, zorder=2)
    for obs in scenario.moving_obstacles:
        track = obs.pose_at(np.linspace(0.0, t_end, 400))
        ax.plot(track[:, 0], track[:, 1], color="#d62728", lw=0.8, alpha=0.6, zorder=2)
        _rectangles(ax, obs.pose_at(times), obs.length, obs.width, cmap(norm(times)), False, 3)
    if traj is None:
        ax.text(0.5, 0.5, record.get("message", "")[:80], transform=ax.transAxes, ha="center",
                va="center", wrap=True, fontsize=8, bbox={"facecolor": "white"})
        return
    pts = np.stack([traj.x, traj.y], axis=1)
    seg = LineCollection(np.stack([pts[:-1], pts[1:]], axis=1), cmap=cmap, norm=norm, lw=2.0, zorder=4)
    seg.set_array(0.5 * (traj.t[:-1] + traj.t[1:]))
    ax.add_collection(seg)
    ego_times = times[times <= traj.duration + 1e-9]
    _rectangles(ax, traj.at(ego_times), scenario.ego.length, scenario.ego.width, cmap(norm(ego_times)),
                True, 5)
    first = record.get("first_collision")
    if first:
        ax.plot(first["x"], first["y"], "x", color="red", ms=12, mew=3, zorder=7)


def plot_paths(scenario, records: Sequence[Record], path: Path, initial: Trajectory | None = None,
               seed: int | None = None, zoom_half_width: float = 30.0) -> Path:
    """One column per method: the whole map (top) and a zoom around the ego's closest approach to the
    moving car (bottom). Each shows the path coloured by time and the ego (filled) and moving-car
    (dashed outline) rectangles at equal time steps, same colour = same time. ``seed``: which run of
    each method to draw (default: the smallest seed). ``initial``: the shared A* start, dotted.
    ``zoom_half_width``: half the side of the zoom window, m.
    """
    methods = list(dict.fromkeys(r["method"] for r in records))
    chosen = []
    for m in methods:
        mine = sorted((r for r in records if r["method"] == m), key=lambda r: r["seed"])
        chosen.append(next((r for r in mine if seed is None or r["seed"] == seed), mine[0]))
    trajs = [_trajectory(r) for r in chosen]
    t_end = max([t.duration for t in trajs if t is not None] + [1.0])
    times, step = _snapshot_times(t_end)
    norm = plt.Normalize(0.0, t_end)
    cmap = plt.get_cmap(_TIME_CMAP)
    ncol = len(chosen)
    fig, axes = plt.subplots(2, ncol, figsize=(4.6 * ncol + 1.2, 10.0), squeeze=False, layout="constrained",
                             height_ratios=[1.0, 1.0])
    for k, (record, traj) in enumerate(zip(chosen, trajs, strict=True)):
        ax, zoom = axes[0, k], axes[1, k]
        _draw_run(ax, scenario, record, traj, times, norm, cmap, initial)
        _mark_start_goal(ax, scenario)
        ax.set_title(_run_title(record), fontsize=9)
        if traj is None:
            zoom.set_visible(False)
            continue
        t_star, clear = closest_approach(scenario, traj)
        fine = np.arange(max(0.0, t_star - 5.0), min(t_end, t_star + 5.0) + 1e-9, 1.0)
        _draw_run(zoom, scenario, record, traj, fine, norm, cmap, initial)
        centre = traj.at([t_star])[0]
        zoom.set_xlim(centre[0] - zoom_half_width, centre[0] + zoom_half_width)
        zoom.set_ylim(centre[1] - zoom_half_width, centre[1] + zoom_half_width)
        side = 2 * zoom_half_width
        ax.add_patch(Rectangle((centre[0] - zoom_half_width, centre[1] - zoom_half_width), side, side,
                               fill=False, edgecolor="#1f77b4", lw=1.0, zorder=8))
        what = (f"closest approach {clear:.1f} m at t = {t_star:.1f} s" if math.isfinite(clear)
                else "middle of the trajectory")
        zoom.set_title(f"zoom (blue box): {what}\n"
                       f"rectangles every 1 s from {fine[0]:.1f} to {fine[-1]:.1f} s", fontsize=9)
    handles = [
        Line2D([], [], color=cmap(0.6), lw=2, label="planned path (colour = time)"),
        Patch(facecolor=cmap(0.6), edgecolor="black", label=f"ego (top: every {step:g} s)"),
        Patch(fill=False, edgecolor=cmap(0.6), ls="--", label="moving car, same times"),
        Line2D([], [], color="#d62728", lw=0.8, label="moving car track"),
        Patch(facecolor=_ZONE_GREY, edgecolor="#555555", label="restricted zone"),
    ]
    if initial is not None:
        handles.append(Line2D([], [], color="black", ls=":", label="A* start (shared)"))
    handles += [Line2D([], [], marker="o", color="black", ls="none", label="start"),
                Line2D([], [], marker="*", color="black", ls="none", ms=9, label="goal"),
                Line2D([], [], marker="x", color="red", ls="none", mew=3, label="first collision")]
    fig.legend(handles=handles, loc="outside lower center", ncol=5, fontsize=8, frameon=False)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=axes, shrink=0.6, label="time (s)")
    fig.suptitle(f"Scenario '{scenario.name}': planned trajectories (one column per method)", fontsize=12)
    return _save(fig, path)


def closest_approach(scenario, traj: Trajectory) -> tuple[float, float]:
    """(time s, clearance m) of the ego's closest approach to any moving obstacle on ``traj``.

    Without moving obstacles: the middle of the trajectory and inf.
    """
    if not scenario.moving_obstacles:
        return 0.5 * traj.duration, math.inf
    dense = traj.densified(max_ds=0.5, max_dt=0.1)
    _, moving = clearances(scenario, dense.poses)
    i = int(np.argmin(moving))
    return float(dense.t[i]), float(moving[i])


def field_inputs(field) -> int:
    """How many pose columns a field takes: 4 (x, y, theta, t) or 3 (a static map field)."""
    encoding = getattr(field, "encoding", None)
    return int(getattr(encoding, "n_in", 4))


def field_probability(field, xs: np.ndarray, ys: np.ndarray, theta: float, t: float) -> np.ndarray:
    """sigmoid(F(x, y, theta[, t])) on the grid ``ys`` x ``xs`` -> (len(ys), len(xs))."""
    import torch

    gx, gy = np.meshgrid(xs, ys)
    poses = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, theta), np.full(gx.size, t)], axis=1)
    poses = poses[:, : field_inputs(field)]
    dtype = next(field.parameters()).dtype
    with torch.no_grad():
        logits = field(torch.as_tensor(poses, dtype=dtype))
    return torch.sigmoid(logits).double().numpy().reshape(gx.shape)


def plot_field_slice(scenario, record: Record, field, path: Path, t: float | None = None,
                     theta: float | None = None, resolution: int = 220,
                     half_width: float | None = 40.0) -> Path:
    """Heatmap of the trained field's collision probability over (x, y) at one heading and time.

    t defaults to the ego's closest approach to the moving car on the record's trajectory, theta to
    the ego heading then (rad). The window is the square of ``half_width`` m around the ego then (the
    field is trained near the trajectory, so that is where it matters), or the whole map for None.
    The exact collision boundary of the ego at that heading and time (``geometry.collision_mask``) is
    outlined in cyan, the obstacles in white, so that the field's errors are visible; the title gives
    the share of window grid points where the field (p > 0.5) agrees with it.
    """
    traj = _trajectory(record)
    if traj is None:
        raise ValueError(f"run {record['method']} seed {record['seed']} has no trajectory to slice along")
    t_star, clear = closest_approach(scenario, traj) if t is None else (t, math.nan)
    ego_pose = traj.at([t_star])[0]
    heading = float(ego_pose[2]) if theta is None else float(theta)
    xmin, ymin, xmax, ymax = scenario.bounds
    if half_width is not None:
        xmin, xmax = max(xmin, ego_pose[0] - half_width), min(xmax, ego_pose[0] + half_width)
        ymin, ymax = max(ymin, ego_pose[1] - half_width), min(ymax, ego_pose[1] + half_width)
    aspect = (ymax - ymin) / (xmax - xmin)
    xs = np.linspace(xmin, xmax, resolution)
    ys = np.linspace(ymin, ymax, max(20, int(round(resolution * aspect))))
    prob = field_probability(field, xs, ys, heading, t_star)
    static = field_inputs(field) == 3  # the factored model's map field: the static map only
    gx, gy = np.meshgrid(xs, ys)
    grid = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, heading), np.full(gx.size, t_star)], axis=1)
    truth = collision_mask(scenario, grid, include_moving=not static).reshape(gx.shape)
    agree = float(np.mean((prob > 0.5) == truth))

    fig, ax = plt.subplots(figsize=(7.5, 6.2 * aspect + 1.2), layout="constrained")
    im = ax.imshow(prob, origin="lower", extent=(xmin, xmax, ymin, ymax), cmap="magma", vmin=0.0, vmax=1.0,
                   interpolation="nearest")
    ax.contour(xs, ys, truth.astype(float), levels=[0.5], colors="cyan", linewidths=1.2)
    for poly in scenario.static_obstacles:
        ax.add_patch(Polygon(poly, closed=True, fill=False, edgecolor="white", lw=0.8))
    for obs in scenario.moving_obstacles:
        q = obs.pose_at([t_star])
        _rectangles(ax, q, obs.length, obs.width, ["white"], False, 5)
    ax.plot(traj.x, traj.y, color="#00ff7f", lw=1.2)
    ego = rectangle_corners(ego_pose[None, 0], ego_pose[None, 1], ego_pose[None, 2], scenario.ego.length,
                            scenario.ego.width)[0]
    ax.add_patch(Polygon(ego, closed=True, fill=False, edgecolor="#00ff7f", lw=1.5))
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.colorbar(im, ax=ax, shrink=0.8, label="sigmoid(F): predicted collision probability")
    when = f"closest approach to the moving car ({clear:.1f} m)" if math.isfinite(clear) else "chosen time"
    what = "Map field (static map; the cars are the pair field's)" if static else "Field"
    ax.set_title(
        f"{what} of {record['method']} (seed {record['seed']}) at t = {t_star:.1f} s, heading "
        f"{int(round(math.degrees(heading)))} deg\n({when})\n"
        f"cyan: exact collision boundary of the ego centre; white: obstacles; green: path and ego\n"
        f"field (p > 0.5) agrees with the exact geometry on {agree:.1%} of the grid",
        fontsize=9,
    )
    return _save(fig, path)


def plot_convergence(trace: Sequence[dict[str, Any]], path: Path, methods: Sequence[str] | None = None,
                     objective_key: str = "objective",
                     objective_label: str = "objective (each method's own loss)") -> Path:
    """Objective and constraint violation (log scale) against wall time (s) for every method and seed.

    ``trace``: rows of trace.csv (scenario, method, seed, iter, wall_s, objective, violation). One
    colour per method, one line per seed. wall_s counts from the start of the method's run, so it
    includes the field training that precedes the first iteration.
    """
    methods = list(methods) if methods is not None else list(dict.fromkeys(r["method"] for r in trace))
    colors = method_colors(methods)
    fig, (ax_obj, ax_vio) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for method in methods:
        rows = [r for r in trace if r["method"] == method]
        for k, seed in enumerate(sorted({r["seed"] for r in rows})):
            # rounds restart ``iter``; the wall clock orders every row
            mine = sorted((r for r in rows if r["seed"] == seed), key=lambda r: float(r["wall_s"]))
            wall = np.array([float(r["wall_s"]) for r in mine])
            rounds = np.array([float(r.get("round", 0.0)) for r in mine])
            # a new round (field refined, NLP rebuilt) starts a new line, not a jump drawn as progress
            breaks = np.flatnonzero(np.diff(np.nan_to_num(rounds, nan=0.0)) != 0) + 1
            for ax, key in ((ax_obj, objective_key), (ax_vio, "violation")):
                label = method if k == 0 else None
                vals = np.array([float(r.get(key, math.nan)) for r in mine])
                for part_w, part_v in zip(np.split(wall, breaks), np.split(vals, breaks), strict=True):
                    ok = np.isfinite(part_v) & (part_v > 0)
                    if np.any(ok):
                        ax.plot(part_w[ok], part_v[ok], color=colors[method], lw=1.4 if k == 0 else 0.8,
                                marker=".", ms=3, alpha=1.0 if k == 0 else 0.5, label=label)
                        label = None
    for ax, ylabel in ((ax_obj, objective_label), (ax_vio, "max constraint violation")):
        ax.set_yscale("log")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="major", alpha=0.3)
    ax_vio.set_xlabel("wall time since the method started (s), field training included")
    ax_obj.legend(title="method (one line per seed)", fontsize=8)
    ax_obj.set_title("Convergence against wall time: objective (top) and constraint violation (bottom)")
    return _save(fig, path)


def plot_speeds(scenario, records: Sequence[Record], path: Path) -> Path:
    """Speed (m/s, per segment, drawn at the segment midpoint time) against time for every run."""
    methods = list(dict.fromkeys(r["method"] for r in records))
    colors = method_colors(methods)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    t_end = 1.0
    for method in methods:
        mine = sorted((r for r in records if r["method"] == method), key=lambda r: r["seed"])
        for k, record in enumerate(r for r in mine if r.get("trajectory")):
            traj = _trajectory(record)
            t_mid = 0.5 * (traj.t[:-1] + traj.t[1:])
            ax.plot(t_mid, traj.speeds, color=colors[method], lw=1.4 if k == 0 else 0.8,
                    alpha=1.0 if k == 0 else 0.5, label=method if k == 0 else None)
            t_end = max(t_end, traj.duration)
    v = scenario.ego.desired_speed
    ax.axhline(v, color="black", ls="--", lw=1.0, label=f"desired speed {v:.1f} m/s ({3.6 * v:.0f} km/h)")
    ax.set_xlim(0.0, t_end)
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed (m/s)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, title="method (one line per seed)")
    ax.set_title(f"Speed profiles, scenario '{scenario.name}'")
    return _save(fig, path)


def animate(scenario, records: Sequence[Record], path: Path, fps: int = 10, max_frames: int = 80) -> Path:
    """A GIF of every method's ego (one colour per method, first seed) and the moving cars (red)."""
    from matplotlib.animation import PillowWriter

    methods = list(dict.fromkeys(r["method"] for r in records))
    colors = method_colors(methods)
    runs = []
    for method in methods:
        mine = sorted((r for r in records if r["method"] == method and r.get("trajectory")),
                      key=lambda r: r["seed"])
        if mine:
            runs.append((method, _trajectory(mine[0])))
    t_end = max([tr.duration for _, tr in runs] + [1.0])
    times = np.linspace(0.0, t_end, min(max_frames, max(2, int(t_end * fps) + 1)))
    fig, (ax, zoom) = plt.subplots(1, 2, figsize=(11.0, 5.6), layout="constrained")
    ego_patches: dict[str, list] = {m: [] for m, _ in runs}
    car_patches: list[list] = [[] for _ in scenario.moving_obstacles]
    for axis in (ax, zoom):
        draw_map(axis, scenario)
        for method, tr in runs:
            axis.plot(tr.x, tr.y, color=colors[method], lw=0.8, alpha=0.6)
            patch = Polygon(np.zeros((4, 2)), closed=True, facecolor=colors[method], edgecolor="black",
                            lw=0.5, label=method, zorder=5)
            ego_patches[method].append(axis.add_patch(patch))
        for i, _ in enumerate(scenario.moving_obstacles):
            car_patches[i].append(axis.add_patch(Polygon(np.zeros((4, 2)), closed=True, facecolor="#d62728",
                                                         edgecolor="black", lw=0.5, zorder=4,
                                                         label="moving car" if i == 0 else None)))
    clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=10,
                    bbox={"facecolor": "white", "alpha": 0.8})
    zoom.legend(loc="lower right", fontsize=8)
    ax.set_title(f"Scenario '{scenario.name}': ego per method and moving car")
    lead = runs[0][0] if runs else ""
    zoom.set_title(f"following the {lead} ego (60 m window)")

    def frame(i: int):
        t = times[i]
        for method, tr in runs:
            p = tr.at([t])
            corners = rectangle_corners(p[:, 0], p[:, 1], p[:, 2], scenario.ego.length, scenario.ego.width)[0]
            for patch in ego_patches[method]:
                patch.set_xy(corners)
        for patches, obs in zip(car_patches, scenario.moving_obstacles, strict=True):
            q = obs.pose_at([t])
            corners = rectangle_corners(q[:, 0], q[:, 1], q[:, 2], obs.length, obs.width)[0]
            for patch in patches:
                patch.set_xy(corners)
        if runs:
            c = runs[0][1].at([t])[0]
            zoom.set_xlim(c[0] - 30.0, c[0] + 30.0)
            zoom.set_ylim(c[1] - 30.0, c[1] + 30.0)
        clock.set_text(f"t = {t:5.1f} s")
        return [clock]

    frame(0)
    fig.canvas.draw()
    fig.set_layout_engine("none")  # lay out once: constrained layout on every frame costs most of the time
    writer = PillowWriter(fps=fps)
    try:
        with atomic_path(path) as tmp, writer.saving(fig, str(tmp), dpi=70):
            for i in range(len(times)):  # one draw per frame (FuncAnimation adds an idle redraw)
                frame(i)
                writer.grab_frame()
    finally:
        plt.close(fig)
    path = Path(path)
    return path
