"""Plan in the CommonRoad scenarios with every method; print a table, save records and a figure.

Usage (from the repository root; needs ``pip install .[commonroad]``)::

    python scripts/commonroad_report.py                       # both shared scenarios, all methods
    python scripts/commonroad_report.py --methods ipopt adam --out results/commonroad
    python scripts/commonroad_report.py --scenarios my.xml --obstacle-end hold

Writes ``<out>/commonroad_runs.csv``, ``<out>/commonroad_runs.json`` and one figure per scenario,
``<out>/commonroad_<scenario name>.png`` (plans, the A* start, obstacles at a few times).
Every plan goes through ``dnfomp_nlp.plan`` (exact verification against all moving obstacles, metrics).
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
from matplotlib.patches import Polygon as PolygonPatch  # noqa: E402

from dnfomp_nlp.commonroad import OBSTACLE_END, load_commonroad  # noqa: E402
from dnfomp_nlp.geometry import rectangle_corners  # noqa: E402
from dnfomp_nlp.plan import plan  # noqa: E402
from dnfomp_nlp.registry import METHODS  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "scenarios" / "commonroad"
DEFAULT_SCENARIOS = ("ZAM_Tutorial-1_2_T-1.xml", "USA_Peach-4_8_T-1.xml")
COLUMNS = (
    "scenario", "method", "success", "collision_free", "status", "first_collision", "time_s",
    "iterations", "length_m", "duration_s", "cusps", "max_curvature", "normalized_curvature", "aol",
    "max_speed_error", "min_clearance_moving_m",
)  # fmt: skip


def run_row(result) -> dict:
    """One flat record of a PlanResult (NaN where a number is missing)."""
    m, c = result.metrics, result.collision
    first = c.first_collision
    return {
        "scenario": result.scenario,
        "method": result.method,
        "success": bool(result.success),
        "collision_free": bool(result.collision_free),
        "status": result.status,
        "first_collision": "" if first is None else f"{first['what']} at t={first['t']:.2f}s",
        "time_s": result.timings.get("total", math.nan),
        "iterations": result.iterations,
        "length_m": m.get("length", math.nan),
        "duration_s": m.get("duration", math.nan),
        "cusps": m.get("cusps", math.nan),
        "max_curvature": m.get("max_curvature", math.nan),
        "normalized_curvature": m.get("normalized_curvature", math.nan),
        "aol": m.get("aol", math.nan),
        "max_speed_error": m.get("max_speed_error", math.nan),
        "min_clearance_moving_m": c.min_clearance_moving,
    }


def markdown_table(rows: list[dict]) -> str:
    cols = ("scenario", "method", "success", "collision_free", "status", "time_s", "length_m", "duration_s",
            "cusps", "max_curvature", "normalized_curvature", "aol", "min_clearance_moving_m")  # fmt: skip

    def cell(v):
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r[k]) for k in cols) + " |" for r in rows]
    return "\n".join(lines)


def _rect(x: float, y: float, theta: float, length: float, width: float) -> np.ndarray:
    """Corners (4, 2) of a rectangle centred at (x, y) with heading theta."""
    return rectangle_corners(np.array([x]), np.array([y]), np.array([theta]), length, width)[0]


def draw_scenario(ax, scenario, plans: dict, n_snapshots: int = 4) -> None:
    """Drivable area, static obstacles, moving obstacles (trace + rectangles at a few times along
    the longest plan) and each plan's (x, y) path with the ego drawn at the same times."""
    for poly in scenario.drivable or ():
        ax.add_patch(PolygonPatch(poly, fc="0.88", ec="0.6", lw=0.5))
    for poly in scenario.static_obstacles:
        ax.add_patch(PolygonPatch(poly, fc="0.25", ec="k", lw=0.5))
    horizon = max([p.duration for p in plans.values()] + [1.0])
    times = np.linspace(0.0, horizon, n_snapshots)
    cmap = plt.get_cmap("viridis")
    xmin, ymin, xmax, ymax = scenario.bounds
    for mo in scenario.moving_obstacles:
        inside = (mo.x >= xmin) & (mo.x <= xmax) & (mo.y >= ymin) & (mo.y <= ymax)
        ax.plot(mo.x[inside], mo.y[inside], color="tab:red", lw=0.8, alpha=0.6)
        for k, t in enumerate(times):
            x, y, th = mo.pose_at([t])[0]
            if xmin <= x <= xmax and ymin <= y <= ymax:
                edge = cmap(k / max(1, n_snapshots - 1))
                ax.add_patch(PolygonPatch(_rect(x, y, th, mo.length, mo.width), fc="none", ec=edge, lw=1.0))
    colors = plt.get_cmap("tab10")
    for i, (name, traj) in enumerate(plans.items()):
        p = traj.poses
        ax.plot(p[:, 0], p[:, 1], color=colors(i), lw=1.5, label=name)
        for t in times[times <= traj.duration]:
            x, y, th, _ = traj.at([t])[0]
            corners = _rect(x, y, th, scenario.ego.length, scenario.ego.width)
            ax.add_patch(PolygonPatch(corners, fc=colors(i), alpha=0.25, ec=colors(i), lw=0.8))
    ax.plot(scenario.start.x, scenario.start.y, "go", ms=5, label="start")
    ax.plot(scenario.goal.x, scenario.goal.y, "r*", ms=9, label="goal")
    ax.set_title(f"{scenario.name}  (rectangles at t = {', '.join(f'{t:.1f}' for t in times)} s)", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.legend(fontsize=6, loc="best")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=[str(SHARED / s) for s in DEFAULT_SCENARIOS],
                    help="CommonRoad .xml files (default: the two shared ones)")  # fmt: skip
    ap.add_argument("--methods", nargs="+", choices=sorted(METHODS), default=sorted(METHODS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--obstacle-end", choices=sorted(OBSTACLE_END), default="vanish")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "commonroad")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)

    rows, figures = [], []
    for path in args.scenarios:
        scenario = load_commonroad(path, obstacle_end=args.obstacle_end)
        print(f"{scenario.name}: {len(scenario.drivable or ())} drivable polygons, "
              f"{len(scenario.static_obstacles)} static, {len(scenario.moving_obstacles)} moving obstacles, "
              f"desired speed {scenario.ego.desired_speed:.2f} m/s", flush=True)  # fmt: skip
        plans = {}
        for method in args.methods:
            t0 = time.perf_counter()
            result = plan(scenario, method=method, seed=args.seed)
            row = run_row(result)
            rows.append(row)
            plans.setdefault("A* (initial)", result.initial)
            plans[f"{method} ({'ok' if result.success else result.status})"] = result.trajectory
            wall = time.perf_counter() - t0
            print(f"  {method}: success={row['success']} collision_free={row['collision_free']} "
                  f"status={row['status']} {wall:.1f}s {row['first_collision']}", flush=True)  # fmt: skip
        figures.append((scenario, plans))

    with open(args.out / "commonroad_runs.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    (args.out / "commonroad_runs.json").write_text(json.dumps(rows, indent=1))

    for scenario, plans in figures:
        xmin, ymin, xmax, ymax = scenario.bounds
        aspect = (ymax - ymin) / (xmax - xmin)
        fig, ax = plt.subplots(figsize=(9.0, max(2.5, min(9.0, 9.0 * aspect + 0.8))))
        draw_scenario(ax, scenario, plans)
        fig.tight_layout()
        fig.savefig(args.out / f"commonroad_{scenario.name}.png", dpi=150)
        plt.close(fig)
    print(markdown_table(rows))
    print(f"wrote {args.out}/commonroad_runs.csv, commonroad_runs.json and commonroad_<scenario>.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
