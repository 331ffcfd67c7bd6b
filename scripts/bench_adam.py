"""Benchmark the paper's optimiser: ``adam`` (DNFOMP) and ``nfomp`` (static), optionally ``replan``.

Full-length runs from the A* start on the built-in scenarios, one line per (scenario, method, seed):
iterations, wall time, the field-training share of the optimiser's time, the final constraint
residuals, cusps, duration and the exact collision verdict (moving obstacles included).

    python scripts/bench_adam.py                       # crossing, downtown, overpass; 5 seeds
    python scripts/bench_adam.py --scenarios crossing --seeds 0 1 --methods adam
    python scripts/bench_adam.py --replan-seeds 0      # also one replan run per scenario
"""

from __future__ import annotations

import argparse
import time

import torch

from dnfomp_nlp.planning import plan
from dnfomp_nlp.scenarios import SCENARIOS

HEADER = (
    f"{'scenario':9} {'method':6} {'seed':>4} {'iters':>5} {'best':>4} {'wall_s':>7} {'field%':>6} "
    f"{'nh_m':>7} {'vel_m':>7} {'curv':>6} {'cusps':>5} {'dur_s':>6} {'len_m':>6} {'free':>5}  what"
)


def row(r) -> str:
    t = r.timings
    optimiser = t.get("field_training", 0.0) + t.get("solve", 0.0) + t.get("collision_checks", 0.0)
    share = 100.0 * t.get("field_training", 0.0) / optimiser if optimiser > 0 else float("nan")
    best = r.extra.get("best_iteration", "-")
    what = "" if r.collision_free else r.collision.first_collision["what"]
    res, m = r.residuals, r.metrics
    return (
        f"{r.scenario:9} {r.method:6} {r.seed:>4} {r.iterations:>5} {best!s:>4} "
        f"{t['total']:>7.1f} {share:>6.1f} "
        f"{res['nonholonomic']:>7.4f} {res['velocity']:>7.4f} {m['max_curvature']:>6.3f} {m['cusps']:>5.0f} "
        f"{m['duration']:>6.2f} {m['length']:>6.1f} {r.collision_free!s:>5}  {r.status} {what}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--scenarios", nargs="+", default=["crossing", "downtown", "overpass"], choices=SCENARIOS
    )
    parser.add_argument(
        "--methods", nargs="+", default=["adam", "nfomp"], choices=["adam", "nfomp", "replan"]
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--replan-seeds", nargs="*", type=int, default=[], help="seeds of extra replan runs")
    parser.add_argument("--iterations", type=int, default=None, help="override AdamConfig.iterations")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    options = {} if args.iterations is None else {"iterations": args.iterations}
    jobs = [(s, m, seed) for s in args.scenarios for m in args.methods for seed in args.seeds]
    jobs += [
        (s, "replan", seed)
        for s in args.scenarios
        for seed in args.replan_seeds
        if "replan" not in args.methods
    ]
    print(HEADER, flush=True)
    summary: dict[tuple[str, str], list] = {}
    start = time.perf_counter()
    for scenario, method, seed in jobs:
        r = plan(scenario, method=method, seed=seed, **options)
        summary.setdefault((scenario, method), []).append(r)
        print(row(r), flush=True)
    print(f"\nsummary (total {time.perf_counter() - start:.0f} s)")
    for (scenario, method), rs in summary.items():
        ok = sum(r.collision_free and r.metrics["cusps"] == 0 for r in rs)
        wall = sum(r.timings["total"] for r in rs) / len(rs)
        field = sum(r.timings.get("field_training", 0.0) for r in rs) / len(rs)
        print(
            f"{scenario:9} {method:6} collision-free with 0 cusps: {ok}/{len(rs)}; mean wall {wall:.1f} s, "
            f"of which field training {field:.1f} s"
        )


if __name__ == "__main__":
    main()
