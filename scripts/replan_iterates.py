"""When does a warm replan's IPOPT iterate first become a plan one could drive (issue 14)?

For each built-in scenario (seed 0), the replans of ``bench_replan.py`` (the moving car's schedule
shifted by -0.5 and +0.5 s, the start advanced 1 s), each from the same cold plan. Every IPOPT
iterate of a replan's last round is checked like a plan: its constraints and variable bounds within
``--tol`` (``Nlp.violation``), exact geometry on the scenario's clock (moving cars included) and the
goal region. Printed per replan: its iterations and wall time, the first verified iterate (index,
seconds into the solve, its ``trajectory_cost`` over the final plan's) and how many iterates were
verified. A replan stopped at a time budget could return nothing earlier than that first verified
iterate, so this is what such a stop would buy.

    python scripts/replan_iterates.py [--scenarios downtown,crossing,overpass] [--tol 1e-6]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_replan import ADVANCE, SHIFTS, replans_from  # noqa: E402

from dnfomp_nlp.geometry import check_trajectory  # noqa: E402
from dnfomp_nlp.planner import Planner  # noqa: E402
from dnfomp_nlp.planners_nlp import times_ok  # noqa: E402
from dnfomp_nlp.planning import goal_misses  # noqa: E402
from dnfomp_nlp.scenarios import SCENARIOS  # noqa: E402
from dnfomp_nlp.trajectory import Trajectory  # noqa: E402
from formulations import ipopt  # noqa: E402
from formulations.problem import trajectory_cost  # noqa: E402


def verified(scenario, nlp, z: np.ndarray, t0: float, tol: float) -> tuple[bool, float]:
    """(is the iterate z a plan: constraints within tol, collision-free, at the goal; its cost)."""
    poses = np.array(nlp.unpack(z))
    if not times_ok(poses):
        return False, float("nan")
    poses[:, 3] += t0
    traj = Trajectory.from_poses(poses)
    ok = (
        nlp.violation(z) <= tol
        and check_trajectory(scenario, traj).collision_free
        and not goal_misses(scenario, traj)
    )
    return ok, trajectory_cost(poses, nlp.problem)


def report(name: str, tol: float) -> list[str]:
    planner = Planner(name, seed=0)
    cold = planner.plan()
    lines = []
    scenario = planner.scenario
    labels = [f"car {d:+.1f} s" for d in SHIFTS] + [f"start +{ADVANCE:g} s"]
    for label, (_, result) in zip(labels, replans_from(planner, cold, scenario), strict=True):
        # the planner now holds this replan's state (its scenario: the replan's prediction)
        state = planner._state
        times, points = ipopt.recorded_iterates(state.nlp, state.config.solver, warm=True)
        t0 = float(result.extra["t0"])
        final = trajectory_cost(result.trajectory.poses, state.problem)
        checks = [verified(planner.scenario, state.nlp, z, t0, tol) for z in points]
        first = next((i for i, (ok, _) in enumerate(checks) if ok), None)
        head = (
            f"{name:9s} {label:11s} {result.status:9s} {result.iterations:3d} iterations "
            f"{1e3 * result.timings['total']:5.0f} ms (rounds {result.rounds})"
        )
        if first is None:
            lines.append(f"{head}: no verified iterate in the last round")
        else:
            lines.append(
                f"{head}: first verified iterate {first} of {len(points) - 1} at "
                f"{1e3 * times[first]:.0f} ms into the solve, cost {checks[first][1] / final:.4f} of "
                f"the final; {sum(ok for ok, _ in checks)}/{len(points)} iterates verified"
            )
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--tol", type=float, default=1e-6, help="constraint violation of a usable iterate")
    args = p.parse_args(argv)
    names = args.scenarios.split(",")
    bad = [n for n in names if n not in SCENARIOS]
    if bad:
        p.error(f"--scenarios: unknown {bad}; choose from {sorted(SCENARIOS)}")
    if not args.tol > 0:
        p.error(f"--tol must be positive, got {args.tol}")
    import torch

    torch.set_num_threads(1)
    for name in names:
        print("\n".join(report(name, args.tol)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
