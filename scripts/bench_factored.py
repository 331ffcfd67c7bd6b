"""IPOPT with the factored collision model against the per-plan scenario field, side by side in one process.

For each scenario (the built-ins and ``dnfomp_nlp.traffic.TRAFFIC_CASES``) and collision model:

- ``cold``: ``Planner(scenario, "ipopt", seed, field_model=...).plan()``: the verdict
  (``status == "solved"``), the rounds and the IPOPT iterations of each, the total time without a
  first-time map-field training (reported apart, ``map_field_one_off``); ``again``: a second planner's
  first plan of the same scenario in this process (the factored model reuses its cached NLP);
- replans, each from the cold plan's state: the start advanced 1 s along the plan
  (``replan(t0=1.0)``) and every moving obstacle's schedule shifted by each of ``--shifts`` s
  (``replan(moving_obstacles=...)``): verdict, iterations, rounds, ``timings["total"]``.

Options of one model only: ``--factored KEY=VALUE`` / ``--scenario KEY=VALUE`` (a dotted config path of
the ipopt method, the value read as JSON where it parses, e.g. ``--factored weights.softplus_beta=2``
``--factored factored.pair_path='"/tmp/pair.pt"'``); ``--label`` names the factored variant in the table.

    python scripts/bench_factored.py [--scenarios crossing,downtown,...] [--models factored,scenario]
        [--seed 0] [--shifts 0.5] [--factored KEY=VALUE ...] [--out results/bench_factored.json]

Times are wall seconds of this process (one torch thread): on a loaded machine compare the two models'
columns of one run, not runs of different times.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # must precede the numpy / torch imports

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from dnfomp_nlp.planner import Planner  # noqa: E402
from dnfomp_nlp.planning import one_off_seconds  # noqa: E402
from dnfomp_nlp.scenario import MovingObstacle, problem_from_scenario  # noqa: E402
from dnfomp_nlp.scenarios import SCENARIOS  # noqa: E402
from dnfomp_nlp.traffic import TRAFFIC_CASES  # noqa: E402
from formulations.problem import trajectory_cost  # noqa: E402

ALL_CASES = {**SCENARIOS, **TRAFFIC_CASES}
ADVANCE = 1.0  # s, the start moved along the plan


def shifted(obstacles, dt: float) -> tuple[MovingObstacle, ...]:
    """Every obstacle's schedule ``dt`` s later (the same path, the existence interval shifted too)."""
    return tuple(
        MovingObstacle(o.length, o.width, o.t + dt, o.x, o.y, o.theta, tuple(e + dt for e in o.existence))
        for o in obstacles
    )


def _value(raw: str):
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def parse_options(pairs: list[str]) -> dict:
    """``["a.b=1", ...]`` -> ``{"a.b": 1}`` (values JSON where they parse, else strings)."""
    out = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"options are KEY=VALUE, got {pair!r}")
        out[key] = _value(raw)
    return out


def _rounds(result) -> list[dict]:
    return [
        {"status": r["status"], "iterations": r["iterations"], "collision_free": r["collision_free"]}
        for r in result.extra.get("rounds", [])
    ]


def _record(result, scenario=None) -> dict:
    """The row of one plan; with ``scenario``, also its ``trajectory_cost`` (the cold plan's problem)."""
    cost = float("nan")
    if scenario is not None:
        traj = result.trajectory
        cost = trajectory_cost(traj.poses, problem_from_scenario(scenario, traj.n))
    return {
        "status": result.status,
        "cost": cost,
        "collision_free": result.collision_free,
        "iterations": result.iterations,
        "rounds": _rounds(result),
        "total_s": result.timings["total"] - one_off_seconds(result.timings),
        "timings": result.timings,
    }


def run(name: str, model: str, seed: int, options: dict, shifts: tuple[float, ...]) -> dict:
    scenario = ALL_CASES[name]()
    planner = Planner(scenario, "ipopt", seed=seed, field_model=model, **options)
    cold = planner.plan()
    row = {"scenario": name, "model": model, "seed": seed, "cold": _record(cold, scenario)}
    row["map_field_one_off_s"] = one_off_seconds(cold.timings)  # with a first-time C compile
    # the same plan again in this process: cached map field and (factored) cached NLP and solver
    again = Planner(scenario, "ipopt", seed=seed, field_model=model, **options).plan()
    row["again"] = _record(again, scenario)
    state = planner._state
    replans = []
    cases = [("advance", {"t0": ADVANCE})]
    if scenario.moving_obstacles:
        moved = scenario.moving_obstacles
        cases += [(f"shift{d:+g}", {"moving_obstacles": shifted(moved, d)}) for d in shifts]
    for kind, kwargs in cases:
        planner.t0, planner.last, planner._state, planner.scenario = 0.0, cold, state, scenario
        try:
            rec = _record(planner.replan(**kwargs))
        except ValueError as err:  # e.g. nothing left to replan
            rec = {"status": f"error: {err}", "collision_free": False, "iterations": 0, "rounds": [],
                   "total_s": float("nan"), "timings": {}}
        replans.append({"kind": kind, **rec})
    row["replans"] = replans
    return row


