"""Robustness on maps nobody tuned for: random_city seeds and every traffic case, several methods.

For every (scenario, method, seed) ``dnfomp_nlp.plan()`` runs from its default initial path and the
record keeps the plan's verdict (``PlanResult.status``: "solved" means converged, collision-free by
the exact geometry with the moving cars, and in the goal region), the failure kind and the times.
Failure kinds: ``static`` / ``bounds`` / ``off_road`` (the first collision is with the static map, the
map edge, or leaves the drivable area), ``moving`` (a moving car), ``goal`` (collision-free but not
at the goal), ``solver`` (collision-free and at the goal, but the solver did not converge),
``no_path`` (no initial path), ``error`` (raised).

    python scripts/bench_robustness.py                       # random_city 0-49 + traffic, ipopt sqp_osqp adam
    python scripts/bench_robustness.py --seeds 500-509 --methods ipopt --hard
    python scripts/bench_robustness.py --resume              # skip what results/robustness/runs.jsonl has

Runs are appended to ``<out>/runs.jsonl`` as they finish; the summary table (markdown) is printed and
written to ``<out>/table.md``. One torch thread; run it on an otherwise idle machine for timings.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

from compare.options import typed_options
from dnfomp_nlp.config import resolves
from dnfomp_nlp.planning import NoPathError, make_config, one_off_seconds, plan
from dnfomp_nlp.scenarios import random_city
from dnfomp_nlp.traffic import TRAFFIC_CASES

KINDS = ("solved", "moving", "static", "bounds", "off_road", "goal", "solver", "no_path", "error")
_COLLISION_KIND = {"static": "static", "bounds": "bounds", "drivable": "off_road"}


def failure_kind(status: str, first_collision: dict | None) -> str:
    """The failure kind of a verdict (see the module docstring)."""
    if status == "solved":
        return "solved"
    if status == "collides":
        what = (first_collision or {}).get("what", "")
        return "moving" if what.startswith("moving") else _COLLISION_KIND.get(what, "static")
    if status == "goal_missed":
        return "goal"
    return "solver"


def run_one(scenario_name: str, make, method: str, seed: int, options: dict | None = None) -> dict:
    """One plan as a flat record (never raises); options: the method's settings (dotted paths)."""
    t0 = time.perf_counter()
    base = {"scenario": scenario_name, "method": method, "seed": seed}
    try:
        scenario = make()
        r = plan(scenario, method, seed=seed, **(options or {}))
    except NoPathError as err:
        return {
            **base,
            "status": "no_path",
            "kind": "no_path",
            "message": str(err),
            "total_s": time.perf_counter() - t0,
        }
    except Exception as err:  # noqa: BLE001 - a benchmark records a crash as a row
        return {
            **base,
            "status": "error",
            "kind": "error",
            "message": f"{type(err).__name__}: {err}",
            "total_s": time.perf_counter() - t0,
        }
    return {
        **base,
        "status": r.status,
        "kind": failure_kind(r.status, r.collision.first_collision),
        "solver_status": r.solver_status,
        "first_collision": r.collision.first_collision,
        "goal_misses": r.goal_misses,
        "rounds": r.rounds,
        "iterations": r.iterations,
        "initial_path_s": r.timings.get("initial_path", float("nan")),
        "one_off_s": one_off_seconds(r.timings),
        "total_s": r.timings["total"],
        "message": r.message,
    }


def _seed_range(text: str) -> list[int]:
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(v) for v in text.split(",")]


def jobs(seeds: list[int], hard: bool, traffic: bool) -> list[tuple[str, object]]:
    out = [
        (f"random_city_{s}{'_hard' if hard else ''}", (lambda s=s: random_city(s, hard=hard))) for s in seeds
    ]
    if traffic:
        out += list(TRAFFIC_CASES.items())
    return out


def table(rows: list[dict], methods: list[str]) -> str:
    lines = [
        "| set | method | solved | " + " | ".join(k for k in KINDS[1:]) + " | median total s | p95 total s |",
        "|---|---|---|" + "---|" * (len(KINDS) - 1) + "---|---|",
    ]
    for group in ("random_city", "traffic"):
        for m in methods:
            mine = [
                r
                for r in rows
                if r["method"] == m and (r["scenario"].startswith("random_city") == (group == "random_city"))
            ]
            if not mine:
                continue
            kinds = Counter(r["kind"] for r in mine)
            times = sorted(r["total_s"] for r in mine)
            p95 = times[min(len(times) - 1, round(0.95 * (len(times) - 1)))]
            lines.append(
                f"| {group} | {m} | {kinds['solved']}/{len(mine)} "
                f"({100 * kinds['solved'] / len(mine):.0f} %) | "
                + " | ".join(str(kinds[k]) for k in KINDS[1:])
                + f" | {statistics.median(times):.2f} | {p95:.2f} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0-49", help="random_city seeds: a range 0-49 or a list 1,5,9")
    p.add_argument(
        "--hard", action="store_true", help="random_city(seed, hard=True): the goal behind the start"
    )
    p.add_argument("--no-traffic", action="store_true", help="leave out the traffic cases")
    p.add_argument("--methods", default="ipopt,sqp_osqp,adam")
    p.add_argument("--out", type=Path, default=Path("results/robustness"))
    p.add_argument("--resume", action="store_true")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="PATH=VALUE",
                   help="a setting for every method whose config has it, e.g. --set field_model=factored")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    methods = [m for m in args.methods.split(",") if m]
    texts = dict(item.split("=", 1) for item in args.settings)
    # typed by each method's config tree (bad settings fail here, before any run)
    options = {}
    for m in methods:
        mine = {k: v for k, v in texts.items() if resolves(make_config(m), k)}
        options[m] = typed_options(m, mine, make_config)
    args.out.mkdir(parents=True, exist_ok=True)
    journal = args.out / "runs.jsonl"
    done = {}
    if args.resume and journal.exists():
        for line in journal.read_text().splitlines():
            r = json.loads(line)
            done[(r["scenario"], r["method"], r["seed"])] = r
    elif journal.exists():
        journal.unlink()
    rows = list(done.values())
    for name, make in jobs(_seed_range(args.seeds), args.hard, not args.no_traffic):
        for m in methods:
            if (name, m, 0) in done:
                continue
            r = run_one(name, make, m, 0, options[m])
            rows.append(r)
            with journal.open("a") as fh:
                fh.write(json.dumps(r, default=str) + "\n")
            print(f"{name} {m}: {r['status']} ({r['kind']}) {r['total_s']:.1f} s", flush=True)
    text = table(rows, methods)
    (args.out / "table.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
