"""Train the shipped pair field on exact rectangle geometry and write it with its measured accuracy.

    python scripts/train_pair_field.py [--steps 12000] [--seed 0] [--out field/data/pair_field.pt]
    python scripts/train_pair_field.py --bench-only [--update-report]   # time the shipped field's export

Writes ``<out>`` (weights) and ``<out stem>.json``: the training command, seed and config, the
trained size ranges, the training time, the held-out accuracy (overall and in bands around the
contact boundary, :func:`field.pair.evaluate_pair_field`), the parity check against torch and the
CPU time of the CasADi export's value / Jacobian / Hessian for k = 200 and 1000 columns.
Deterministic for a given seed (one torch thread); about 4 CPU minutes (12000 steps).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # must precede the numpy / torch imports

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

import field  # noqa: E402
from field.encodings import PairEncoding  # noqa: E402
from field.pair import (  # noqa: E402
    PAIR_LOSSES,
    PairField,
    PairTrainConfig,
    load_pair_field,
    save_pair_field,
    train_pair_field,
)
from field.timing import time_export  # noqa: E402

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "field" / "data" / "pair_field.pt"


def export_timings(model: PairField, repeats: int) -> dict:
    """Median CPU ms of the fast and plain exports for k = 200 and 1000 columns, and of the fast one
    differentiated with respect to dx, dy, dtheta only (``n_var=3``)."""
    out = {}
    for k in (200, 1000):
        for form in ("fast", "plain"):
            out[f"{form}_k{k}"] = time_export(model, k, form, repeats=repeats if form == "fast" else 3)
        # sizes as constants (NLP parameters): derivatives with respect to dx, dy, dtheta only
        out[f"fast_sizes_constant_k{k}"] = time_export(model, k, "fast", repeats=repeats, n_var=3)
    return out


def _summary(report: dict) -> str:
    acc = report["accuracy"]
    lines = [f"trained in {report['train_seconds']:.1f} s (CPU {report['train_cpu_seconds']:.1f} s)"]
    for key in (
        "uniform",
        "boundary",
        "|sd|<0.25",
        "|sd|<0.5",
        "separated<0.25",
        "separated<0.5",
        "penetration<0.25",
        "penetration>=0.25",
        "far>1m",
    ):
        a = acc[key]
        lines.append(
            f"  {key:18s} n={a['n']:7d} accuracy {a['accuracy']:.4f}  fnr {a['fnr']:.4f}  fpr {a['fpr']:.4f}"
        )
    prof = report.get("logit_profile")
    if prof:
        lines.append("  logit by signed distance (m): median logit, gradient norm median / p95 (1/m)")
        for b in prof["bands"]:
            lo, hi = b["sd_m"]
            lines.append(
                f"    [{lo:+.2f}, {hi:+.2f})  {b['logit_median']:8.2f}  "
                f"{b['slope_median']:7.2f} / {b['slope_p95']:7.2f}"
            )
        e = prof["distance_error_m"]
        lines.append(f"  |-tau F - sd| within 1 m: median {e['median']:.3f} m, p95 {e['p95']:.3f} m")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=PairTrainConfig.steps)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hidden", default="64,64,64", help="hidden widths, comma-separated")
    ap.add_argument("--activation", default="softplus", choices=sorted(field.ACTIVATIONS))
    ap.add_argument("--n-heldout", type=int, default=PairTrainConfig.n_heldout)
    ap.add_argument("--loss", default=PairTrainConfig.loss, choices=PAIR_LOSSES)
    ap.add_argument("--tau", type=float, default=PairTrainConfig.tau, help="m per logit unit (distance loss)")
    ap.add_argument("--clip-free", type=float, default=PairTrainConfig.clip_free)
    ap.add_argument("--clip-inside", type=float, default=PairTrainConfig.clip_inside)
    ap.add_argument("--cls-weight", type=float, default=PairTrainConfig.cls_weight)
    ap.add_argument("--cls-loss", default=PairTrainConfig.cls_loss, choices=("bce", "hinge"))
    ap.add_argument("--cls-margin", type=float, default=PairTrainConfig.cls_margin)
    ap.add_argument("--gap-scale", type=float, default=PairEncoding().gap_scale, help="m, gap features")
    ap.add_argument("--max-gap", action=argparse.BooleanOptionalAction, default=True,
                    help="add the smooth maximum gap feature (field.encodings.PairEncoding)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--timing-repeats", type=int, default=20)
    ap.add_argument("--bench-only", action="store_true", help="only time the export of the field at --out")
    ap.add_argument("--update-report", action="store_true", help="with --bench-only: store them in the JSON")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.bench_only:
        timings = export_timings(load_pair_field(args.out), args.timing_repeats)
        print(json.dumps(timings, indent=2))
        if args.update_report:
            path = args.out.with_suffix(".json")
            report = json.loads(path.read_text())
            report["export_cpu_ms"] = timings
            path.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
            print(f"updated export_cpu_ms in {path}")
        return 0
    hidden = tuple(int(h) for h in args.hidden.split(","))
    encoding = PairEncoding(gap_scale=args.gap_scale, max_gap=args.max_gap)
    model = PairField(encoding, activation=args.activation, hidden=hidden, seed=args.seed)
    cfg = PairTrainConfig(
        steps=args.steps,
        seed=args.seed,
        n_heldout=args.n_heldout,
        loss=args.loss,
        tau=args.tau,
        clip_free=args.clip_free,
        clip_inside=args.clip_inside,
        cls_weight=args.cls_weight,
        cls_loss=args.cls_loss,
        cls_margin=args.cls_margin,
    )
    model, report = train_pair_field(cfg, model, log_every=max(1, args.steps // 10))
    model.eval()
    report["command"] = "python scripts/train_pair_field.py " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    report["seed"] = args.seed
    report["model"] = model.config
    report["size_ranges_m"] = {k: list(v) for k, v in model.ranges.items()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_pair_field(model, args.out)  # before the checks, so a failing check keeps the weights
    report["parity"] = field.check_field_parity(model, n=1000, k=100)
    report["export_cpu_ms"] = export_timings(model, args.timing_repeats)
    report["versions"] = {"python": platform.python_version(), "torch": torch.__version__}
    report["inputs"] = list(model.input_names)
    report["weights_bytes"] = args.out.stat().st_size
    args.out.with_suffix(".json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    print(_summary(report))
    print(json.dumps(report["export_cpu_ms"], indent=2))
    print(f"wrote {args.out} ({report['weights_bytes']} bytes) and {args.out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
