"""Which simulated car for the closed loop: tracking error of each car model on the same plans.

    python scripts/bench_replan_loop.py                     # crossing, downtown, overpass, seed 0
    python scripts/bench_replan_loop.py --scenarios downtown --seeds 0,1

Per scenario and seed, one IPOPT plan without and one with the CommonRoad car's steering-rate limit
(0.4 rad/s, the ego's ``max_steering_rate``), each driven unchanged from its start by the kinematic
bicycle of ``compare.sim`` (steering rate 0.7 rad/s, an assumption) and by the CommonRoad single-track
model with tyre slip (``compare.vehicle.SingleTrackCar``), the same driver for both. Prints the
maximum and mean following error (m, driven vs planned centre at the same time), the largest slip
angle (rad) and the plan's peak lateral acceleration v^2 kappa (m/s^2).
"""

from __future__ import annotations

import argparse
import dataclasses
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import dnfomp_nlp  # noqa: E402
from compare.run import parse_seeds  # noqa: E402
from compare.vehicle import KinematicCar, SingleTrackCar, drive_plan_stepwise, following_errors  # noqa: E402
from dnfomp_nlp.scenarios import SCENARIOS  # noqa: E402


def peak_lateral(plan) -> float:
    """Largest v^2 * curvature along the plan (m/s^2), from its segment headings and speeds."""
    ds = np.hypot(np.diff(plan.x), np.diff(plan.y))
    heading = np.unwrap(np.arctan2(np.diff(plan.y), np.diff(plan.x)))
    kappa = np.abs(np.diff(heading)) / np.maximum(0.5 * (ds[:-1] + ds[1:]), 1e-6)
    v = 0.5 * (plan.speeds[:-1] + plan.speeds[1:])
    return float(np.max(v * v * kappa)) if kappa.size else 0.0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", default="crossing,downtown,overpass")
    p.add_argument("--seeds", default="1", help="a count or a comma list (default 1: seed 0)")
    args = p.parse_args()
    import field

    field.set_torch_threads(1)
    rate = float(SingleTrackCar().act.max_steer_rate)
    print("| scenario | seed | plan | car | max error m | mean error m | max slip rad | "
          "plan peak v^2 kappa m/s^2 |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.scenarios.split(","):
        base = SCENARIOS[name]()
        limited = dataclasses.replace(base, ego=dataclasses.replace(base.ego, max_steering_rate=rate))
        for seed in parse_seeds(args.seeds):
            for label, scenario in (("free steering rate", base), (f"steering rate {rate} rad/s", limited)):
                plan = dnfomp_nlp.plan(scenario, "ipopt", seed=seed).trajectory
                for car in (KinematicCar(), SingleTrackCar()):
                    log = drive_plan_stepwise(plan, car)
                    err = following_errors(log, plan)
                    print(f"| {name} | {seed} | {label} | {car.name} | {err.max():.2f} | {err.mean():.3f} | "
                          f"{np.max(np.abs(log.slip)):.3f} | {peak_lateral(plan):.1f} |", flush=True)


if __name__ == "__main__":
    main()
