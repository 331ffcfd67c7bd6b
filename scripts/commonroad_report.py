"""Plan in CommonRoad scenarios with several methods and seeds; records, a summary table and figures.

Usage (from the repository root; needs ``pip install .[commonroad]``)::

    python scripts/commonroad_report.py                       # both shared scenarios, 4 methods, seeds 0 1 2
    python scripts/commonroad_report.py --methods ipopt adam --seeds 0 --out results/commonroad
    python scripts/commonroad_report.py --scenarios my.xml --obstacle-end hold

Every plan goes through ``dnfomp_nlp.plan`` (A* start, the method, exact verification against every
moving obstacle, metrics). On top of that each plan is checked again with a 5x finer densification,
against the other reading of recordings that end early (``--obstacle-end``: vanish <-> hold), and
against the CommonRoad goal region (commonroad-io's ``GoalRegion.is_reached``, time window included).

Writes ``<out>/commonroad_runs.csv`` / ``.json`` (one row per run), ``<out>/commonroad_summary.md``
(one table per scenario) and one figure per scenario, ``<out>/commonroad_<file stem>.png``: one
panel per method (the first seed), the drivable area and lanelet bounds, static obstacles, every
moving obstacle's rectangle and the ego's at equal time steps (colour = time), the ego's path
coloured by time, the A* start dotted and the verdict in the panel title.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch, Rectangle  # noqa: E402
from matplotlib.patches import Polygon as PolygonPatch  # noqa: E402

from dnfomp_nlp.commonroad import OBSTACLE_END, goal_reached_time, load_commonroad_with_info  # noqa: E402
from dnfomp_nlp.geometry import check_trajectory, clearances, rectangle_corners  # noqa: E402
from dnfomp_nlp.planning import plan  # noqa: E402
from dnfomp_nlp.registry import METHODS  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "scenarios" / "commonroad"
DEFAULT_SCENARIOS = ("ZAM_Tutorial-1_2_T-1.xml", "USA_Peach-4_8_T-1.xml")
DEFAULT_METHODS = ("ipopt", "sqp_osqp", "adam", "nfomp")
STRICT_DENSIFY = {"max_ds": 0.05, "max_dt": 0.01}  # m, s: 5x finer than plan()'s own check
COLUMNS = (
    "file", "scenario", "method", "seed", "success", "collision_free", "status", "first_collision",
    "collision_free_strict", "collision_free_other_end", "goal_reached_t_s", "wall_s", "iterations",
    "rounds", "length_m", "duration_s", "cusps", "max_curvature", "normalized_curvature", "aol",
    "max_speed_error", "min_clearance_moving_m", "closest_car", "min_clearance_static_m",
)  # fmt: skip
_TIME_CMAP = plt.get_cmap("viridis")
_MAP_GREY, _ZONE_GREY, _LANE_GREY = "#bdbdbd", "#6e6e6e", "#9a9a9a"


def _what(first: dict | None, obstacle_ids: list) -> str:
    """'car 520 at t=1.20s (x, y)' for a first collision; '' when there is none."""
    if first is None:
        return ""
    what = first["what"]
    if what.startswith("moving:"):
        what = f"car {obstacle_ids[int(what.split(':')[1])]}"
    return f"{what} at t={first['t']:.2f}s ({first['x']:.1f}, {first['y']:.1f})"


def closest_car(scenario, traj, obstacle_ids: list) -> tuple[float, object, float]:
    """(clearance m, CommonRoad id, time s) of the ego's closest approach to any recorded car on the
    densified ``traj``; (inf, None, nan) without moving obstacles."""
    poses = traj.densified(**STRICT_DENSIFY).poses
    best = (math.inf, None, math.nan)
    for obs, oid in zip(scenario.moving_obstacles, obstacle_ids, strict=True):
        _, moving = clearances(scenario.with_moving_obstacles([obs]), poses)
        i = int(np.argmin(moving))
        if moving[i] < best[0]:
            best = (float(moving[i]), oid, float(poses[i, 3]))
    return best


def run_row(path: Path, scenario, other_end, info: dict, result, wall: float) -> dict:
    """One flat record of a PlanResult plus the extra checks (NaN where a number is missing).

    scenario: the one planned in; other_end: the same CommonRoad file converted with the other
    ``obstacle_end`` policy; info: ``load_commonroad_with_info``'s dict; wall: s around ``plan()``.
    """
    m, c, traj = result.metrics, result.collision, result.trajectory
    strict = check_trajectory(scenario, traj, **STRICT_DENSIFY)
    goal_t = goal_reached_time(info, traj)
    gap, car, t_gap = closest_car(scenario, traj, info["obstacle_ids"])
    return {
        "file": path.name,
        "scenario": result.scenario,
        "method": result.method,
        "seed": result.seed,
        "success": bool(result.success),
        "collision_free": bool(result.collision_free),
        "status": result.status,
        "first_collision": _what(c.first_collision, info["obstacle_ids"]),
        "collision_free_strict": bool(strict.collision_free),
        "collision_free_other_end": bool(check_trajectory(other_end, traj).collision_free),
        "goal_reached_t_s": math.nan if goal_t is None else goal_t,
        "wall_s": wall,
        "iterations": result.iterations,
        "rounds": result.rounds,
        "length_m": m.get("length", math.nan),
        "duration_s": m.get("duration", math.nan),
        "cusps": m.get("cusps", math.nan),
        "max_curvature": m.get("max_curvature", math.nan),
        "normalized_curvature": m.get("normalized_curvature", math.nan),
        "aol": m.get("aol", math.nan),
        "max_speed_error": m.get("max_speed_error", math.nan),
        "min_clearance_moving_m": c.min_clearance_moving,
        "closest_car": "" if car is None else f"car {car} at t={t_gap:.2f}s ({gap:.2f} m)",
        "min_clearance_static_m": c.min_clearance_static,
    }


def _mean(values) -> float:
    v = [float(x) for x in values if not math.isnan(float(x))]
    return float(np.mean(v)) if v else math.nan


def summary_rows(rows: list[dict]) -> list[dict]:
    """One row per (file, method) over its seeds: counts, means (wall, length, iterations), worst
    cases (max curvature, min clearance to moving obstacles) and the first collision of a failing seed."""
    out = []
    for key in dict.fromkeys((r["file"], r["method"]) for r in rows):
        runs = [r for r in rows if (r["file"], r["method"]) == key]
        n = len(runs)
        out.append({
            "file": key[0],
            "method": key[1],
            "seeds ok": f"{sum(r['success'] for r in runs)}/{n}",
            "collision-free": f"{sum(r['collision_free'] for r in runs)}/{n}",
            "free (strict / other end)": f"{sum(r['collision_free_strict'] for r in runs)}/{n} / "
                                         f"{sum(r['collision_free_other_end'] for r in runs)}/{n}",
            "CR goal reached": f"{sum(not math.isnan(r['goal_reached_t_s']) for r in runs)}/{n}",
            "wall s": _mean(r["wall_s"] for r in runs),
            "length m": _mean(r["length_m"] for r in runs),
            "duration s": _mean(r["duration_s"] for r in runs),
            "max curvature 1/m": max(r["max_curvature"] for r in runs),
            "min clearance moving m": min(r["min_clearance_moving_m"] for r in runs),
            "closest (first seed)": runs[0]["closest_car"],
            "iterations": _mean(r["iterations"] for r in runs),
            "first collision": next((f"seed {r['seed']}: {r['first_collision']}" for r in runs
                                     if r["first_collision"]), ""),
        })  # fmt: skip
    return out


def markdown_table(summary: list[dict]) -> str:
    """A markdown table of ``summary_rows`` (floats to 3 significant digits)."""
    cols = [k for k in summary[0] if k != "file"]

    def cell(v):
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r[k]) for k in cols) + " |" for r in summary]
    return "\n".join(lines)


# --------------------------------------------------------------------------- figure
def snapshot_times(t_end: float, max_count: int = 12) -> tuple[np.ndarray, float]:
    """Equal time steps (s) from 0 to ``t_end``: the smallest round step giving <= max_count + 1."""
    step = next((s for s in (0.25, 0.5, 1.0, 2.0, 5.0, 10.0) if t_end / s <= max_count), t_end / max_count)
    return np.arange(0.0, t_end + 1e-9, step), step


def _on_map(scenario, xy: np.ndarray) -> np.ndarray:
    """(K,) bool: is each point inside the scenario bounds (a vanished obstacle waits far outside)?"""
    xmin, ymin, xmax, ymax = scenario.bounds
    return (xy[:, 0] >= xmin) & (xy[:, 0] <= xmax) & (xy[:, 1] >= ymin) & (xy[:, 1] <= ymax)


def view_box(scenario, trajs, times: np.ndarray, near: float = 20.0,
             pad: float = 8.0) -> tuple[float, float, float, float]:
    """The part of the map worth showing (m): plans, start, goal and the moving obstacles' centres at
    ``times`` that come within ``near`` m of a plan, grown by ``pad`` and cut to the bounds."""
    pts = [np.array([[scenario.start.x, scenario.start.y], [scenario.goal.x, scenario.goal.y]])]
    pts += [np.column_stack([t.x, t.y]) for t in trajs]
    route = np.vstack(pts)
    for obs in scenario.moving_obstacles:
        xy = obs.pose_at(times)[:, :2]
        gap = np.hypot(xy[:, None, 0] - route[None, :, 0], xy[:, None, 1] - route[None, :, 1]).min(axis=1)
        pts.append(xy[_on_map(scenario, xy) & (gap <= near)])
    allp = np.vstack(pts)
    xmin, ymin, xmax, ymax = scenario.bounds
    lo, hi = allp.min(axis=0) - pad, allp.max(axis=0) + pad
    return max(lo[0], xmin), max(lo[1], ymin), min(hi[0], xmax), min(hi[1], ymax)


def draw_map(ax, scenario, info: dict) -> None:
    """Restricted area grey, drivable area white, lanelet bounds thin grey, static obstacles dark."""
    xmin, ymin, xmax, ymax = scenario.bounds
    if scenario.drivable is not None:
        ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fc=_MAP_GREY, ec="none", zorder=0))
        for poly in scenario.drivable:
            ax.add_patch(PolygonPatch(poly, fc="white", ec="none", zorder=0.5))
    for lane in info["lanelets"]:
        for bound in (lane["left"], lane["right"]):
            ax.plot(bound[:, 0], bound[:, 1], color=_LANE_GREY, lw=0.4, zorder=0.8)
    for poly in scenario.static_obstacles:
        ax.add_patch(PolygonPatch(poly, fc=_ZONE_GREY, ec="black", lw=0.5, zorder=1))


def _outline(ax, poses: np.ndarray, length: float, width: float, colors, filled: bool, zorder: float):
    corners = rectangle_corners(poses[:, 0], poses[:, 1], poses[:, 2], length, width)
    for c, col in zip(corners, colors, strict=True):
        if filled:
            ax.add_patch(PolygonPatch(c, fc=col, ec="black", lw=0.4, alpha=0.85, zorder=zorder))
        else:
            ax.add_patch(PolygonPatch(c, fill=False, ec=col, lw=1.2, zorder=zorder))


def draw_obstacles(ax, scenario, info: dict, times: np.ndarray, norm) -> None:
    """Each moving obstacle: its recorded track (thin red) and its rectangle at ``times`` while it
    is on the map (outline, colour = time), labelled with its CommonRoad id at its first one."""
    for obs, oid in zip(scenario.moving_obstacles, info["obstacle_ids"], strict=True):
        track = np.column_stack([obs.x, obs.y])
        track = track[_on_map(scenario, track)]
        ax.plot(track[:, 0], track[:, 1], color="tab:red", lw=0.6, alpha=0.5, zorder=2)
        poses = obs.pose_at(times)
        keep = _on_map(scenario, poses[:, :2])
        if not keep.any():
            continue
        _outline(ax, poses[keep], obs.length, obs.width, _TIME_CMAP(norm(times[keep])), False, 3)
        x, y = poses[keep][0, :2]
        ax.annotate(str(oid), (x, y), xytext=(3, 3), textcoords="offset points", fontsize=6, color="tab:red",
                    zorder=6, clip_on=True)  # fmt: skip


def _panel_title(row: dict, first_seed: int) -> str:
    verdict = "collision-free" if row["collision_free"] else f"COLLIDES: {row['first_collision']}"
    status = row["status"] if row["status"] == "solved" else f"status {row['status']}"
    return (f"{row['method']} (seed {first_seed}): {verdict}, {status}\n"
            f"{row['length_m']:.1f} m in {row['duration_s']:.2f} s, {row['wall_s']:.1f} s wall; "
            f"closest: {row['closest_car'] or 'no cars'}")  # fmt: skip


def draw_panel(ax, scenario, info: dict, row: dict, result, times: np.ndarray, norm, box) -> None:
    """One method: map, A* start (dotted), cars and ego at ``times``, the path coloured by time."""
    draw_map(ax, scenario, info)
    ax.plot(result.initial.x, result.initial.y, ls=":", color="black", lw=1.0, zorder=2)
    draw_obstacles(ax, scenario, info, times, norm)
    traj = result.trajectory
    pts = np.column_stack([traj.x, traj.y])
    seg = LineCollection(np.stack([pts[:-1], pts[1:]], axis=1), cmap=_TIME_CMAP, norm=norm, lw=2.2, zorder=4)
    seg.set_array(0.5 * (traj.t[:-1] + traj.t[1:]))
    ax.add_collection(seg)
    ego_t = times[times <= traj.duration + 1e-9]
    _outline(ax, traj.at(ego_t), scenario.ego.length, scenario.ego.width, _TIME_CMAP(norm(ego_t)), True, 5)
    first = result.collision.first_collision
    if first is not None:
        ax.plot(first["x"], first["y"], "x", color="red", ms=12, mew=3, zorder=7)
    ax.plot(scenario.start.x, scenario.start.y, "o", color="black", ms=5, zorder=7)
    ax.plot(scenario.goal.x, scenario.goal.y, "*", color="black", ms=9, zorder=7)
    ax.set_xlim(box[0], box[2])
    ax.set_ylim(box[1], box[3])
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    ax.set_title(_panel_title(row, result.seed), fontsize=8)


def plot_scenario(path: Path, source: Path, scenario, info: dict, shown: list[tuple[dict, object]]) -> Path:
    """One panel per method (``shown``: (row, PlanResult) pairs) of the scenario read from ``source``,
    saved as the PNG ``path`` (returned)."""
    t_end = max(res.trajectory.duration for _, res in shown)
    times, step = snapshot_times(t_end)
    norm = plt.Normalize(0.0, max(t_end, 1e-3))
    box = view_box(scenario, [res.trajectory for _, res in shown] + [shown[0][1].initial], times)
    aspect = (box[3] - box[1]) / (box[2] - box[0])
    n = len(shown)
    ncol = 1 if aspect < 0.5 else min(n, 2)
    nrow = math.ceil(n / ncol)
    panel_w = 12.0 if ncol == 1 else 6.0
    size = (panel_w * ncol + 1.0, nrow * (panel_w * aspect + 0.9) + 1.2)
    fig, axes = plt.subplots(nrow, ncol, figsize=size, squeeze=False, layout="constrained")
    for ax, (row, res) in zip(axes.flat, shown, strict=False):
        draw_panel(ax, scenario, info, row, res, times, norm, box)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    handles = [
        Line2D([], [], color=_TIME_CMAP(0.6), lw=2.2, label="planned path (colour = time)"),
        Patch(fc=_TIME_CMAP(0.6), ec="black", label=f"ego every {step:g} s"),
        Patch(fill=False, ec=_TIME_CMAP(0.6), label="recorded car, same times (CommonRoad id)"),
        Line2D([], [], color="tab:red", lw=0.6, label="recorded car track"),
        Line2D([], [], color="black", ls=":", label="A* start"),
        Patch(fc="white", ec=_LANE_GREY, label="drivable (lanelets)"),
        Patch(fc=_MAP_GREY, label="restricted"),
        Patch(fc=_ZONE_GREY, ec="black", label="static obstacle"),
        Line2D([], [], marker="o", color="black", ls="none", label="start"),
        Line2D([], [], marker="*", color="black", ls="none", ms=9, label="goal"),
        Line2D([], [], marker="x", color="red", ls="none", mew=3, label="first collision"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=6, fontsize=7, frameon=False)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=_TIME_CMAP), ax=axes, shrink=0.5, label="time (s)")
    cars, speed = len(scenario.moving_obstacles), scenario.ego.desired_speed
    title = (f"CommonRoad {info['scenario_id']} ({source.name}), planning problem "
             f"{info['planning_problem_id']}: {cars} recorded cars, "
             f"desired speed {speed:.1f} m/s; rectangles every {step:g} s")  # fmt: skip
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", type=Path, default=[SHARED / s for s in DEFAULT_SCENARIOS],
                    help="CommonRoad .xml files (default: the two shared ones)")  # fmt: skip
    ap.add_argument("--methods", nargs="+", choices=sorted(METHODS), default=list(DEFAULT_METHODS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--obstacle-end", choices=sorted(OBSTACLE_END), default="vanish")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "commonroad")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    other = next(k for k in sorted(OBSTACLE_END) if k != args.obstacle_end)

    rows, tables = [], []
    for path in args.scenarios:
        scenario, info = load_commonroad_with_info(path, obstacle_end=args.obstacle_end)
        other_end, _ = load_commonroad_with_info(path, obstacle_end=other)
        print(f"{path.name} ({info['scenario_id']}): {len(scenario.drivable or ())} drivable polygons, "
              f"{len(scenario.static_obstacles)} static, {len(scenario.moving_obstacles)} moving obstacles, "
              f"desired speed {scenario.ego.desired_speed:.2f} m/s", flush=True)  # fmt: skip
        mine, shown = [], []
        for method in args.methods:
            for seed in args.seeds:
                t0 = time.perf_counter()
                result = plan(scenario, method=method, seed=seed)
                row = run_row(path, scenario, other_end, info, result, time.perf_counter() - t0)
                mine.append(row)
                if seed == args.seeds[0]:
                    shown.append((row, result))
                print(f"  {method} seed {seed}: success={row['success']} free={row['collision_free']} "
                      f"strict={row['collision_free_strict']} {other}={row['collision_free_other_end']} "
                      f"status={row['status']} {row['wall_s']:.1f}s {row['first_collision']}",
                      flush=True)  # fmt: skip
        rows += mine
        fig_path = plot_scenario(args.out / f"commonroad_{path.stem}.png", path, scenario, info, shown)
        tables.append(f"### {path.name} ({info['scenario_id']}), obstacle_end={args.obstacle_end}\n\n"
                      f"{markdown_table(summary_rows(mine))}\n\nfigure: {fig_path}\n")  # fmt: skip

    with open(args.out / "commonroad_runs.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    (args.out / "commonroad_runs.json").write_text(json.dumps(rows, indent=1))
    (args.out / "commonroad_summary.md").write_text("\n".join(tables))
    print("\n".join(tables))
    print(f"wrote {args.out}/commonroad_runs.csv, .json, commonroad_summary.md and the figures above")
    return 0


if __name__ == "__main__":
    sys.exit(main())
