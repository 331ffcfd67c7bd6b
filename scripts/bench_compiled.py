"""What the compiled code buys: cold plans and replans with and without it, side by side in one process.

Variants, interleaved in every repeat (same process, same load):

- ``compiled``: the pair encoding and the map field's B-spline grid as compiled kernels, and the NLP's
  analytic Lagrangian Hessian compiled to C (``factored.compile_derivatives`` on);
- ``kernels``: the defaults: the compiled kernels, the Hessian in CasADi's SX machine;
- ``none``: nothing compiled (``$DNFOMP_NLP_COMPILE=0``; numpy jets and the SX machine, the previous
  release's numerics).

Each variant first plans once unmeasured (its NLP is built and cached, its code compiled or loaded),
then per repeat: a cold plan (``Planner.plan()``, one-offs excluded) and the three replans of
``bench_replan.py`` from it (car schedule -0.5 / +0.5 s, start advanced 1 s). The plans must be the
same in every variant (the compiled code computes the same numbers): the script reports the largest
difference in cost.

    python scripts/bench_compiled.py [--repeats 3] [--scenarios crossing,downtown,overpass]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_replan import cost, p95, replans_from  # noqa: E402

from dnfomp_nlp.planner import Planner  # noqa: E402
from dnfomp_nlp.planning import one_off_seconds  # noqa: E402
from dnfomp_nlp.scenarios import SCENARIOS  # noqa: E402
from field.compiled import COMPILE_ENV  # noqa: E402

#: name -> (compiled kernels allowed, NLP Hessian compiled)
VARIANTS = {"compiled": (True, True), "kernels": (True, False), "none": (False, False)}


def _planner(scenario, seed: int, variant: str) -> Planner:
    kernels, hessian = VARIANTS[variant]
    os.environ[COMPILE_ENV] = "1" if kernels else "0"
    return Planner(scenario, "ipopt", seed=seed, **{"factored.compile_derivatives": hessian})


def run_variant(scenario, variant: str) -> dict:
    """One cold plan and its three replans in ``variant``; wall times in s, iterations, verdicts."""
    planner = _planner(scenario, 0, variant)
    cold = planner.plan()
    row = {
        "cold_s": cold.timings["total"] - one_off_seconds(cold.timings),
        "cold_iterations": cold.iterations,
        "cold_status": cold.status,
        "cost": cost(scenario, cold.trajectory),
        "replans": [
            {"s": r.timings["total"], "iterations": r.iterations, "status": r.status}
            for _, r in replans_from(planner, cold, scenario)
        ],
    }
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    args = p.parse_args(argv)
    names = args.scenarios.split(",")
    bad = [n for n in names if n not in SCENARIOS]
    if bad or args.repeats < 1:
        p.error(f"--scenarios: unknown {bad}" if bad else "--repeats must be at least 1")
    import torch

    torch.set_num_threads(1)
    before = os.environ.get(COMPILE_ENV)
    rows: dict[tuple[str, str], list[dict]] = {}
    try:
        for name in names:
            scenario = SCENARIOS[name]()
            for variant in VARIANTS:  # builds, compiles or loads, outside the measurement
                run_variant(scenario, variant)
            for _ in range(args.repeats):
                for variant in VARIANTS:
                    rows.setdefault((name, variant), []).append(run_variant(scenario, variant))
                    r = rows[(name, variant)][-1]
                    replans = [round(1e3 * q["s"]) for q in r["replans"]]
                    print(name, variant, f"cold {r['cold_s']:.3f} s, replans ms {replans}", flush=True)
    finally:
        if before is None:
            os.environ.pop(COMPILE_ENV, None)
        else:
            os.environ[COMPILE_ENV] = before
    print("| scenario | variant | cold s (median) | cold iterations | replan ms median | replan ms p95 "
          "| replan iterations (sum) | verdicts (cold, replans) | max cost difference to `none` |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in names:
        ref = statistics.median(r["cost"] for r in rows[(name, "none")])
        for variant in VARIANTS:
            mine = rows[(name, variant)]
            reps = [q for r in mine for q in r["replans"]]
            ms = [1e3 * q["s"] for q in reps]
            cold_ok = sum(r["cold_status"] == "solved" for r in mine)
            solved = (cold_ok, sum(q["status"] == "solved" for q in reps))
            diff = max(abs(r["cost"] - ref) / ref for r in mine)
            print(f"| {name} | {variant} | {statistics.median(r['cold_s'] for r in mine):.3f} | "
                  f"{mine[0]['cold_iterations']} | {statistics.median(ms):.0f} | {p95(ms):.0f} | "
                  f"{sum(q['iterations'] for q in reps) // len(mine)} | {solved[0]}/{len(mine)}, "
                  f"{solved[1]}/{len(reps)} | {diff:.1e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
