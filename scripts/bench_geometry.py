"""Throughput of the collision ground truth: poses/s of collision_mask on each built-in scenario.

Poses are a mix of uniform ones over the map and ones near the roads and the moving car (the
ones the field trainer asks about). Prints the median over several runs on one core.

    python scripts/bench_geometry.py [--poses 20000] [--runs 7]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from dnfomp_nlp.astar import astar_trajectory
from dnfomp_nlp.geometry import collision_mask, label_function
from dnfomp_nlp.scenarios import SCENARIOS


def _poses(sc, k: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = sc.bounds
    init = astar_trajectory(sc)
    n_uni, n_route = k // 4, k - k // 4
    uni = np.column_stack(
        [
            rng.uniform(xmin, xmax, n_uni),
            rng.uniform(ymin, ymax, n_uni),
            rng.uniform(-math.pi, math.pi, n_uni),
            rng.uniform(0, init.duration, n_uni),
        ]
    )
    base = init.at(rng.uniform(0, init.duration, n_route))
    route = base + np.column_stack(
        [
            rng.normal(0, 1.5, n_route),
            rng.normal(0, 1.5, n_route),
            rng.normal(0, 0.3, n_route),
            np.zeros(n_route),
        ]
    )
    return np.concatenate([uni, route])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=20000)
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args()
    for name in SCENARIOS:
        sc = SCENARIOS[name]()
        t0 = time.perf_counter()
        label_function(sc)  # builds the cached distance grid
        build = time.perf_counter() - t0
        p = _poses(sc, args.poses)
        rates = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            hits = collision_mask(sc, p)
            rates.append(args.poses / (time.perf_counter() - t0))
        print(
            f"{name:10s} {np.median(rates):12,.0f} poses/s  (grid build {build:.3f} s, "
            f"{hits.mean():.0%} colliding)"
        )


if __name__ == "__main__":
    main()
