"""Plan and replan times of the NLP planner, side by side with the paper's optimiser (issue 14 targets).

For each built-in scenario and seed, in one process (one torch thread):

- ``cold``: ``Planner.plan()`` with the configured field model (its timings: initial path, field
  training or the cached map field, NLP build, solve, verification); a map field trained for the
  first time on a map and the NLP's derivatives compiled to C the first time on a machine are reported
  apart as one-offs (``map_field_one_off``, ``compile_one_off``) and excluded from
  ``cold total``;
- ``adam``: ``dnfomp_nlp.plan(..., "adam")`` from the same initial path, for the speed ratio and the
  cost ratio (``trajectory_cost``, the same for every method);
- replans, each from the cold plan's state: the moving car's schedule shifted by -0.5 and +0.5 s
  (``replan(moving_obstacles=...)``), and the start advanced 1 s along the plan
  (``replan(t0=1.0)``); each replan's wall time (``timings["total"]``, verification included) and
  verdict, and its time outside IPOPT (``total - solve``: the warm start, the collision model's new
  parameters, the checks; the summary's "outside the solve" column);
- the seconds each replan spent in the factored field's Python callbacks (value, Jacobian, Hessian
  blocks: the numpy passes of both networks and the obstacle geometry), clocked by wrapping their
  ``eval_buffer`` for this benchmark only. The summary's "without the field callbacks" column is a
  replan's total without them: what IPOPT, MUMPS, CasADi's own evaluation and the work outside the
  solve cost, i.e. a lower bound on the replan time with this solver however fast the field were;
- an IPOPT iteration's cost, split by CasADi's own clocks into the NLP's function evaluations
  (objective, constraints, their derivatives; the field's callbacks among them) and IPOPT itself
  (MUMPS's factorisations and solves, the line search, the barrier updates): the summary's last
  column, milliseconds per iteration, medians over the replans.

    python scripts/bench_replan.py [--seeds 5] [--field-model factored|scenario] [--n-poses 100]
                                   [--replanners ipopt,sqp_osqp] [--out results/replan_bench.json]

``--replanners``: the NLP methods that plan and replan (default ipopt; sqp_osqp is the SQP with OSQP
on the same NLP, warm from its own previous solution); the Adam comparison runs with the first.
With the factored field nothing is trained per plan, so the seeds repeat the same plans and replans
(the medians are then over 5 timings of the same work); with ``--field-model scenario`` the seed
draws the per-plan field's training.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import field.factored_export as factored_export
from dnfomp_nlp.planner import Planner
from dnfomp_nlp.planning import MAX_POSES, MIN_POSES, one_off_seconds, plan
from dnfomp_nlp.scenario import MovingObstacle, problem_from_scenario
from dnfomp_nlp.scenarios import SCENARIOS
from formulations.problem import trajectory_cost

SHIFTS = (-0.5, 0.5)  # s, schedule shifts of the moving car
ADVANCE = 1.0  # s, the start moved along the plan


class CallbackClock:
    """Seconds spent in the factored field's callbacks since the last ``reset`` (benchmark-only: it
    wraps the callback classes' ``eval_buffer`` once, for the whole process)."""

    seconds = 0.0

    @classmethod
    def install(cls) -> None:
        for klass in (
            factored_export.FactoredFieldFunction,
            factored_export._Jac,
            factored_export._Hess,
            factored_export._WeightedHess,
        ):
            if getattr(klass.eval_buffer, "clocked", False):
                continue
            klass.eval_buffer = cls._clocked(klass.eval_buffer)

    @classmethod
    def _clocked(cls, fn):
        def eval_buffer(self, arg, res):
            t0 = time.perf_counter()
            try:
                return fn(self, arg, res)
            finally:
                cls.seconds += time.perf_counter() - t0

        eval_buffer.clocked = True
        return eval_buffer

    @classmethod
    def reset(cls) -> None:
        cls.seconds = 0.0


def shifted(obstacles, dt: float) -> tuple[MovingObstacle, ...]:
    """Every obstacle's schedule ``dt`` s later (the same path)."""
    return tuple(
        MovingObstacle(o.length, o.width, o.t + dt, o.x, o.y, o.theta, o.existence) for o in obstacles
    )


def cost(scenario, traj) -> float:
    """The plan's ``trajectory_cost`` (the same for every method)."""
    return trajectory_cost(traj.poses, problem_from_scenario(scenario, traj.n))


def p95(values) -> float:
    """The 95th percentile (nearest rank) of ``values``."""
    v = sorted(values)
    return v[min(len(v) - 1, round(0.95 * (len(v) - 1)))]


def replans_from(planner: Planner, cold, scenario):
    """The benchmark's replans, each from the cold plan's state, as they are made: yields (kind,
    PlanResult) for the car's schedule shifted by each of SHIFTS and for the start advanced by ADVANCE
    (while one is looked at, ``planner`` holds the state that replan left); each result's
    ``timings["field_callbacks"]`` is the seconds its field callbacks took (0 unless
    :meth:`CallbackClock.install` was called)."""
    state = planner._state
    for kind, kwargs in [
        *(("shift", {"moving_obstacles": shifted(scenario.moving_obstacles, d)}) for d in SHIFTS),
        ("advance", {"t0": ADVANCE}),
    ]:
        planner.t0, planner.last, planner._state, planner.scenario = 0.0, cold, state, scenario
        CallbackClock.reset()
        result = planner.replan(**kwargs)
        result.timings["field_callbacks"] = CallbackClock.seconds
        yield kind, result


