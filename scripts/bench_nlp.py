"""Side-by-side benchmark of the NLP planners against the paper's Adam/Lagrange optimiser, in one process.

    python scripts/bench_nlp.py                 # 3 scenarios x 5 seeds, every variant below
    python scripts/bench_nlp.py --quick         # 1 seed, crossing only
    python scripts/bench_nlp.py --variants ipopt,adam --seeds 3 --json results/bench_nlp.json

Variants: ``ipopt`` (the default NLP: the factored field, a map field trained once per map and cached
plus the shipped pair field, nothing trained per plan), ``ipopt_scenario`` (the per-scenario field the
paper trains, tanh, retrained every plan), ``ipopt_relu`` (the paper's ReLU field in the same NLP),
``ipopt_relu_smooth`` (that ReLU field exported with softplus of beta 5 in place of each ReLU,
``loop.smooth_relu``),
``sqp_osqp`` (Gauss-Newton SQP with OSQP, default field), ``adam`` (the paper's optimiser, 700
iterations as the paper) and ``nfomp`` (static baseline). Every run starts from the same default
initial path (``planning.initial_path``: heading-aware Hybrid A*, timed around the moving cars),
computed once per scenario; its time is added to every run's total, so "total" is the whole plan
(initial path, field training, NLP build, solve, exact verification). The factored field's one-off
map field (trained the first time a map is seen, then read from the cache) is not in "total": it is
reported in its own column. Before timing, one small plan per variant warms up torch and CasADi (the
first plan in a process pays about 1 s of one-off initialisation).

Reported per (scenario, variant), medians with min-max over seeds: success (converged and collision-free
by the exact geometry), total wall time, for adam also the time at which its first ground-truth check
found a collision-free iterate (it keeps iterating to 700 as the paper does), the trajectory cost
(``formulations.problem.trajectory_cost``: the same objective for every method), max residuals, rounds,
the timing split, and for ipopt the warm re-solve after the obstacle's schedule shifts by 0.1 s.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from dnfomp_nlp.planners_nlp import resolve_warm
from dnfomp_nlp.planning import initial_path, plan, problem_from_scenario
from dnfomp_nlp.scenario import load_scenario
from formulations.problem import trajectory_cost

VARIANTS: dict[str, tuple[str, dict]] = {
    "ipopt": ("ipopt", {}),
    "ipopt_scenario": ("ipopt", {"field_model": "scenario"}),
    "ipopt_relu": ("ipopt", {"field_model": "scenario", "field.activation": "relu"}),
    "ipopt_relu_smooth": (
        "ipopt", {"field_model": "scenario", "field.activation": "relu", "loop.smooth_relu": 5.0}
    ),
    "sqp_osqp": ("sqp_osqp", {}),
    "adam": ("adam", {}),
    "nfomp": ("nfomp", {}),
}


def _stat(values: list[float], fmt: str = "{:.2f}") -> str:
    values = [v for v in values if v == v]
    if not values:
        return "-"
    return f"{fmt.format(statistics.median(values))} ({fmt.format(min(values))}-{fmt.format(max(values))})"


def _shifted(scenario, dt: float):
    o = scenario.moving_obstacles[0]
    return scenario.with_moving_obstacles([type(o)(o.length, o.width, o.t + dt, o.x, o.y, o.theta)])


def _first_free_s(result) -> float:
    """Wall time (s since the method started) of the first ground-truth check that found no collision."""
    for row in result.trace:
        if row.get("checked_free") == 1.0:
            return float(row["wall_s"])
    return float("nan")


def run_one(scenario, initial, astar_s: float, variant: str, seed: int, warm_resolve: bool) -> dict:
    method, options = VARIANTS[variant]
    t0 = time.perf_counter()
    r = plan(scenario, method=method, seed=seed, initial=initial, **options)
    wall = time.perf_counter() - t0 + astar_s
    row = {
        "variant": variant,
        "seed": seed,
        "success": bool(r.success),
        "collision_free": bool(r.collision_free),
        "status": r.status,
        "total_s": wall,
        "first_free_s": _first_free_s(r) if method == "adam" else float("nan"),
        "cost": trajectory_cost(r.trajectory.poses, problem_from_scenario(scenario, r.trajectory.n)),
        "nonholonomic": r.residuals["nonholonomic"],
        "speed_excess": r.residuals["speed_excess"],
        "velocity": r.residuals["velocity"],
        "rounds": r.rounds,
        "iterations": r.iterations,
        "field_s": r.timings.get("field_training", 0.0),
        "build_s": r.timings.get("build", 0.0),
        "solve_s": r.timings.get("solve", 0.0),
        "map_field_s": r.timings.get("map_field_one_off", float("nan")),
        "duration_s": r.metrics["duration"],
    }
    if warm_resolve and method == "ipopt" and "warm_state" in r.extra:
        w = resolve_warm(r, _shifted(scenario, 0.1))
        row.update(
            warm_total_s=w.timings["total"],
            warm_solve_s=w.timings["solve"],
            warm_ok=bool(w.collision_free and w.status.converged),
            warm_iterations=w.iterations,
        )
    return row


def _warm_up(variants: list[str]) -> None:
    for v in variants:
        method, options = VARIANTS[v]
        extra = {"iterations": 20} if method in ("adam", "nfomp") else {}
        plan("crossing", method=method, seed=99, n_poses=20, **options, **extra)


def _table(rows: list[dict], scenarios: list[str], variants: list[str]) -> list[str]:
    lines = [
        "| scenario | method | success | total s | adam: first free s | cost | max nh m | max speed excess m "
        "| rounds | iterations | field s | build s | solve s | one-off map field s "
        "| warm re-solve ms (solve ms), ok |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for sc in scenarios:
        for v in variants:
            rs = [r for r in rows if r["scenario"] == sc and r["variant"] == v]
            if not rs:
                continue
            warm = [r for r in rs if "warm_total_s" in r]
            warm_s = "-"
            if warm:
                warm_s = (
                    f"{_stat([1e3 * r['warm_total_s'] for r in warm], '{:.0f}')} "
                    f"({_stat([1e3 * r['warm_solve_s'] for r in warm], '{:.0f}')}), "
                    f"{sum(r['warm_ok'] for r in warm)}/{len(warm)}"
                )
            ok = f"{sum(r['success'] for r in rs)}/{len(rs)}"
            lines.append(
                f"| {sc} | {v} | {ok} | {_stat([r['total_s'] for r in rs])} "
                f"| {_stat([r['first_free_s'] for r in rs])} | {_stat([r['cost'] for r in rs], '{:.0f}')} "
                f"| {max(r['nonholonomic'] for r in rs):.1e} | {max(r['speed_excess'] for r in rs):.1e} "
                f"| {_stat([r['rounds'] for r in rs], '{:.0f}')} "
                f"| {_stat([r['iterations'] for r in rs], '{:.0f}')} "
                f"| {_stat([r['field_s'] for r in rs])} | {_stat([r['build_s'] for r in rs])} "
                f"| {_stat([r['solve_s'] for r in rs])} | {_stat([r['map_field_s'] for r in rs])} "
                f"| {warm_s} |"
            )
    return lines


def _speedups(rows: list[dict], scenarios: list[str]) -> list[str]:
    """Per scenario: median adam total / median ipopt total, and the same seed by seed."""
    lines = []
    for sc in scenarios:
        ip = {r["seed"]: r for r in rows if r["scenario"] == sc and r["variant"] == "ipopt"}
        ad = {r["seed"]: r for r in rows if r["scenario"] == sc and r["variant"] == "adam"}
        common = sorted(set(ip) & set(ad))
        if not common:
            continue
        ratio = statistics.median(ad[s]["total_s"] for s in common) / statistics.median(
            ip[s]["total_s"] for s in common
        )
        per_seed = [ad[s]["total_s"] / ip[s]["total_s"] for s in common]
        cost = [ip[s]["cost"] / ad[s]["cost"] for s in common]
        lines.append(
            f"- {sc}: adam/ipopt total time {ratio:.1f}x "
            f"(per seed {min(per_seed):.1f}-{max(per_seed):.1f}x); "
            f"ipopt cost / adam cost {statistics.median(cost):.3f} ({min(cost):.3f}-{max(cost):.3f}); "
            f"success ipopt {sum(ip[s]['success'] for s in common)}/{len(common)}, "
            f"adam {sum(ad[s]['success'] for s in common)}/{len(common)}"
        )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 seed, crossing only")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--scenarios", default="crossing,downtown,overpass")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--json", default=None, help="also write every run as JSON here")
    ap.add_argument("--no-warm-resolve", action="store_true")
    args = ap.parse_args()
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    torch.set_num_threads(1)
    seeds = range(1 if args.quick else args.seeds)
    scenarios = ["crossing"] if args.quick else args.scenarios.split(",")
    _warm_up(variants)
    rows: list[dict] = []
    for sc in scenarios:
        scenario = load_scenario(sc)
        t0 = time.perf_counter()
        initial = initial_path(scenario, 100)
        astar_s = time.perf_counter() - t0
        for v in variants:
            for seed in seeds:
                row = run_one(scenario, initial, astar_s, v, seed, not args.no_warm_resolve)
                row["scenario"] = sc
                rows.append(row)
                print(
                    f"  {sc} {v} seed {seed}: {row['status']} free={row['collision_free']} "
                    f"{row['total_s']:.2f} s", flush=True
                )
    print()
    print("\n".join(_table(rows, scenarios, variants)))
    print()
    print("\n".join(_speedups(rows, scenarios)))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