def _median(values) -> float:
    values = [v for v in values if v == v]
    return statistics.median(values) if values else float("nan")


def _per_iteration_ms(record: dict) -> float:
    """Solve wall ms per IPOPT iteration of a plan or replan (NaN without iterations)."""
    solve, its = record.get("timings", {}).get("solve", float("nan")), record.get("iterations", 0)
    return 1e3 * solve / its if its else float("nan")


def summary(rows: list[dict]) -> str:
    """A markdown table: per scenario and model, the cold verdict, round iterations, time, and replans."""
    lines = [
        "| scenario | model | cold | rounds: iterations | cold s | again s | cost | replans solved | "
        "replan iterations | replan ms |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        c = r["cold"]
        its = "+".join(str(x["iterations"]) for x in c["rounds"])
        reps = r["replans"]
        ok = sum(p["status"] == "solved" for p in reps)
        rep_its = ", ".join(str(p["iterations"]) for p in reps)
        rep_ms = ", ".join(f"{1e3 * p['total_s']:.0f}" for p in reps)
        lines.append(
            f"| {r['scenario']} | {r['label']} | {c['status']} | {its} | {c['total_s']:.2f} | "
            f"{r['again']['total_s']:.2f} | {c['cost']:.1f} | {ok}/{len(reps)} | {rep_its} | {rep_ms} |"
        )
    lines.append("")
    lines.append("| model | cold solved | cold iterations median | cold s median | again s median | "
                 "replans solved | replans collision-free | replan iterations median | replan ms median | "
                 "replan ms max | solve ms per iteration median |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for label in dict.fromkeys(r["label"] for r in rows):
        mine = [r for r in rows if r["label"] == label]
        reps = [p for r in mine for p in r["replans"]]
        ms = [1e3 * p["total_s"] for p in reps]
        lines.append(
            f"| {label} | {sum(r['cold']['status'] == 'solved' for r in mine)}/{len(mine)} | "
            f"{_median(r['cold']['iterations'] for r in mine):.0f} | "
            f"{_median(r['cold']['total_s'] for r in mine):.2f} | "
            f"{_median(r['again']['total_s'] for r in mine):.2f} | "
            f"{sum(p['status'] == 'solved' for p in reps)}/{len(reps)} | "
            f"{sum(bool(p['collision_free']) for p in reps)}/{len(reps)} | "
            f"{_median(p['iterations'] for p in reps):.0f} | {_median(ms):.0f} | "
            f"{max((m for m in ms if m == m), default=float('nan')):.0f} | "
            f"{_median(_per_iteration_ms(p) for p in [r['cold'] for r in mine] + reps):.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default=",".join(ALL_CASES))
    ap.add_argument("--models", default="factored,scenario")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shifts", default="0.5", help="schedule shifts (s), comma-separated; '' for none")
    ap.add_argument("--factored", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--scenario", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--label", default="", help="the factored variant's name in the table")
    ap.add_argument("--out", type=Path, default=None, help="write the rows as JSON")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    names = [n for n in args.scenarios.split(",") if n]
    unknown = [n for n in names if n not in ALL_CASES]
    if unknown:
        raise SystemExit(f"unknown scenarios {unknown}; known: {sorted(ALL_CASES)}")
    shifts = tuple(float(s) for s in args.shifts.split(",") if s)
    options = {"factored": parse_options(args.factored), "scenario": parse_options(args.scenario)}
    rows = []
    t_start = time.perf_counter()
    for name in names:
        for model in args.models.split(","):
            row = run(name, model, args.seed, options[model], shifts)
            row["label"] = (args.label or "factored") if model == "factored" else model
            row["options"] = options[model]
            rows.append(row)
            c = row["cold"]
            print(
                json.dumps(
                    {"scenario": name, "model": row["label"], "cold": c["status"],
                     "cost": round(c["cost"], 2),
                     "iterations": [x["iterations"] for x in c["rounds"]], "cold_s": round(c["total_s"], 3),
                     "one_off_s": round(row["map_field_one_off_s"], 1),
                     "replans": [(p["kind"], p["status"], p["iterations"], round(1e3 * p["total_s"]))
                                 for p in row["replans"]]}
                ),
                flush=True,
            )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=1, default=float))
    print(summary(rows))
    print(f"{time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