def run(
    name: str,
    seed: int,
    field_model: str,
    method: str = "ipopt",
    with_adam: bool = True,
    n_poses: int = 100,
) -> dict:
    scenario = SCENARIOS[name]()
    planner = Planner(scenario, method, seed=seed, n_poses=n_poses, field_model=field_model)
    cold = planner.plan()
    row = {
        "scenario": name,
        "seed": seed,
        "method": method,
        "field_model": field_model,
        "n_poses": n_poses,
        "cold_status": cold.status,
        "cold_total_s": cold.timings["total"] - one_off_seconds(cold.timings),
        "map_field_one_off_s": cold.timings.get("map_field_one_off", 0.0),
        "compile_one_off_s": cold.timings.get("compile_one_off", 0.0),
        "cold_timings": cold.timings,
        "cold_cost": cost(scenario, cold.trajectory),
    }
    if with_adam:
        adam = plan(scenario, "adam", seed=seed, n_poses=n_poses, initial=cold.initial)
        row.update(
            adam_status=adam.status,
            adam_total_s=adam.timings["total"],
            adam_cost=cost(scenario, adam.trajectory),
        )
    replans = [
        {
            "kind": kind,
            "status": r.status,
            "total_s": r.timings["total"],
            "iterations": r.iterations,
            "rounds": r.rounds,
            "timings": r.timings,
            # the solve's seconds in the NLP's function evaluations, by CasADi's clocks, over its rounds
            "evaluation_s": sum(rec["evaluation_s"] for rec in r.extra["rounds"]),
        }
        for kind, r in replans_from(planner, cold, scenario)
    ]
    row["replans"] = replans
    return row


def _summary(rows: list[dict]) -> str:
    lines = [
        "| scenario | replanner | cold solved | cold total s (median) | one-off s (map field, compile) "
        "| adam solved | adam s | adam / cold time | cold / adam cost | replans verified | replan ms median "
        "| replan ms p95 | replan ms outside the solve (median) | replan ms without the field callbacks "
        "(median, p95) | replan ms an iteration: evaluations, IPOPT and its interface (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, method in dict.fromkeys((r["scenario"], r.get("method", "ipopt")) for r in rows):
        mine = [r for r in rows if r["scenario"] == name and r.get("method", "ipopt") == method]
        reps = [p for r in mine for p in r["replans"]]
        ms = [1e3 * p["total_s"] for p in reps]
        # everything but IPOPT: the warm start, the collision model's new parameters, the checks
        outside = [1e3 * (p["total_s"] - p["timings"]["solve"]) for p in reps]
        # a lower bound for this solver: everything but the field's own numerics
        floor = [1e3 * (p["total_s"] - p["timings"].get("field_callbacks", 0.0)) for p in reps]
        # an iteration's cost: the NLP's function evaluations (the field's callbacks among them), and
        # IPOPT itself (MUMPS, the line search, the barrier updates)
        per_eval = [1e3 * p["evaluation_s"] / max(p["iterations"], 1) for p in reps]
        per_own = [1e3 * (p["timings"]["solve"] - p["evaluation_s"]) / max(p["iterations"], 1) for p in reps]
        cold = [r["cold_total_s"] for r in mine]
        n = len(mine)
        cold_ok = sum(r["cold_status"] == "solved" for r in mine)
        one_off = max(r["map_field_one_off_s"] + r.get("compile_one_off_s", 0.0) for r in mine)
        rep_ok = sum(p["status"] == "solved" for p in reps)
        adam = "| - | - | - | - "
        if all("adam_total_s" in r for r in mine):
            ratios = [r["adam_total_s"] / r["cold_total_s"] for r in mine]
            costs = [r["cold_cost"] / r["adam_cost"] for r in mine]
            adam_ok = sum(r["adam_status"] == "solved" for r in mine)
            adam_s = statistics.median(r["adam_total_s"] for r in mine)
            adam = (
                f"| {adam_ok}/{n} | {adam_s:.2f} | {statistics.median(ratios):.1f}x | "
                f"{statistics.median(costs):.3f} "
            )
        lines.append(
            f"| {name} | {method} | {cold_ok}/{n} | {statistics.median(cold):.2f} | {one_off:.0f} {adam}| "
            f"{rep_ok}/{len(reps)} | {statistics.median(ms):.0f} | {p95(ms):.0f} | "
            f"{statistics.median(outside):.1f} | {statistics.median(floor):.0f}, {p95(floor):.0f} | "
            f"{statistics.median(per_eval):.1f}, {statistics.median(per_own):.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--field-model", default="factored", choices=("factored", "scenario"))
    p.add_argument("--n-poses", type=int, default=100, help="poses of every plan (the paper: 100)")
    p.add_argument("--replanners", default="ipopt", help="NLP methods, comma-separated (ipopt, sqp_osqp)")
    p.add_argument("--out", type=Path, default=Path("results/replan_bench.json"))
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    CallbackClock.install()
    methods = args.replanners.split(",")
    bad = [m for m in methods if m not in ("ipopt", "sqp_osqp")]
    if bad:
        p.error(f"--replanners: unknown {bad}; choose from ipopt, sqp_osqp")
    if not MIN_POSES <= args.n_poses <= MAX_POSES:
        p.error(f"--n-poses must be in [{MIN_POSES}, {MAX_POSES}], got {args.n_poses}")
    rows = []
    for name in args.scenarios.split(","):
        for seed in range(args.seeds):
            for method in methods:
                rows.append(run(name, seed, args.field_model, method, method == methods[0], args.n_poses))
                r = rows[-1]
                keys = ("scenario", "seed", "method", "cold_status", "cold_total_s", "adam_total_s")
                reps = [(q["kind"], q["status"], round(1e3 * q["total_s"])) for q in r["replans"]]
                print(json.dumps({k: r.get(k) for k in keys} | {"replans": reps}), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=1, default=float))
    print(_summary(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
