"""Training of the collision field around a trajectory: online (one step per optimiser step) and
batch (to a held-out accuracy before an NLP solve, then refinement around each new solution).

A batch follows NFOMP: for each coarse sigma one random point on every trajectory segment with
Gaussian (x, y) noise of that sigma, points resampled from a replay buffer of colliding points
with fine noise, and a few uniform points over the map; theta noise on all of them. The dynamic
field also needs to know how the collision set moves, so segment points also get noise in t (the
dynamic prototype left t unchanged; then the field only ever sees the obstacle where the current
timing puts the car, and cannot tell the optimiser that arriving earlier or later is free).
Labels come from ``label_fn``, the exact ground truth handed in by the caller.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields

import numpy as np
import torch

from field.model import CollisionField
from field.sampling import (
    add_noise,
    check_poses,
    replay_weights,
    resample_indices,
    segment_points,
    uniform_points,
)


@dataclass(frozen=True)
class TrainConfig:
    """Settings of :class:`FieldTrainer` (units: metres, radians, seconds).

    Attributes:
        lr, betas: Adam of the online steps (paper: 1e-1, (0.9, 0.9)).
        batch_lr: Adam step of train_to_accuracy / refine. Measured on the synthetic problem
            (field.synthetic, ReLU 3 x 128): lr 1e-1 stalled at 0.958 held-out accuracy after 1500
            steps, 1e-2 reached 0.983 in 900.
        coarse_sigmas_xy: one segment point per sigma per segment (NFOMP 1.5; dynamic prototype 5 and 1).
        coarse_sigma_t: t noise on segment points, s (our choice, see the module docstring).
        sigma_theta: heading noise on every sampled point (NFOMP 0.3 rad).
        fine_sigma_xy, fine_sigma_t: noise on points resampled from the replay buffer (NFOMP 0.02 m).
        n_uniform: uniform points over the map and time range per batch (NFOMP 10).
        n_replay: points drawn from the replay buffer per batch.
        replay_capacity: newest colliding points kept in the buffer (sigmoid(F) in the resampling
            weight is the value when the point entered the buffer; the age decay discounts it).
        replay_decay: the 0.03 of NFOMP's weight ``sigmoid(F) * exp(-0.03 * age)`` (age in steps).
        pos_weight: weight of colliding samples in the BCE loss (> 1 trades false alarms for fewer
            missed collisions, the costly error).
        memory_trajectories: earlier trajectories remembered by train_to_accuracy / refine.
        memory_fraction: share of segment points drawn around remembered trajectories when refining.
        n_heldout: size of the held-out set drawn around the trajectory for accuracy checks.
        n_focus: points per batch drawn around the trainer's focus poses (see FieldTrainer), with
            noise focus_sigma_xy (m) and focus_sigma_t (s). Our addition, not NFOMP's: a crossing car
            occupies a tiny part of the (x, y, t) tube around a path, so samples around the path alone
            rarely teach the field where and when it is.
    """

    lr: float = 1e-1
    batch_lr: float = 1e-2
    betas: tuple[float, float] = (0.9, 0.9)
    coarse_sigmas_xy: tuple[float, ...] = (5.0, 1.0)
    coarse_sigma_t: float = 1.0
    sigma_theta: float = 0.3
    fine_sigma_xy: float = 0.02
    fine_sigma_t: float = 0.02
    n_uniform: int = 10
    n_replay: int = 50
    replay_capacity: int = 500
    replay_decay: float = 0.03
    pos_weight: float = 2.0
    memory_trajectories: int = 4
    memory_fraction: float = 0.3
    n_heldout: int = 2000
    n_focus: int = 64
    focus_sigma_xy: float = 3.0
    focus_sigma_t: float = 0.5

    def __post_init__(self):
        positive = ("lr", "batch_lr", "pos_weight", "n_heldout", "replay_capacity")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)}")
        nonneg = ("coarse_sigma_t", "sigma_theta", "fine_sigma_xy", "fine_sigma_t", "n_uniform", "n_replay",
                  "n_focus", "focus_sigma_xy", "focus_sigma_t")
        for name in nonneg + ("replay_decay", "memory_trajectories"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.coarse_sigmas_xy or min(self.coarse_sigmas_xy) < 0:
            raise ValueError("TrainConfig.coarse_sigmas_xy must be a non-empty tuple of sigmas >= 0")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"TrainConfig.betas must be two numbers in [0, 1), got {self.betas}")
        if not 0 <= self.memory_fraction < 1:
            raise ValueError(f"TrainConfig.memory_fraction must be in [0, 1), got {self.memory_fraction}")

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """Build from a dict; unknown keys are an error (a typo would otherwise be silently ignored)."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown TrainConfig keys {sorted(unknown)}; valid keys: {sorted(names)}")
        d = dict(d)
        for key in ("betas", "coarse_sigmas_xy"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


@dataclass(frozen=True)
class TrainReport:
    """Outcome of a batch of training steps, measured on held-out points around the trajectory.

    ``fnr``: missed collisions / colliding held-out points (NaN if none collide); ``fpr``: false
    alarms / free points. ``accuracy_previous``: accuracy around the previously trained trajectory
    after refinement (NaN when there is none), to show the field did not forget it.
    """

    accuracy: float
    fnr: float
    fpr: float
    steps: int
    seconds: float
    reached: bool
    final_loss: float
    cpu_seconds: float = math.nan  # this process's CPU time (wall ``seconds`` grows under contention)
    accuracy_previous: float = math.nan
    history: tuple[tuple[int, float, float], ...] = ()  # (step, accuracy, fnr)


def _rates(pred: np.ndarray, label: np.ndarray) -> dict[str, float]:
    pos, neg = int(label.sum()), int((~label).sum())
    fn = int((~pred & label).sum())
    fp = int((pred & ~label).sum())
    return {
        "accuracy": float((pred == label).mean()),
        "fnr": fn / pos if pos else math.nan,
        "fpr": fp / neg if neg else math.nan,
        "n": int(label.size),
        "n_positive": pos,
    }


class FieldTrainer:
    """Trains a :class:`CollisionField` on samples around trajectories labelled by ``label_fn``.

    Args:
        model: the field (trained in place, float32).
        label_fn: ``poses (K, 4) ndarray -> (K,) bool``, True where the ego at that pose collides.
        config: :class:`TrainConfig`.
        seed: seed of all sampling.
        focus: optional ``(M, 4)`` poses where the field must be right even if no trajectory passes
            there yet (the caller's choice: e.g. the moving obstacles' poses near the route, in space
            and time, with the ego's heading there). Batches and the held-out set include points
            around them; ``None`` keeps the plain NFOMP batch.
    """

    def __init__(self, model: CollisionField, label_fn, config: TrainConfig | None = None, seed: int = 0,
                 focus=None):
        if not isinstance(model, CollisionField):
            raise ValueError(f"model must be a field.CollisionField, got {type(model).__name__}")
        if not callable(label_fn):
            raise ValueError("label_fn must be callable: poses (K, 4) -> (K,) bool")
        self.model = model
        self.label_fn = label_fn
        self.config = config if config is not None else TrainConfig()
        self.rng = np.random.default_rng(seed)
        # foreach: one vectorised update over all parameter tensors instead of a Python loop per tensor
        self.optimizer = torch.optim.Adam(
            model.parameters(), lr=self.config.lr, betas=self.config.betas, foreach=True
        )
        self.loss_fn = torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor(self.config.pos_weight))
        self.bounds = tuple(model.config["bounds"])
        self.t_range = tuple(model.config["t_range"])
        self.steps = 0
        # colliding points seen in past batches, their age in steps and sigmoid(F) at the step they
        # were seen (re-evaluating the whole buffer every step would double the step's cost)
        self._replay = np.zeros((0, 4))
        self._replay_age = np.zeros(0)
        self._replay_prob = np.zeros(0)
        self._memory: list[np.ndarray] = []
        self.focus = None if focus is None or len(focus) == 0 else check_poses(focus, "focus")

    # -- sampling ---------------------------------------------------------------------------
    def _labels(self, poses: np.ndarray) -> np.ndarray:
        lab = np.asarray(self.label_fn(poses))
        if lab.shape != (poses.shape[0],):
            raise ValueError(f"label_fn returned shape {lab.shape}, expected ({poses.shape[0]},)")
        return lab.astype(bool)

    def _around(self, traj: np.ndarray, sigma_xy: float) -> np.ndarray:
        c = self.config
        return add_noise(segment_points(traj, self.rng), self.rng, sigma_xy, c.sigma_theta, c.coarse_sigma_t)

    def _replay_points(self) -> np.ndarray:
        c = self.config
        if self._replay.shape[0] == 0 or c.n_replay == 0:
            return np.zeros((0, 4))
        weights = replay_weights(self._replay_prob, self._replay_age, c.replay_decay)
        idx = resample_indices(weights, c.n_replay, self.rng)
        return add_noise(self._replay[idx], self.rng, c.fine_sigma_xy, c.sigma_theta, c.fine_sigma_t)

    def _focus_points(self, rng: np.random.Generator, n: int) -> np.ndarray:
        c = self.config
        if self.focus is None or n == 0:
            return np.zeros((0, 4))
        idx = rng.integers(0, self.focus.shape[0], size=n)
        return add_noise(self.focus[idx], rng, c.focus_sigma_xy, c.sigma_theta, c.focus_sigma_t)

    def sample(self, traj_poses, use_memory: bool = False) -> np.ndarray:
        """One NFOMP batch ``(B, 4)`` around ``traj_poses (N, 4)``.

        B = len(coarse_sigmas_xy) * (N - 1) segment points (+ memory points when ``use_memory``)
        + n_replay buffer points (once the buffer is non-empty) + n_uniform uniform points.
        """
        traj = check_poses(traj_poses, "traj_poses", min_rows=2)
        c = self.config
        parts = [self._around(traj, s) for s in c.coarse_sigmas_xy]
        if use_memory and self._memory and c.memory_fraction > 0:
            old = self._memory[int(self.rng.integers(len(self._memory)))]
            n_old = max(1, round(c.memory_fraction * (traj.shape[0] - 1)))
            for s in c.coarse_sigmas_xy:
                pts = self._around(old, s)
                parts.append(pts[self.rng.choice(pts.shape[0], size=min(n_old, pts.shape[0]), replace=False)])
        parts.append(self._replay_points())
        parts.append(self._focus_points(self.rng, c.n_focus))
        parts.append(uniform_points(c.n_uniform, self.bounds, self.t_range, self.rng))
        return np.concatenate(parts, axis=0)

    # -- training ---------------------------------------------------------------------------
    def _step(self, batch: np.ndarray) -> float:
        labels = self._labels(batch)
        logits = self.model(torch.from_numpy(batch))
        loss = self.loss_fn(logits, torch.from_numpy(labels).to(logits.dtype))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.steps += 1
        prob = torch.sigmoid(logits.detach()).double().numpy()
        self._update_replay(batch[labels], prob[labels])
        return float(loss.detach())

    def _update_replay(self, colliding: np.ndarray, prob: np.ndarray) -> None:
        cap = self.config.replay_capacity
        self._replay = np.concatenate([self._replay, colliding])[-cap:]
        self._replay_age = np.concatenate([self._replay_age + 1, np.zeros(colliding.shape[0])])[-cap:]
        self._replay_prob = np.concatenate([self._replay_prob, prob])[-cap:]

    def online_step(self, traj_poses) -> float:
        """One Adam step on a fresh batch around the current trajectory; returns the BCE loss."""
        return self._step(self.sample(traj_poses))

    def _remember(self, traj: np.ndarray) -> None:
        if self.config.memory_trajectories == 0:
            return
        self._memory.append(traj.copy())
        self._memory = self._memory[-self.config.memory_trajectories :]

    # -- evaluation ---------------------------------------------------------------------------
    def heldout(self, traj_poses, n: int, seed: int = 12345) -> np.ndarray:
        """``(n, 4)`` held-out poses near the trajectory: segment points with the coarse noises.

        With focus poses, a share n_focus / batch size of them is drawn around the focus instead.
        Drawn from their own generator (``seed``), so they are the same for every call.
        """
        traj = check_poses(traj_poses, "traj_poses", min_rows=2)
        rng = np.random.default_rng(seed)
        c = self.config
        n_focus = 0
        if self.focus is not None and c.n_focus:
            per_batch = len(c.coarse_sigmas_xy) * (traj.shape[0] - 1) + c.n_focus
            n_focus = int(round(n * c.n_focus / per_batch))
        parts, total = [self._focus_points(rng, n_focus)], n_focus
        while total < n:
            for s in c.coarse_sigmas_xy:
                pts = add_noise(segment_points(traj, rng), rng, s, c.sigma_theta, c.coarse_sigma_t)
                parts.append(pts)
                total += pts.shape[0]
        return np.concatenate(parts)[:n]

    def _metrics(self, poses: np.ndarray, labels: np.ndarray) -> dict[str, float]:
        with torch.no_grad():
            pred = (self.model(torch.from_numpy(poses)) > 0).numpy()
        return _rates(pred, labels)

    def evaluate(self, traj_poses, n: int = 2000, seed: int = 12345) -> dict[str, float]:
        """Accuracy, false-negative and false-positive rates on ``n`` held-out points near the path.

        Returns ``{"accuracy", "fnr", "fpr", "n", "n_positive"}`` (fnr NaN when nothing collides).
        """
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        poses = self.heldout(traj_poses, n, seed)
        return self._metrics(poses, self._labels(poses))

    def _set_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def _train(self, traj, steps_max, eval_every, target, max_fnr, previous) -> TrainReport:
        start, cpu_start = time.perf_counter(), time.process_time()
        self._set_lr(self.config.batch_lr)
        poses = self.heldout(traj, self.config.n_heldout, seed=int(self.rng.integers(2**31)))
        labels = self._labels(poses)
        history, reached, loss, m, steps = [], False, math.nan, self._metrics(poses, labels), 0
        for steps in range(1, steps_max + 1):
            loss = self._step(self.sample(traj, use_memory=True))
            if steps % eval_every == 0 or steps == steps_max:
                m = self._metrics(poses, labels)
                history.append((steps, m["accuracy"], m["fnr"]))
                fnr_ok = max_fnr is None or not m["fnr"] > max_fnr
                if target is not None and m["accuracy"] >= target and fnr_ok:
                    reached = True
                    break
        self._set_lr(self.config.lr)
        prev_acc = math.nan
        if previous is not None:
            prev_poses = self.heldout(previous, self.config.n_heldout)
            prev_acc = self._metrics(prev_poses, self._labels(prev_poses))["accuracy"]
        return TrainReport(
            accuracy=m["accuracy"],
            fnr=m["fnr"],
            fpr=m["fpr"],
            steps=steps,
            seconds=time.perf_counter() - start,
            cpu_seconds=time.process_time() - cpu_start,
            reached=reached if target is not None else True,
            final_loss=loss,
            accuracy_previous=prev_acc,
            history=tuple(history),
        )

    def train_to_accuracy(
        self,
        traj_poses,
        target_accuracy: float = 0.98,
        max_steps: int = 3000,
        eval_every: int = 25,
        max_fnr: float | None = None,
    ) -> TrainReport:
        """Train until held-out accuracy near the trajectory reaches ``target_accuracy``.

        Stops at the first check (every ``eval_every`` steps) that meets the target (and
        ``max_fnr`` if given) or after ``max_steps``; ``report.reached`` says which.
        """
        if not 0 < target_accuracy <= 1 or max_steps < 1 or eval_every < 1:
            raise ValueError("need 0 < target_accuracy <= 1, max_steps >= 1 and eval_every >= 1")
        traj = check_poses(traj_poses, "traj_poses", min_rows=2)
        self._remember(traj)
        return self._train(traj, int(max_steps), int(eval_every), target_accuracy, max_fnr, None)

    def refine(self, traj_poses, steps: int = 200) -> TrainReport:
        """``steps`` more steps around a new solution, mixing in points around remembered ones.

        The report's ``accuracy_previous`` is measured around the trajectory remembered before.
        """
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        traj = check_poses(traj_poses, "traj_poses", min_rows=2)
        previous = self._memory[-1] if self._memory else None
        self._remember(traj)
        return self._train(traj, int(steps), max(1, int(steps)), None, None, previous)
