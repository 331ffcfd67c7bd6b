"""The ``reactive`` peer (CommonRoad reactive planner, default configuration) on every CommonRoad XML.

Per scenario: the planner's outcome (compare/peers_reactive.py), whether our exact geometry finds the
converted footprint-centre trajectory collision-free (``geometry.check_trajectory``: dense in space and
time; and at the planner's time steps only), the wall time of the run (route, coordinate system, planner
set-up and the receding-horizon loop) and the median time of one planning cycle, and CommonRoad's own
verdict: ``commonroad_dc.feasibility.solution_checker.valid_solution`` on the KS solution of
``extra["commonroad_states"]`` (vehicle type of the run, cost function JB1), with each of its parts run on
its own (initial state, goal, obstacle collision, road boundary, feasibility) so that every failing part
shows (``dnfomp_nlp.commonroad.check_solution``). Needs the peers environment
(``pip install '.[dev,commonroad,peers]'``).

    python scripts/bench_reactive.py [--dir ../shared/scenarios/commonroad] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

from compare import peers_reactive as rp  # noqa: E402
from dnfomp_nlp.geometry import check_trajectory, collision_mask  # noqa: E402

DEFAULT_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "scenarios" / "commonroad"


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"[:160]


def load_scenario(path: Path):
    """Our Scenario of the file (for the geometry verdict), or a stand-in that has only ``source``."""
    try:
        from dnfomp_nlp.commonroad import load_commonroad

        return load_commonroad(path), ""
    except Exception as err:  # noqa: BLE001 -- a row of the table, not a crash
        return SimpleNamespace(source=str(path), ego=None), _first_line(err)


def commonroad_verdict(path: Path, out) -> dict:
    """``dnfomp_nlp.commonroad.check_solution`` (valid_solution part by part) on the run's KS states.

    The solution is built from ``extra["commonroad_states"]`` as they are (KS, the run's vehicle type,
    cost function JB1), not refitted.
    """
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.solution import (
        CostFunction,
        PlanningProblemSolution,
        Solution,
        VehicleModel,
        VehicleType,
    )
    from commonroad.scenario.trajectory import Trajectory as CrTrajectory

    from dnfomp_nlp.commonroad.checker import check_solution

    states = out.extra["commonroad_states"]
    if len(states) < 2:
        return {"accepted": False, "reason": "no trajectory (no step executed)", "failed": []}
    pps = PlanningProblemSolution(planning_problem_id=out.extra["planning_problem_id"],
                                  vehicle_type=VehicleType(out.extra["vehicle_type"]),
                                  vehicle_model=VehicleModel.KS, cost_function=CostFunction.JB1,
                                  trajectory=CrTrajectory(states[0].time_step, states))
    cr, _ = CommonRoadFileReader(str(path)).open()
    verdict = check_solution(Solution(cr.scenario_id, [pps]), path)
    return {"accepted": bool(verdict["accepted"]), "failed": verdict["failed"],
            "reason": ", ".join(verdict["failed"]) + (f" (step {verdict['infeasible_step']})"
                                                      if verdict.get("infeasible_step") is not None else ""),
            "verdict": verdict}


def bench_one(path: Path, config: rp.ReactiveConfig) -> dict:
    scenario, load_error = load_scenario(path)
    t0 = time.perf_counter()
    out = rp.run_reactive(scenario, None, 0, config)
    wall = time.perf_counter() - t0
    row = {"scenario": path.stem, "status": out.status.value, "outcome": out.extra["outcome"],
           "message": out.message, "wall_s": wall, "build_s": out.timings["build"],
           "cycles": out.iterations,
           "cycle_median_s": statistics.median([r["plan_s"] for r in out.trace]) if out.trace else math.nan,
           "steps": len(out.extra["commonroad_states"]),
           "duration_s": out.trajectory.duration}
    if load_error or len(out.extra["commonroad_states"]) < 2:
        row.update(geometry="n/a", geometry_at_steps="n/a",
                   geometry_note=load_error or "no step executed")
    else:
        report = check_trajectory(scenario, out.trajectory)
        at_steps = not bool(np.any(collision_mask(scenario, out.trajectory.poses)))
        first = report.first_collision
        row.update(geometry="free" if report.collision_free else "collision",
                   geometry_at_steps="free" if at_steps else "collision",
                   geometry_note="" if first is None else f"{first['what']} at t = {first['t']:.2f} s",
                   min_clearance_moving=report.min_clearance_moving,
                   min_clearance_static=report.min_clearance_static)
    row["success"] = out.status.converged and row["geometry"] == "free"
    row.update(commonroad_verdict(path, out))
    return row


def table(rows: list[dict]) -> str:
    head = ("| scenario | outcome | success | geometry (dense / at steps) | plan time s | cycle s (median) "
            "| valid_solution | failed parts |")
    lines = [head, "|" + "---|" * 8]
    for r in rows:
        note = f" ({r['geometry_note']})" if r["geometry_note"] else ""
        lines.append(
            f"| {r['scenario']} | {r['outcome']} | {'yes' if r['success'] else 'no'} "
            f"| {r['geometry']} / {r['geometry_at_steps']}{note} "
            f"| {r['wall_s']:.1f} | {r['cycle_median_s']:.3f} | {'accepted' if r['accepted'] else 'refused'} "
            f"| {r['reason']} |")
    n = len(rows)
    lines.append("")
    lines.append(f"success {sum(r['success'] for r in rows)}/{n}, goal reached "
                 f"{sum(r['outcome'] == 'goal_reached' for r in rows)}/{n}, valid_solution accepted "
                 f"{sum(r['accepted'] for r in rows)}/{n}, median plan time "
                 f"{statistics.median(r['wall_s'] for r in rows):.1f} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", type=Path, default=DEFAULT_DIR, help="folder of CommonRoad .xml files")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    if not rp.available():
        print(rp.INSTALL_HINT, file=sys.stderr)
        return 2
    files = sorted(args.dir.glob("*.xml"))
    if not files:
        print(f"no .xml files in {args.dir}", file=sys.stderr)
        return 2
    warnings.simplefilter("ignore")  # clcs and commonroad-io warn on every file
    rows = []
    for f in files:
        rows.append(bench_one(f, rp.ReactiveConfig()))
        r = rows[-1]
        print(f"{r['scenario']}: {r['outcome']}, geometry {r['geometry']}, {r['wall_s']:.1f} s, "
              f"{'accepted' if r['accepted'] else 'refused: ' + r['reason']}", file=sys.stderr, flush=True)
    print(table(rows))
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
