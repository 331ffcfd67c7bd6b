"""Train the map field on built-in, random and CommonRoad maps; report accuracy and times.

    python scripts/bench_map_field.py [--maps crossing,downtown,overpass,random_city:0,...]
        [--encodings grid,fourier] [--steps 2000] [--margin 0.0] [--loss distance|bce] [--timing]
        [--json out.json]

Map names: a key of ``dnfomp_nlp.scenarios.SCENARIOS``, ``random_city:<seed>``, or
``commonroad:<file stem>`` (a file of /work/shared/scenarios/commonroad; skipped when that folder
is absent or the file does not load). Labels: ``dnfomp_nlp.geometry.collision_mask`` without the
moving obstacles, for the scenario's ego grown by ``--margin`` m on every side. For each map and
encoding: one-off training time (wall and this process's CPU, of which labelling), held-out
accuracy and false-negative rate overall, within 1 m of the boundary, and (boundary set) beyond
0.1 m of it; with ``--timing`` the fast export's CPU ms for k = 200 and 1000 poses; and the time
to load the field back from the cache. ``--loss distance`` (the factored model's default) regresses
the logit onto the clipped footprint distance (``dnfomp_nlp.factored.FootprintDistance``, signed by
the labels) and also reports the logit's profile across the boundary (slope per m, distance error).
Single-threaded.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # must precede the numpy / torch imports

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import tempfile  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from field.cache import cache_key  # noqa: E402
from field.map_field import MapTrainConfig, load_or_train_map_field  # noqa: E402
from field.timing import time_export  # noqa: E402

COMMONROAD_DIR = Path("/work/shared/scenarios/commonroad")
DEFAULT_MAPS = (
    "crossing,downtown,overpass,random_city:0,random_city:1,random_city:2,"
    "commonroad:USA_US101-3_3_T-1,commonroad:ZAM-Ramp-1_1-T-1,commonroad:DEU_A9-3_1_T-1"
)


def load_map(name: str):
    """The scenario of a map name (see the module docstring); None with a reason when unavailable."""
    from dnfomp_nlp.scenarios import SCENARIOS, random_city

    if name.startswith("random_city:"):
        return random_city(int(name.split(":", 1)[1])), None
    if name.startswith("commonroad:"):
        path = COMMONROAD_DIR / (name.split(":", 1)[1] + ".xml")
        if not path.exists():
            return None, f"{path} not found"
        from dnfomp_nlp.commonroad import load_commonroad

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return load_commonroad(path), None
        except ValueError as e:
            return None, f"does not load: {e}"
    if name not in SCENARIOS:
        raise SystemExit(f"unknown map {name!r}")
    return SCENARIOS[name](), None


def grown(scenario, margin: float):
    """The scenario with its ego grown by ``margin`` m on every side (the safety margin)."""
    if margin == 0:
        return scenario
    ego = dataclasses.replace(
        scenario.ego, length=scenario.ego.length + 2 * margin, width=scenario.ego.width + 2 * margin
    )
    return dataclasses.replace(scenario, ego=ego)


def _fmt(r: dict) -> str:
    return f"{r['accuracy']:.4f} / {r['fnr']:.4f} (n={r['n']})"


def bench_map(
    name: str, encoding: str, steps: int, margin: float, timing: bool, cache_dir: Path, loss: str = "bce"
) -> dict:
    from dnfomp_nlp.factored import FootprintDistance
    from dnfomp_nlp.geometry import label_function, static_key

    scenario, why = load_map(name)
    if scenario is None:
        return {"map": name, "encoding": encoding, "skipped": why}
    sc = grown(scenario, margin)
    labels = label_function(sc, include_moving=False)
    cfg = MapTrainConfig(
        encoding=encoding,
        steps=steps,
        loss=loss,
        **({"hidden": (128, 128, 128)} if encoding == "fourier" else {}),
    )
    target = None
    if loss == "distance":
        target = FootprintDistance(sc, max(cfg.clip_free, cfg.clip_inside) * cfg.tau + 0.5)
    key = cache_key(static_key(sc), sc.ego.length, sc.ego.width, margin)
    trained = load_or_train_map_field(labels, sc.bounds, key, cfg, cache_dir=cache_dir, target_fn=target)
    loaded = load_or_train_map_field(labels, sc.bounds, key, cfg, cache_dir=cache_dir, target_fn=target)
    rep = trained.meta
    acc = rep["accuracy"]
    row = {
        "map": name,
        "encoding": encoding,
        "bounds": rep["bounds"],
        "extent_m": [rep["bounds"][2] - rep["bounds"][0], rep["bounds"][3] - rep["bounds"][1]],
        "ego_m": [sc.ego.length, sc.ego.width],
        "margin_m": margin,
        "steps": steps,
        "n_parameters": rep["n_parameters"],
        "train_seconds": rep["train_seconds"],
        "train_cpu_seconds": rep["train_cpu_seconds"],
        "label_seconds": rep["label_seconds"],
        "theta_period": rep["theta_period"],
        "accuracy": acc,
        "loss": loss,
        "target_seconds": rep.get("target_seconds", 0.0),
        "logit_profile": rep.get("logit_profile"),
        "cache_load_seconds": loaded.seconds,
        "cache_loaded": loaded.loaded,
        "weights_bytes": trained.path.stat().st_size,
    }
    if timing:
        row["export_cpu_ms"] = {
            f"k{k}": time_export(trained.model, k, "fast", repeats=10) for k in (200, 1000)
        }
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=DEFAULT_MAPS)
    ap.add_argument("--encodings", default="grid")
    ap.add_argument("--steps", type=int, default=MapTrainConfig.steps)
    ap.add_argument("--margin", type=float, default=0.0, help="safety margin, m, on every side of the ego")
    ap.add_argument("--timing", action="store_true", help="also time the fast export (k = 200, 1000)")
    ap.add_argument("--loss", default="bce", choices=("bce", "distance"), help="MapTrainConfig.loss")
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.maps.split(","):
            for encoding in args.encodings.split(","):
                row = bench_map(name, encoding, args.steps, args.margin, args.timing, Path(tmp), args.loss)
                rows.append(row)
                if "skipped" in row:
                    print(f"{name:32s} {encoding:8s} skipped: {row['skipped'][:100]}", flush=True)
                    continue
                a = row["accuracy"]
                line = (
                    f"{name:32s} {encoding:8s} {row['extent_m'][0]:5.0f} x {row['extent_m'][1]:4.0f} m  "
                    f"train {row['train_seconds']:5.1f} s (CPU {row['train_cpu_seconds']:5.1f}, labels "
                    f"{row['label_seconds']:4.1f})  acc/fnr overall {_fmt(a['overall'])}  <1 m "
                    f"{_fmt(a['near_boundary'])}  boundary set <1 m {_fmt(a['boundary_set'])}  >0.1 m "
                    f"{_fmt(a['boundary_set_beyond_fine'])}  cache load "
                    f"{1e3 * row['cache_load_seconds']:.0f} ms"
                )
                prof = row.get("logit_profile")
                if prof:
                    near = [b for b in prof["bands"] if max(abs(v) for v in b["sd_m"]) <= 0.25]
                    line += "  slope |sd|<0.25 m median/p95 " + ", ".join(
                        f"{b['slope_median']:.2f}/{b['slope_p95']:.2f}" for b in near
                    )
                    e = prof["distance_error_m"]
                    line += f"  |-tau F - sd| median {e['median']:.3f} p95 {e['p95']:.3f} m"
                if "export_cpu_ms" in row:
                    e = row["export_cpu_ms"]
                    line += "  export ms k200/k1000 " + " ".join(
                        f"{q} {e['k200'][q]:.1f}/{e['k1000'][q]:.1f}"
                        for q in ("value", "jacobian", "hessian")
                    )
                print(line, flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2, default=lambda o: None if o != o else o) + "\n")
    ok = [r for r in rows if "skipped" not in r]
    if ok:
        med = sorted(r["train_cpu_seconds"] for r in ok)[len(ok) // 2]
        print(
            f"median training CPU s over {len(ok)} runs: {med:.1f}; "
            f"worst accuracy within 1 m: {min(r['accuracy']['near_boundary']['accuracy'] for r in ok):.4f}"
        )
    return 0 if all(math.isfinite(r.get("train_seconds", 0.0)) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
