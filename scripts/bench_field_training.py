"""Time the collision field's training on the synthetic moving-disc problem (field.synthetic).

    python scripts/bench_field_training.py [--activations relu,softplus] [--fourier 0,16]

For each activation and Fourier-feature count: median time of one online step (NFOMP batch,
one Adam step), then train_to_accuracy to the target (held-out accuracy, false-negative rate
near the trajectory, steps, seconds), then a refine around a trajectory shifted by 8 m (accuracy
there and around the first one). Single-threaded.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # must precede the numpy / torch imports

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import field  # noqa: E402
from field import synthetic as syn  # noqa: E402


def _trainer(activation: str, fourier: int, seed: int) -> field.FieldTrainer:
    model = field.CollisionField(
        activation=activation, fourier_features=fourier, bounds=syn.BOUNDS, t_range=syn.T_RANGE, seed=seed
    )
    return field.FieldTrainer(model, syn.label, field.TrainConfig(), seed=seed)


def online_step_ms(activation: str, fourier: int, steps: int, seed: int = 0) -> tuple[float, float, int]:
    """Median wall ms of one online step, mean CPU ms, and the batch size, after 20 warm-up steps."""
    trainer = _trainer(activation, fourier, seed)
    traj = syn.trajectory()
    for _ in range(20):
        trainer.online_step(traj)
    times = []
    cpu_start = time.process_time()
    for _ in range(steps):
        start = time.perf_counter()
        trainer.online_step(traj)
        times.append(time.perf_counter() - start)
    cpu_ms = 1e3 * (time.process_time() - cpu_start) / steps
    return 1e3 * float(np.median(times)), cpu_ms, trainer.sample(traj).shape[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--activations", default="relu,softplus")
    parser.add_argument("--fourier", default="0,16", help="comma list of Fourier-feature counts")
    parser.add_argument("--target", type=float, default=0.98)
    parser.add_argument("--max-steps", type=int, default=2000)
    parser.add_argument("--online-steps", type=int, default=100)
    parser.add_argument("--seeds", default="0", help="comma list of seeds")
    args = parser.parse_args()
    field.set_torch_threads(1)
    print(f"synthetic problem, 3 x 128, target held-out accuracy {args.target}, max {args.max_steps} steps")
    print(
        "| activation | fourier | seed | online step ms wall / cpu (batch) | accuracy | FNR | FPR | steps "
        "| s wall / cpu | reached "
        "| refine acc | acc old path |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for act in args.activations.split(","):
        for fourier in (int(f) for f in args.fourier.split(",")):
            for seed in (int(s) for s in args.seeds.split(",")):
                step_ms, step_cpu, batch = online_step_ms(act, fourier, args.online_steps, seed)
                trainer = _trainer(act, fourier, seed)
                r = trainer.train_to_accuracy(syn.trajectory(), args.target, max_steps=args.max_steps)
                ref = trainer.refine(syn.trajectory(offset=8.0), steps=200)
                cells = [
                    act,
                    str(fourier),
                    str(seed),
                    f"{step_ms:.2f} / {step_cpu:.2f} ({batch})",
                    f"{r.accuracy:.3f}",
                    f"{r.fnr:.3f}",
                    f"{r.fpr:.3f}",
                    str(r.steps),
                    f"{r.seconds:.1f} / {r.cpu_seconds:.1f}",
                    str(r.reached),
                    f"{ref.accuracy:.3f}",
                    f"{ref.accuracy_previous:.3f}",
                ]
                print(
                    "| " + " | ".join(cells) + " |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
