"""Why the NLP's default velocity semantics is a speed limit: the paper's equality measured.

For each built-in scenario and seed, ``ipopt`` runs twice from the same initial path: with
``nlp.velocity="equality"`` (the paper's delta_vel = 0, the speed pinned to v_e) and with the default
``"max_speed"`` (|dp| <= v_e dt). Reported per plan: the verdict, how many of its IPOPT solves
converged, and for the max-speed plan how long it waits for the moving car (its arrival time minus
its path length / v_e) and the detour a car pinned to v_e would need to wait that long (v_e x wait).

    python scripts/velocity_equality.py [--seeds 5] [--out results/velocity_equality.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from dnfomp_nlp.planning import initial_path, plan
from dnfomp_nlp.scenarios import SCENARIOS


def _one(scenario, seed: int, initial, velocity: str) -> dict:
    r = plan(scenario, "ipopt", seed=seed, initial=initial, **{"nlp.velocity": velocity})
    rounds = r.extra.get("rounds", [])
    v = scenario.ego.desired_speed
    wait = r.trajectory.duration - r.trajectory.length / v
    return {
        "velocity": velocity,
        "status": r.status,
        "solves": len(rounds),
        "solves_converged": sum(row["status"] in ("solved", "acceptable") for row in rounds),
        "rounds_collision_free": sum(bool(row["collision_free"]) for row in rounds),
        "wait_s": wait,
        "detour_m": v * wait,
        "total_s": r.timings["total"],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--out", type=Path, default=Path("results/velocity_equality.json"))
    args = p.parse_args(argv)
    rows = []
    for name, make in SCENARIOS.items():
        scenario = make()
        initial = initial_path(scenario, 100)
        for seed in range(args.seeds):
            for velocity in ("equality", "max_speed"):
                row = {"scenario": name, "seed": seed, **_one(scenario, seed, initial, velocity)}
                rows.append(row)
                print(json.dumps(row), flush=True)
    print("\n| scenario | equality: solved | equality: IPOPT solves converged | max_speed: solved | "
          "max_speed wait s (median, range) | detour at v_e m (median, range) |")
    print("|---|---|---|---|---|---|")
    for name in SCENARIOS:
        eq = [r for r in rows if r["scenario"] == name and r["velocity"] == "equality"]
        ms = [r for r in rows if r["scenario"] == name and r["velocity"] == "max_speed"]
        waits, detours = [r["wait_s"] for r in ms], [r["detour_m"] for r in ms]
        print(f"| {name} | {sum(r['status'] == 'solved' for r in eq)}/{len(eq)} | "
              f"{sum(r['solves_converged'] for r in eq)}/{sum(r['solves'] for r in eq)} | "
              f"{sum(r['status'] == 'solved' for r in ms)}/{len(ms)} | "
              f"{statistics.median(waits):.1f} ({min(waits):.1f}-{max(waits):.1f}) | "
              f"{statistics.median(detours):.0f} ({min(detours):.0f}-{max(detours):.0f}) |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
