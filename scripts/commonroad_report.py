"""Plan in every CommonRoad scenario with several methods and seeds; export, verify, judge by CommonRoad.

Usage (from the repository root; needs ``pip install '.[commonroad]'``)::

    python scripts/commonroad_report.py                        # every shared scenario, ipopt + adam
    python scripts/commonroad_report.py --methods ipopt --seeds 0 --out results/commonroad
    python scripts/commonroad_report.py --scenarios my.xml --vehicle-type 1

For each scenario file, method and seed: ``dnfomp_nlp.plan`` (the default initial path, the method,
our exact verification; its time without the one-offs of the first plan on a map (its map field) or
on a machine (the NLP's compiled Hessian), a column of their own), the export
(``commonroad.ks_states``: KS states on the scenario's time grid from the recorded initial state;
a peer that returns its own CommonRoad states, e.g. ``reactive``, is
exported with those), our exact verdict on the exported trajectory (``geometry.check_trajectory``
of its footprint centres, 5x finer densified), a CommonRoad solution file (``write_solution``) and
CommonRoad's verdict on it (``check_solution``: ``valid_solution`` and each of its parts). The peer
``reactive`` runs too when its package is installed (``compare.peers_reactive``). A scenario that
fails to load, or a run that raises, is a row with the reason; none is skipped.

Writes ``<out>/commonroad_runs.jsonl`` as runs finish, then ``<out>/commonroad_runs.csv`` / ``.json``
(one row per run), ``<out>/commonroad_summary.md`` (one row per scenario and method),
``<out>/solutions/`` (the solution files) and ``<out>/commonroad_report.png``: one panel per scenario
with the road, the goal box, the recorded cars' tracks and each method's exported trajectory (first
seed), CommonRoad's verdict per method in the panel title.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
import time
import traceback
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from matplotlib.patches import Polygon as PolygonPatch  # noqa: E402

from compare.options import typed_options  # noqa: E402
from dnfomp_nlp.commonroad import OBSTACLE_END, load_commonroad_with_info  # noqa: E402
from dnfomp_nlp.commonroad.checker import PARTS, check_initial_state, check_solution  # noqa: E402
from dnfomp_nlp.commonroad.solution import ks_states, peer_states, states_centres, write_solution  # noqa: E402
from dnfomp_nlp.config import resolves  # noqa: E402
from dnfomp_nlp.geometry import check_trajectory, rectangle_corners  # noqa: E402
from dnfomp_nlp.planning import make_config, one_off_seconds, plan  # noqa: E402
from dnfomp_nlp.registry import METHODS  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "scenarios" / "commonroad"
DEFAULT_METHODS = ("ipopt", "adam", "reactive")
STRICT_DENSIFY = {"max_ds": 0.05, "max_dt": 0.01}  # m, s: 5x finer than plan()'s own check
COLUMNS = (
    "file",
    "scenario",
    "method",
    "seed",
    "error",
    "success",
    "status",
    "plan_s",
    "one_off_s",
    "duration_s",
    "plan_collision_free",
    "exported_collision_free",
    "exported_first_collision",
    "export",
    "ks_status",
    "ks_position_error_m",
    "ks_heading_error_rad",
    "cr_accepted",
    "cr_failed",
    *(f"cr_{p}" for p in PARTS),
    "cr_reason",
    "cr_start_failed",
    "solution",
)
METHOD_COLOURS = {
    "ipopt": "tab:blue",
    "adam": "tab:orange",
    "reactive": "tab:green",
    "sqp_osqp": "tab:purple",
}


def register_peers() -> list[str]:
    """Register the optional peers (``reactive``) when their packages import; [] when they do not."""
    try:
        from compare.peers import register_peers as reg
    except ImportError:
        return []
    try:
        return list(reg())
    except Exception as err:  # noqa: BLE001  (a broken optional peer must not stop the report)
        print(f"peers not registered: {type(err).__name__}: {err}", file=sys.stderr)
        return []


def _blank(path: Path, method: str, seed: int) -> dict:
    row = dict.fromkeys(COLUMNS, "")
    row.update(file=path.name, method=method, seed=seed, success=False)
    return row


def export(result, scenario, info) -> tuple[object, object, str]:
    """(states to write, their footprint centres, how) for a plan: the peer's own CommonRoad states
    when it returns them, else ``ks_states`` of the plan."""
    own = peer_states(result)
    if own is not None:
        return own, states_centres(own, info["dt"]), "peer states"
    states, centres = ks_states(
        result.trajectory, scenario, info["vehicle_type"], initial_time_step=info["initial_time_step"]
    )
    return states, centres, "ks fit"


def run_one(row: dict, path: Path, scenario, info, method: str, seed: int, out: Path,
            options: dict | None = None) -> dict:
    """Fill ``row`` (a ``_blank`` row) step by step, so that a step that raises leaves the earlier
    ones; returns what the figure needs (exported centres, verdict)."""
    t0 = time.perf_counter()
    result = plan(scenario, method=method, seed=seed, **(options or {}))
    one_off = one_off_seconds(result.timings)  # a first-time map field (and C compile)
    row.update(
        # the first plan on a map trains its map field once (then cached): reported apart
        plan_s=time.perf_counter() - t0 - one_off,
        one_off_s=one_off,
        success=bool(result.success),
        status=result.status,
        duration_s=result.trajectory.duration,
        plan_collision_free=bool(result.collision_free),
    )
    states, centres, how = export(result, scenario, info)
    strict = check_trajectory(scenario, centres, **STRICT_DENSIFY)
    first = strict.first_collision
    row.update(
        export=how,
        exported_collision_free=bool(strict.collision_free),
        exported_first_collision="" if first is None else f"{first['what']} at t={first['t']:.2f}s",
    )
    if how == "ks fit":
        row.update(
            ks_status=states.status,
            ks_position_error_m=states.max_position_error,
            ks_heading_error_rad=states.max_heading_error,
        )
    sol = write_solution(
        result,
        path,
        out / "solutions",
        vehicle_type=info["vehicle_type"],
        planning_problem_id=info["planning_problem_id"],
        scenario=scenario,
        tag=f"{method}_seed{seed}",
        computation_time=row["plan_s"],
        states=states,
    )
    verdict = check_solution(sol, path)
    row.update(
        solution=str(sol.relative_to(out)),
        cr_accepted=verdict["accepted"],
        cr_failed=" ".join(verdict["failed"]),
        cr_reason=verdict["reason"],
    )
    for p in PARTS:
        part = verdict["parts"].get(p)
        row[f"cr_{p}"] = "" if part is None else bool(part["ok"])
    return {"centres": centres, "verdict": verdict}


def _journal(out: Path, row: dict) -> None:
    """Append a finished row to ``out/commonroad_runs.jsonl`` (a long report keeps what it did)."""
    with open(out / "commonroad_runs.jsonl", "a") as fh:
        fh.write(json.dumps(row, default=str) + "\n")


def run_file(path: Path, methods, seeds, out: Path, obstacle_end: str, vehicle_type: int,
             options: dict | None = None):
    """Rows (and figure data) of every method and seed on one scenario file; options: per method
    its settings (dotted config paths, typed)."""
    try:
        scenario, info = load_commonroad_with_info(path, obstacle_end=obstacle_end, vehicle_type=vehicle_type)
    except Exception as err:  # noqa: BLE001  (a scenario we cannot read is a row, not a stop)
        reason = f"load: {type(err).__name__}: {err}"
        print(f"{path.name}: {reason}", flush=True)
        rows = [_blank(path, m, s) | {"error": reason} for m in methods for s in seeds]
        for row in rows:
            _journal(out, row)
        return rows, None, None, {}
    print(
        f"{path.name} ({info['scenario_id']}): goal {info['goal_kind']}, {len(scenario.moving_obstacles)} "
        f"moving obstacles, start v {scenario.start.v} m/s, goal window {scenario.goal_region.time} s",
        flush=True,
    )
    # CommonRoad's verdict on the recorded initial state alone: where it fails, no solution passes
    try:
        start = check_initial_state(path, vehicle_type, info["planning_problem_id"])
        start_failed = " ".join(start["start_failed"])
    except Exception as err:  # noqa: BLE001  (a side check must not stop the report)
        start, start_failed = {"reason": f"{type(err).__name__}: {err}"}, ""
        print(f"  initial-state check failed: {start['reason']}", flush=True)
    if start_failed:
        print(f"  CommonRoad rejects the recorded initial state itself: {start_failed} "
              f"({start['reason']})", flush=True)
    rows, shown = [], {}
    for method in methods:
        for seed in seeds:
            row = _blank(path, method, seed) | {"scenario": info["scenario_id"],
                                                 "cr_start_failed": start_failed}
            try:
                data = run_one(row, path, scenario, info, method, seed, out, (options or {}).get(method))
                if seed == seeds[0]:
                    shown[method] = data
            except Exception as err:  # noqa: BLE001
                row["error"] = f"{type(err).__name__}: {err}"
                if not isinstance(err, ValueError):  # a ValueError says what it is; others need a trace
                    traceback.print_exc(limit=3)
            rows.append(row)
            _journal(out, row)
            print(
                f"  {method} seed {seed}: {row['status']} plan {_num(row['plan_s'])} s "
                f"(+ one-off map field, compile {_num(row['one_off_s'])} s), exported "
                f"free={row['exported_collision_free']}, CommonRoad: "
                f"{'accepted' if row['cr_accepted'] is True else 'rejected ' + str(row['cr_failed'])} "
                f"{row['error']}",
                flush=True,
            )
    return rows, scenario, info, shown


def _num(v) -> str:
    return f"{v:.2f}" if isinstance(v, float) else str(v)


# --------------------------------------------------------------------------- tables
def summary_rows(rows: list[dict]) -> list[dict]:
    """One row per (file, method): counts over seeds, median plan time, failed CommonRoad parts."""
    out = []
    for key in dict.fromkeys((r["file"], r["method"]) for r in rows):
        runs = [r for r in rows if (r["file"], r["method"]) == key]
        n = len(runs)
        times = [r["plan_s"] for r in runs if isinstance(r["plan_s"], float)]
        failed = sorted({p for r in runs for p in str(r["cr_failed"]).split() if p})
        errors = sorted({r["error"] for r in runs if r["error"]})
        out.append(
            {
                "scenario": key[0].removesuffix(".xml"),
                "method": key[1],
                "plan ok": f"{sum(bool(r['success']) for r in runs)}/{n}",
                "median plan s": statistics.median(times) if times else math.nan,
                "one-off s (map field, compile)": max(
                    [r["one_off_s"] for r in runs if isinstance(r["one_off_s"], float)],
                    default=math.nan,
                ),
                "exported free (ours)": f"{sum(r['exported_collision_free'] is True for r in runs)}/{n}",
                "CommonRoad accepted": f"{sum(r['cr_accepted'] is True for r in runs)}/{n}",
                "failed parts": ", ".join(failed),
                "error": "; ".join(errors)[:160],
            }
        )
    return out


def markdown_table(summary: list[dict]) -> str:
    cols = list(summary[0])

    def cell(v):
        return f"{v:.3g}" if isinstance(v, float) else str(v).replace("|", "/")

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r[k]) for k in cols) + " |" for r in summary]
    return "\n".join(lines)


def totals(rows: list[dict]) -> str:
    """Per method: accepted scenarios (any seed / all seeds) and the median plan time."""
    lines = []
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        files = list(dict.fromkeys(r["file"] for r in mine))
        all_ok = sum(all(r["cr_accepted"] is True for r in mine if r["file"] == f) for f in files)
        first = sum(next(r for r in mine if r["file"] == f)["cr_accepted"] is True for f in files)
        times = [r["plan_s"] for r in mine if isinstance(r["plan_s"], float)]
        med = statistics.median(times) if times else math.nan
        lines.append(
            f"- {method}: CommonRoad accepted {first}/{len(files)} scenarios with the first seed, "
            f"{all_ok}/{len(files)} with every seed; median plan time {med:.2f} s over {len(times)} runs"
        )
    starts = {r["file"].removesuffix(".xml"): r["cr_start_failed"] for r in rows if r["cr_start_failed"]}
    if starts:
        lines.append(
            "- CommonRoad rejects the recorded initial state itself (a solution holding only it fails "
            "these parts, so no planner can be accepted there): "
            + ", ".join(f"{k} ({v})" for k, v in starts.items())
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------- figure
def _view(scenario, trajs, pad: float = 8.0, reach: float = 25.0):
    """(lower-left, upper-right, goal box corners): the start, the exported trajectories and the part
    of the goal box within ``reach`` m of them (a goal box can be a whole 200 m lanelet), grown by
    ``pad`` m."""
    from shapely.geometry import MultiPoint
    from shapely.geometry import Polygon as ShapelyPolygon

    g, r = scenario.goal, scenario.goal_region
    goal = rectangle_corners(
        np.array([g.x]),
        np.array([g.y]),
        np.array([g.theta]),
        2 * max(r.half_length, 0.5),
        2 * max(r.half_width, 0.5),
    )[0]
    pts = np.vstack(
        [np.array([[scenario.start.x, scenario.start.y]])] + [np.column_stack([t.x, t.y]) for t in trajs]
    )
    near = MultiPoint([tuple(p) for p in pts]).buffer(reach if trajs else 1e3)
    seen = ShapelyPolygon(goal).intersection(near)
    if not seen.is_empty:
        pts = np.vstack([pts, np.asarray(seen.exterior.coords) if hasattr(seen, "exterior") else goal])
    return pts.min(axis=0) - pad, pts.max(axis=0) + pad, goal


def draw_panel(ax, scenario, info, shown: dict, title: str) -> None:
    trajs = [d["centres"] for d in shown.values()]
    lo, hi, goal = _view(scenario, trajs)
    ax.set_facecolor("#bdbdbd")
    for poly in scenario.drivable or ():
        ax.add_patch(PolygonPatch(poly, fc="white", ec="none", zorder=0.5))
    for lane in info["lanelets"]:
        for bound in (lane["left"], lane["right"]):
            ax.plot(bound[:, 0], bound[:, 1], color="#9a9a9a", lw=0.3, zorder=0.8)
    for poly in scenario.static_obstacles:
        ax.add_patch(PolygonPatch(poly, fc="#6e6e6e", ec="black", lw=0.4, zorder=1))
    for obs in scenario.moving_obstacles:
        ax.plot(obs.x, obs.y, color="tab:red", lw=0.6, alpha=0.6, zorder=2)
    ax.add_patch(PolygonPatch(goal, fill=False, ec="tab:green", lw=1.2, ls="--", zorder=3))
    for method, d in shown.items():
        c = d["centres"]
        colour = METHOD_COLOURS.get(method, "black")
        ax.plot(c.x, c.y, color=colour, lw=1.6, zorder=4)
        end = rectangle_corners(c.x[-1:], c.y[-1:], c.theta[-1:], scenario.ego.length, scenario.ego.width)[0]
        ax.add_patch(PolygonPatch(end, fc=colour, ec="black", lw=0.4, alpha=0.8, zorder=5))
    ax.plot(scenario.start.x, scenario.start.y, "o", color="black", ms=4, zorder=6)
    # the view, grown to fill the panel with square metres (the road patches reach far beyond it)
    ax.dataLim.set_points(np.array([lo, hi]))
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view(tight=True)
    ax.tick_params(labelsize=6)
    ax.set_title(title, fontsize=8)


def plot_report(path: Path, panels: list, methods) -> Path:
    """One panel per scenario (``panels``: (file name, scenario or None, info, shown, rows))."""
    n = len(panels)
    ncol = min(n, 2)  # wide panels: most CommonRoad scenarios are long roads
    nrow = math.ceil(n / ncol)
    fig, axes = plt.subplots(
        nrow, ncol, figsize=(8.0 * ncol, 3.6 * nrow + 1.2), squeeze=False, layout="constrained"
    )
    for ax, (name, scenario, info, shown, rows) in zip(axes.flat, panels, strict=False):
        verdicts = []
        for m in methods:
            mine = [r for r in rows if r["method"] == m]
            ok = sum(r["cr_accepted"] is True for r in mine)
            parts = sorted({p for r in mine for p in str(r["cr_failed"]).split() if p})
            bad = " (" + ", ".join(parts) + ")" if parts else ""
            errors = sorted({r["error"].split(":")[0] for r in mine if r["error"]})
            bad += f" [no plan: {', '.join(errors)}]" if errors else ""
            verdicts.append(f"{m}: {ok}/{len(mine)} accepted{bad}")
        title = name.removesuffix(".xml") + "\n" + "\n".join(verdicts)
        if scenario is None:
            ax.text(0.5, 0.5, rows[0]["error"][:200], ha="center", va="center", wrap=True, fontsize=7)
            ax.set_axis_off()
            ax.set_title(title, fontsize=7)
            continue
        draw_panel(ax, scenario, info, shown, title)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    handles = [
        Line2D([], [], color=METHOD_COLOURS.get(m, "black"), lw=1.6, label=f"{m}: exported trajectory")
        for m in methods
    ]
    handles += [
        Patch(fill=False, ec="tab:green", ls="--", label="goal box (inside CommonRoad's goal)"),
        Line2D([], [], color="tab:red", lw=0.6, label="recorded cars' tracks"),
        Patch(fc="white", ec="#9a9a9a", label="lanelets (drivable)"),
        Patch(fc="#6e6e6e", label="static obstacle"),
        Line2D([], [], marker="o", color="black", ls="none", ms=4, label="recorded start"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(
        "CommonRoad scenarios: each method's exported KS trajectory (first seed; filled car = last state)\n"
        "panel titles: runs accepted by CommonRoad's valid_solution out of the seeds, and the checks "
        "that failed",
        fontsize=10,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--scenarios",
        nargs="+",
        type=Path,
        default=None,
        help="CommonRoad .xml files (default: every .xml in ../shared/scenarios/commonroad)",
    )
    ap.add_argument(
        "--methods",
        nargs="+",
        default=None,
        help=f"default: {' '.join(DEFAULT_METHODS)} (reactive when installed)",
    )
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--obstacle-end", choices=OBSTACLE_END, default="vanish")
    ap.add_argument("--vehicle-type", type=int, default=2, choices=(1, 2, 3))
    ap.add_argument("--out", type=Path, default=REPO / "results" / "commonroad")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="PATH=VALUE",
                    help="a setting for every method whose config has it, e.g. --set field_model=scenario")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    register_peers()
    methods = args.methods or [m for m in DEFAULT_METHODS if m in METHODS]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        ap.error(f"unknown or not installed methods {unknown}; registered: {sorted(METHODS)}")
    bad = [item for item in args.settings if "=" not in item]
    if bad:
        ap.error(f"--set takes PATH=VALUE, got {bad}")
    texts = dict(item.split("=", 1) for item in args.settings)
    unused = [k for k in texts if not any(resolves(make_config(m), k) for m in methods)]
    if unused:
        ap.error(f"--set {unused}: no setting of that name in the configs of {methods}")
    try:  # typed by each method's config tree: a bad setting fails here, before any run
        options = {m: typed_options(m, {k: v for k, v in texts.items() if resolves(make_config(m), k)},
                                    make_config) for m in methods}
    except (ValueError, TypeError) as err:
        ap.error(str(err))
    files = args.scenarios or sorted(SHARED.glob("*.xml"))
    if not files:
        ap.error(f"no CommonRoad files (looked in {SHARED})")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "commonroad_runs.jsonl").unlink(missing_ok=True)

    rows, panels = [], []
    for path in files:
        mine, scenario, info, shown = run_file(
            Path(path), methods, args.seeds, args.out, args.obstacle_end, args.vehicle_type, options
        )
        rows += mine
        panels.append((Path(path).name, scenario, info, shown, mine))

    with open(args.out / "commonroad_runs.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    (args.out / "commonroad_runs.json").write_text(json.dumps(rows, indent=1, default=str))
    fig = plot_report(args.out / "commonroad_report.png", panels, methods)
    text = (
        f"## CommonRoad scenarios ({len(files)} files, methods {', '.join(methods)}, seeds "
        f"{' '.join(map(str, args.seeds))}, vehicle type {args.vehicle_type}, "
        f"obstacle_end {args.obstacle_end}{', settings ' + ' '.join(args.settings) if args.settings else ''})"
        f"\n\n{totals(rows)}\n\n{markdown_table(summary_rows(rows))}\n\nfigure: {fig}\n"
    )
    (args.out / "commonroad_summary.md").write_text(text)
    print(text)
    print(f"wrote {args.out}/commonroad_runs.csv, .json, commonroad_summary.md, {fig.name} and solutions/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
