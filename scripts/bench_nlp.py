"""Side-by-side benchmark of the NLP planners against the Adam baseline, in one process.

    python scripts/bench_nlp.py            # 3 scenarios x 5 seeds: ipopt, adam, sqp_osqp (if registered)
    python scripts/bench_nlp.py --quick    # 1 seed, crossing only

Prints a markdown table: success, wall time of plan(), trajectory_cost (the same objective for all),
max residuals, rounds and timing split (medians with min-max), and the warm re-solve time after a
0.1 s shift of the obstacle's schedule (ipopt only).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from dnfomp_nlp.plan import METHODS, plan, problem_from_scenario
from dnfomp_nlp.planners_nlp import resolve_warm
from dnfomp_nlp.scenario import load_scenario
from formulations.problem import trajectory_cost


def _stat(values: list[float], fmt: str = "{:.2f}") -> str:
    if not values:
        return "-"
    return f"{fmt.format(statistics.median(values))} ({fmt.format(min(values))}-{fmt.format(max(values))})"


def _shifted(scenario, dt: float):
    o = scenario.moving_obstacles[0]
    return scenario.with_moving_obstacles([type(o)(o.length, o.width, o.t + dt, o.x, o.y, o.theta)])


def run_one(name: str, method: str, seed: int) -> dict:
    t0 = time.perf_counter()
    r = plan(name, method=method, seed=seed)
    wall = time.perf_counter() - t0
    row = {
        "success": r.success,
        "wall": wall,
        "cost": trajectory_cost(
            r.trajectory.poses, problem_from_scenario(load_scenario(name), r.trajectory.n)
        ),
        "nh": r.residuals["nonholonomic"],
        "speed": r.residuals["speed_excess"],
        "vel": r.residuals["velocity"],
        "rounds": r.rounds,
        "iters": r.iterations,
        "field": r.timings.get("field_training", 0.0),
        "solve": r.timings.get("solve", 0.0),
        "build": r.timings.get("build", 0.0),
    }
    if method == "ipopt" and "warm_state" in r.extra:
        w = resolve_warm(r, _shifted(load_scenario(name), 0.1))
        row.update(
            warm_total=w.timings["total"],
            warm_solve=w.timings["solve"],
            warm_ok=w.collision_free,
            warm_iters=w.iterations,
        )
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 seed, crossing only")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--scenarios", nargs="*", default=["crossing", "downtown", "overpass"])
    ap.add_argument("--methods", nargs="*", default=["ipopt", "adam", "sqp_osqp"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    seeds = range(1 if args.quick else args.seeds)
    scenarios = ["crossing"] if args.quick else args.scenarios
    methods = [m for m in args.methods if m in METHODS]
    skipped = [m for m in args.methods if m not in METHODS]
    print(
        "| scenario | method | success | wall s | cost | max nh | max speed excess | max vel delta | rounds "
        "| field s | build s | solve s | warm re-solve ms (solve ms) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in scenarios:
        for method in methods:
            rows = [run_one(name, method, s) for s in seeds]
            warm = [r for r in rows if "warm_total" in r]
            warm_s = (
                "-"
                if not warm
                else (
                    f"{_stat([1e3 * r['warm_total'] for r in warm], '{:.0f}')} "
                    f"({_stat([1e3 * r['warm_solve'] for r in warm], '{:.0f}')})"
                )
            )
            print(
                f"| {name} | {method} | {sum(r['success'] for r in rows)}/{len(rows)} "
                f"| {_stat([r['wall'] for r in rows])} | {_stat([r['cost'] for r in rows], '{:.0f}')} "
                f"| {max(r['nh'] for r in rows):.1e} | {max(r['speed'] for r in rows):.1e} "
                f"| {max(r['vel'] for r in rows):.1e} | {_stat([r['rounds'] for r in rows], '{:.0f}')} "
                f"| {_stat([r['field'] for r in rows])} | {_stat([r['build'] for r in rows])} "
                f"| {_stat([r['solve'] for r in rows])} | {warm_s} |",
                flush=True,
            )
    if skipped:
        print(f"\nnot registered, skipped: {', '.join(skipped)}")


if __name__ == "__main__":
    main()
