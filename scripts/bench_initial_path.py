"""Timings and success of the heading-aware initial path (``dnfomp_nlp.initial_path``) on maps.

    python scripts/bench_initial_path.py          # built-ins, traffic cases, random_city 0-49 (+ hard)
    python scripts/bench_initial_path.py --sets default500,hard500  # maps nobody tuned for (500-549)
    python scripts/bench_initial_path.py --sets default --seeds 0-9 --repeat 5 --json out.json
    python scripts/bench_initial_path.py --sets commonroad --commonroad-dir DIR   # CommonRoad .xml files

Single process, single thread. Per map: ``cold`` is the first call on a new Scenario object (a copy
through ``to_dict`` / ``from_dict``; it builds the static distance grid, which the plan's
verification would build anyway, unless the geometry caches grids by map content), ``warm`` the
median of ``--repeat`` further calls. Verdicts per path: statically collision-free
(``geometry.check_trajectory(include_moving=False)``), curvature within ``ego.max_curvature`` (the
NLP's chord condition on consecutive poses, and the spline estimate of ``metrics.path_metrics``
reported beside it), forward only, the first / last pose exactly the start / goal, and the path's
direction within its first / last 20 m against the start / goal heading (``heading_disagreement``).
The grid A* (``astar_trajectory``) runs beside it for the same numbers. Scenario generation is not
timed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from dnfomp_nlp.astar import astar_trajectory  # noqa: E402
from dnfomp_nlp.geometry import check_trajectory  # noqa: E402
from dnfomp_nlp.initial_path import initial_trajectory  # noqa: E402
from dnfomp_nlp.metrics import path_metrics  # noqa: E402
from dnfomp_nlp.scenario import Scenario  # noqa: E402
from dnfomp_nlp.scenarios import SCENARIOS, heading_disagreement, random_city  # noqa: E402
from dnfomp_nlp.traffic import TRAFFIC_CASES  # noqa: E402
from formulations import terms  # noqa: E402
from formulations.ops import NUMPY  # noqa: E402

SETS = ("builtin", "traffic", "default", "hard", "default500", "hard500", "commonroad")
DEFAULT_COMMONROAD = Path("/work/shared/scenarios/commonroad")
TURN_BACK = math.radians(120.0)  # a start / goal disagreement above this is a turn back (a U-turn)


def parse_seeds(text: str) -> list[int]:
    """``"0-49"`` or ``"0,3,7"`` -> seeds."""
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(v) for v in text.split(",")]


def scenarios_for(name: str, seeds: list[int], commonroad_dir: Path = DEFAULT_COMMONROAD):
    if name == "commonroad":
        from dnfomp_nlp.commonroad import load_commonroad

        files = sorted(commonroad_dir.glob("*.xml"))
        if not files:
            raise SystemExit(f"no CommonRoad .xml files in {commonroad_dir} (--commonroad-dir)")
        return [load_commonroad(f) for f in files]
    if name == "builtin":
        return [SCENARIOS[k]() for k in sorted(SCENARIOS)]
    if name == "traffic":
        return [TRAFFIC_CASES[k]() for k in sorted(TRAFFIC_CASES)]
    offset = 500 if name.endswith("500") else 0
    hard = name.startswith("hard")
    return [random_city(s + offset, hard=hard) for s in seeds]


def verdicts(scenario, traj) -> dict:
    """Static collision, curvature, direction and end-pose verdicts of one path."""
    x, y, th = traj.x, traj.y, traj.theta
    kmax = scenario.ego.max_curvature
    chord_ok = bool(np.min(terms.curvature_margin(NUMPY, x, y, th, kmax)) >= -1e-9)
    forward = bool(np.min(terms.forward_progress(NUMPY, x, y, th)) >= -1e-9)
    st, gl = scenario.start, scenario.goal
    ends = (np.allclose([x[0], y[0]], [st.x, st.y], atol=1e-9)
            and np.allclose([x[-1], y[-1]], [gl.x, gl.y], atol=1e-9)
            and abs(math.remainder(th[0] - st.theta, 2 * math.pi)) < 1e-9
            and abs(math.remainder(th[-1] - gl.theta, 2 * math.pi)) < 1e-9)
    d_start, d_goal = heading_disagreement(traj, st.theta, gl.theta)
    rep = check_trajectory(scenario, traj, include_moving=False)
    return {
        "static_free": bool(rep.collision_free),
        "curvature_ok": chord_ok,
        "spline_curvature": path_metrics(traj)["max_curvature"],
        "forward": forward,
        "ends_exact": bool(ends),
        "start_disagree_deg": math.degrees(d_start),
        "goal_disagree_deg": math.degrees(d_goal),
        "slip_max": float(np.max(np.abs(terms.nonholonomic_residual(NUMPY, x, y, th)))),
        "length": traj.length,
    }


def run_one(scenario, repeat: int, n_poses: int) -> dict:
    rec = {"scenario": scenario.name}
    for method, fn in (("initial", initial_trajectory), ("astar", astar_trajectory)):
        # a new Scenario object per method: its static distance grid is built inside the cold call
        fresh = Scenario.from_dict(scenario.to_dict())
        try:
            t0 = time.perf_counter()
            traj = fn(fresh, n_poses=n_poses)
            cold = time.perf_counter() - t0
            warm = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                fn(fresh, n_poses=n_poses)
                warm.append(time.perf_counter() - t0)
        except ValueError as err:
            rec[method] = {"ok": False, "error": str(err)}
            continue
        v = verdicts(scenario, traj)
        turn_back = max(v["start_disagree_deg"], v["goal_disagree_deg"]) > math.degrees(TURN_BACK)
        v.update(cold_s=cold, warm_s=statistics.median(warm) if warm else cold, turn_back=turn_back)
        good = v["static_free"] and v["curvature_ok"] and v["forward"] and v["ends_exact"]
        v["ok"] = bool(good)
        rec[method] = v
    return rec


def summary(records: list[dict], method: str) -> dict:
    rows = [r[method] for r in records]
    ok = [r for r in rows if r.get("ok")]
    times = sorted(r["warm_s"] for r in ok)
    colds = sorted(r["cold_s"] for r in ok)

    def pct(v, q):
        return float(np.percentile(v, q)) if v else float("nan")

    return {
        "n": len(rows),
        "ok": len(ok),
        "errors": sum(1 for r in rows if "error" in r),
        "static_free": sum(1 for r in rows if r.get("static_free")),
        "curvature_ok": sum(1 for r in rows if r.get("curvature_ok")),
        "turn_back": sum(1 for r in rows if r.get("turn_back")),
        "warm_median_s": pct(times, 50),
        "warm_p95_s": pct(times, 95),
        "cold_median_s": pct(colds, 50),
        "cold_p95_s": pct(colds, 95),
        "max_spline_curvature": max((r["spline_curvature"] for r in ok), default=float("nan")),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sets", default="builtin,traffic,default,hard", help=f"comma list of {', '.join(SETS)}")
    p.add_argument("--seeds", default="0-49", help="seeds of the random sets (500 is added for *500)")
    p.add_argument("--repeat", type=int, default=3, help="warm calls per map (median)")
    p.add_argument("--n-poses", type=int, default=100)
    p.add_argument("--json", type=Path, default=None, help="write every record and the summaries here")
    p.add_argument("--commonroad-dir", type=Path, default=DEFAULT_COMMONROAD,
                   help="CommonRoad .xml files for the 'commonroad' set")
    args = p.parse_args(argv)
    sets = args.sets.split(",")
    bad = [s for s in sets if s not in SETS]
    if bad:
        p.error(f"unknown sets {bad}; known: {', '.join(SETS)}")
    seeds = parse_seeds(args.seeds)
    out = {"settings": vars(args) | {"json": str(args.json), "commonroad_dir": str(args.commonroad_dir)},
           "sets": {}}
    print(f"{'set':11s} {'method':8s} {'ok':>7s} {'static':>7s} {'curv':>5s} {'back':>5s} "
          f"{'warm med':>9s} {'warm p95':>9s} {'cold med':>9s} {'cold p95':>9s} {'spline k':>8s}")
    for name in sets:
        maps = scenarios_for(name, seeds, args.commonroad_dir)
        records = [run_one(sc, args.repeat, args.n_poses) for sc in maps]
        out["sets"][name] = {"records": records}
        for method in ("initial", "astar"):
            s = summary(records, method)
            out["sets"][name][method] = s
            print(f"{name:11s} {method:8s} {s['ok']:>3d}/{s['n']:<3d} {s['static_free']:>7d} "
                  f"{s['curvature_ok']:>5d} {s['turn_back']:>5d} {s['warm_median_s']:>9.3f} "
                  f"{s['warm_p95_s']:>9.3f} {s['cold_median_s']:>9.3f} {s['cold_p95_s']:>9.3f} "
                  f"{s['max_spline_curvature']:>8.3f}")
        for r in records:
            if not r["initial"].get("ok"):
                print(f"    initial failed on {r['scenario']}: {r['initial'].get('error', r['initial'])}")
        sys.stdout.flush()
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
