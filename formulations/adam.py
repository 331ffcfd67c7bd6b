"""The paper's optimiser: Adam + hand-updated Lagrange multipliers + pseudo-Hessian preconditioning.

One iteration (DNFOMP, paper Sec. III.C-D, with the NFOMP code's details):

1. the collision field takes one online training step on the current trajectory (ground-truth labels);
2. the loss ``L = w_dist L_dist + w_col L_col + w_constr L_constr + w_vel L_vel + w_time L_time`` (Table I)
   plus the NFOMP code's curvature, backward-driving and map-bounds penalties is differentiated with
   respect to the interior poses (x, y, theta) and the times t_1 .. t_N (goal time free);
3. the gradients are preconditioned by ``(alpha H + I)^-1`` separately for the spatial and the time
   block (:mod:`formulations.precondition`), then Adam (betas 0.9, 0.9) steps with a cyclic
   (triangular) learning rate between ``lr_min`` and ``lr_max``;
4. the multipliers ascend on their Lagrangian: ``lambda_nh += rate delta_nh`` (the term is
   ``+lambda delta``), ``lambda_vel -= rate delta_vel`` (the paper's term is ``-lambda delta``);
5. every ``reparam_every`` steps: uniform times, then re-sampling (:mod:`formulations.reparam`);
6. from ``check_from``, every ``check_every`` steps, the trajectory is checked against the exact
   geometry and the best collision-free one (lowest ``trajectory_cost``) is kept, as NFOMP does.

``L_col`` is the mean softplus of the field at one random point per segment, at the re-spaced times
``t_new_i = i t_N / (N - 1)`` (paper eq. 5-6, ``collision_times="uniform"``). The static NFOMP variant
(``dynamic=False``) optimises no times: no velocity or time terms, and the times are set from the arc
length at the desired speed after each reparametrisation.

The field is a torch module mapping (K, 4) poses to (K,) logits, handed in through a trainer with
``.model`` and ``.online_step(poses (N, 4)) -> float``; the exact geometry is a callable
``checker(poses (N, 4)) -> bool`` (True = collision free). Nothing here knows about scenarios.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from tqdm import tqdm

from formulations import objective, terms
from formulations.interrupt import check as check_interrupt
from formulations.ops import TORCH
from formulations.precondition import preconditioner
from formulations.problem import Problem, Weights, residuals, trajectory_cost
from formulations.reparam import REPARAMETRISATIONS, times_at_speed
from formulations.result import SolveResult
from formulations.status import Status

VELOCITY_MODES = ("equality", "max_speed")
COLLISION_TIMES = ("uniform", "actual")
DEFAULT_WEIGHTS = Weights()
#: the baseline's loss terms in summation order: the collision term and objective.BASELINE_TERMS
TERM_NAMES = ("col", *(t.name for t in objective.BASELINE_TERMS))


class OnlineTrainer(Protocol):
    """What the optimiser needs from the field trainer (``field.FieldTrainer`` is one)."""

    model: torch.nn.Module

    def online_step(self, traj_poses: np.ndarray) -> float: ...


@dataclass(frozen=True)
class AdamConfig:
    """Settings of the Adam/Lagrange baseline. Defaults are the paper's unless marked.

    iterations: 700, the paper's DNFOMP runs (NFOMP's code caps at 1000 and keeps the best checked one).
    lr_min, lr_max, lr_period: triangular cyclic schedule (paper: between 1e-2 and 1e-1). The period is
    not in the paper; 50 iterations (assumption) puts every ground-truth check at the low end of a
    cycle, where the iterate is least noisy (snapshot-ensemble reasoning).
    betas: Adam betas (0.9, 0.9). multiplier_lr: Lagrange multiplier rate 0.1.
    alpha: preconditioner weight 5 (paper; NFOMP used 0.5). time_free_end: use the consistent Hessian
    of the time block with the goal time free (last diagonal 2); False gives the plain tridiag(-2, 4, -2)
    of the dynamic prototype.
    reparam_every: 10 (NFOMP). reparam_mode: ``arclength`` (uniform times, then uniform arc length) or
    ``time`` (poses at uniform times, speed profile kept); see :mod:`formulations.reparam`.
    check_every, check_from: ground-truth checks (NFOMP: every 50 from 200).
    dynamic: True = DNFOMP (time optimised, field sees t); False = static NFOMP.
    velocity_mode: ``equality`` (paper: L_vel = mean(delta^2 - lambda delta), lambda free) or
    ``max_speed`` (dynamic prototype: lambda clipped at >= 0, a maximum-speed inequality).
    angle_in_norm: dtheta inside the velocity residual's norm (paper: yes).
    collision_times: ``uniform`` (paper eq. 5: t_new) or ``actual`` (the optimised t_i).
    field_warmup: online field steps on the initial trajectory before the first trajectory step
    (NFOMP trains its field for 100 steps before planning).
    min_duration: floor on the goal time t_N (s) used by the reparametrisation (safeguard).
    progress: show a tqdm bar, and only when stderr is a terminal.
    """

    iterations: int = 700
    lr_min: float = 1e-2
    lr_max: float = 1e-1
    lr_period: int = 50
    betas: tuple[float, float] = (0.9, 0.9)
    multiplier_lr: float = 0.1
    alpha: float = 5.0
    time_free_end: bool = True
    reparam_every: int = 10
    reparam_mode: str = "arclength"
    check_every: int = 50
    check_from: int = 200
    dynamic: bool = True
    velocity_mode: str = "equality"
    angle_in_norm: bool = True
    collision_times: str = "uniform"
    field_warmup: int = 100
    min_duration: float = 1.0
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("iterations", "lr_period", "reparam_every", "check_every"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"AdamConfig.{name} must be a positive integer, got {getattr(self, name)}")
        for name in ("check_from", "field_warmup"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 0:
                raise ValueError(
                    f"AdamConfig.{name} must be a non-negative integer, got {getattr(self, name)}"
                )
        if not (0 < self.lr_min <= self.lr_max):
            raise ValueError(f"need 0 < lr_min <= lr_max, got {self.lr_min}, {self.lr_max}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {self.betas}")
        if self.multiplier_lr < 0 or self.alpha < 0 or self.min_duration <= 0:
            raise ValueError("multiplier_lr and alpha must be >= 0 and min_duration > 0")
        choices = {
            "reparam_mode": tuple(REPARAMETRISATIONS),
            "velocity_mode": VELOCITY_MODES,
            "collision_times": COLLISION_TIMES,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"AdamConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")


def cyclic_lr(iteration: int, lr_min: float, lr_max: float, period: int) -> float:
    """Triangular cyclic learning rate: lr_min at iteration 0, lr_max at period / 2, lr_min at period."""
    phase = (iteration % period) / period
    return lr_min + (lr_max - lr_min) * (1.0 - abs(2.0 * phase - 1.0))


def update_multipliers(
    lam_nh: np.ndarray,
    lam_vel: np.ndarray,
    delta_nh: np.ndarray,
    delta_vel: np.ndarray,
    rate: float,
    velocity_mode: str,
) -> tuple[np.ndarray, np.ndarray]:
    """One ascent step of the multipliers on the Lagrangian (per segment, arrays (N - 1,)).

    L_constr has ``+lambda delta``: ``lambda_nh += rate delta_nh``. L_vel has ``-lambda delta``:
    ``lambda_vel -= rate delta_vel``; in ``max_speed`` mode it is then clipped at 0, so that it only
    acts while a segment is faster than v_e (delta_vel < 0) and pushes it to slow down.
    """
    new_nh = lam_nh + rate * delta_nh
    new_vel = lam_vel - rate * delta_vel
    if velocity_mode == "max_speed":
        new_vel = np.maximum(new_vel, 0.0)
    return new_nh, new_vel


@dataclass
class _State:
    """Optimised tensors: interior poses (N - 2, 3) and times t_1 .. t_N (N - 1,), plus multipliers."""

    start: torch.Tensor
    goal: torch.Tensor
    interior: torch.Tensor
    times: torch.Tensor
    lam_nh: np.ndarray
    lam_vel: np.ndarray

    def full(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        p = torch.cat([self.start[None], self.interior, self.goal[None]], dim=0)
        t = torch.cat([torch.zeros(1, dtype=self.times.dtype), self.times])
        return p[:, 0], p[:, 1], p[:, 2], t

    def poses(self) -> np.ndarray:
        with torch.no_grad():
            return torch.stack(self.full(), dim=1).numpy().copy()

    def load(self, poses: np.ndarray, lam_nh: np.ndarray, lam_vel: np.ndarray) -> None:
        with torch.no_grad():
            self.interior.copy_(torch.as_tensor(poses[1:-1, :3]))
            self.times.copy_(torch.as_tensor(poses[1:, 3]))
        self.lam_nh, self.lam_vel = lam_nh, lam_vel


def loss_terms(
    state: _State,
    field: torch.nn.Module,
    u: torch.Tensor,
    problem: Problem,
    weights: Weights,
    config: AdamConfig,
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """Unweighted loss terms by name (scalars), and the nonholonomic and velocity residuals (N - 1,).

    The smooth terms and their multiplier terms come from :mod:`formulations.objective` (the list the
    NLP and ``trajectory_cost`` compose too); the collision term is the field's mean softplus at one
    random point ``u`` per segment.
    """
    x, y, th, t = state.full()
    ops = TORCH
    n = x.shape[0]
    tr = objective.Traj(x, y, th, t)
    ctx = objective.context(problem, weights, config.angle_in_norm)
    selected = tuple(term for term in objective.BASELINE_TERMS if config.dynamic or term.name not in _TIMED)
    multipliers = {"constr": torch.as_tensor(state.lam_nh), "vel": torch.as_tensor(state.lam_vel)}
    out = objective.lagrangian(ops, tr, ctx, selected, multipliers)
    zero = torch.zeros((), dtype=x.dtype)
    for name in _TIMED:
        out.setdefault(name, zero)
    t_col = t if config.collision_times == "actual" else t[-1] * torch.arange(n, dtype=t.dtype) / (n - 1)
    pts = torch.stack(terms.segment_points(ops, x, y, th, t_col, u), dim=1)
    out["col"] = terms.collision_penalty(ops, field(pts).to(x.dtype), weights.softplus_beta)
    nh = terms.nonholonomic_residual(ops, x, y, th)
    vel = terms.velocity_residual(ops, x, y, th, t, problem.desired_speed, config.angle_in_norm)
    return out, nh, vel


#: the terms of the time-optimising (dynamic) baseline only; the static NFOMP variant has no times
_TIMED = ("vel", "time")


def _weighted(parts: dict[str, torch.Tensor], weights: Weights) -> torch.Tensor:
    return sum(getattr(weights, name) * parts[name] for name in TERM_NAMES)


def _initial_poses(problem: Problem, initial_poses: np.ndarray) -> np.ndarray:
    p = np.array(initial_poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 4 or p.shape[0] < 3:
        raise ValueError(f"initial_poses must have shape (N, 4) with N >= 3, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("initial_poses contains non-finite values")
    p[0, :3], p[-1, :3] = problem.start, problem.goal
    p[0, 3] = 0.0
    if np.any(np.diff(p[:, 3]) <= 0):
        raise ValueError("initial_poses times must be strictly increasing from t_0 = 0")
    return p


class _Clock:
    """Wall-clock seconds by phase."""

    def __init__(self) -> None:
        self.seconds = {"field_training": 0.0, "solve": 0.0, "collision_checks": 0.0}

    def add(self, phase: str, since: float) -> float:
        now = time.perf_counter()
        self.seconds[phase] += now - since
        return now


def solve(
    problem: Problem,
    initial_poses: np.ndarray,
    trainer: OnlineTrainer,
    checker: Any,
    config: AdamConfig = AdamConfig(),
    weights: Weights = DEFAULT_WEIGHTS,
    seed: int = 0,
    multipliers: dict[str, np.ndarray] | None = None,
) -> SolveResult:
    """Run the baseline from ``initial_poses`` (N, 4); returns the best collision-free iterate.

    trainer: ``.model`` (torch field, (K, 4) -> (K,) logits) and ``.online_step(poses)``, trained
    online here. checker(poses (N, 4)) -> bool: exact collision-free verdict. multipliers: optional
    warm start ``{"nonholonomic": (N - 1,), "velocity": (N - 1,)}``. Status SOLVED when a
    collision-free iterate was found, FAILED (with the last iterate) when none was.
    """
    t_start = time.perf_counter()
    poses = _initial_poses(problem, initial_poses)
    if not config.dynamic:
        poses = times_at_speed(poses, problem.desired_speed)
    n = poses.shape[0]
    gen = torch.Generator().manual_seed(int(seed))
    field = trainer.model
    clock = _Clock()
    lam = multipliers or {}
    state = _State(
        start=torch.as_tensor(poses[0, :3]),
        goal=torch.as_tensor(poses[-1, :3]),
        interior=torch.tensor(poses[1:-1, :3], requires_grad=True),
        times=torch.tensor(poses[1:, 3], requires_grad=config.dynamic),
        lam_nh=np.array(lam.get("nonholonomic", np.zeros(n - 1)), dtype=float),
        lam_vel=np.array(lam.get("velocity", np.zeros(n - 1)), dtype=float),
    )
    if state.lam_nh.shape != (n - 1,) or state.lam_vel.shape != (n - 1,):
        raise ValueError(f"multipliers must have shape ({n - 1},), one per segment")
    params = [state.interior, state.times] if config.dynamic else [state.interior]
    opt = torch.optim.Adam(params, lr=config.lr_min, betas=tuple(config.betas))
    prec_p = torch.as_tensor(preconditioner(n - 2, config.alpha))
    prec_t = torch.as_tensor(preconditioner(n - 1, config.alpha, free_end=config.time_free_end))
    reparam = REPARAMETRISATIONS[config.reparam_mode]

    tick = time.perf_counter()
    for _ in range(config.field_warmup):
        trainer.online_step(poses)
    tick = clock.add("field_training", tick)

    trace: list[dict[str, float]] = []
    checks: list[dict[str, float]] = []
    best: tuple[float, np.ndarray, int] | None = None
    show = config.progress and sys.stderr.isatty()
    for it in tqdm(range(config.iterations), disable=not show, desc="adam", leave=False):
        check_interrupt()  # a request made from another thread, or a Ctrl-C swallowed by a callee
        current = state.poses()
        field_loss = float(trainer.online_step(current))
        tick = clock.add("field_training", tick)

        lr = cyclic_lr(it, config.lr_min, config.lr_max, config.lr_period)
        for group in opt.param_groups:
            group["lr"] = lr
        u = torch.rand(n - 1, generator=gen, dtype=torch.float64)
        parts, nh, vel = loss_terms(state, field, u, problem, weights, config)
        objective = _weighted(parts, weights)
        grads = torch.autograd.grad(objective, params)
        state.interior.grad = prec_p @ grads[0]
        if config.dynamic:
            state.times.grad = prec_t @ grads[1]
        opt.step()
        delta_nh, delta_vel = nh.detach().numpy(), vel.detach().numpy()
        lam_nh, lam_vel = update_multipliers(
            state.lam_nh,
            state.lam_vel,
            delta_nh,
            delta_vel if config.dynamic else np.zeros(n - 1),
            config.multiplier_lr,
            config.velocity_mode,
        )
        state.lam_nh, state.lam_vel = lam_nh, lam_vel

        done = it + 1
        # the last iterate is reparametrised too, so that whatever is returned has increasing times
        if done % config.reparam_every == 0 or done == config.iterations:
            _reparametrise(state, reparam, problem, config)
        tick = clock.add("solve", tick)

        values = torch.stack([objective.detach(), *(parts[k].detach() for k in TERM_NAMES)]).tolist()
        row = {"iter": done, "objective": values[0], **dict(zip(TERM_NAMES, values[1:], strict=True))}
        row.update(
            violation=float(max(np.abs(delta_nh).max(), np.abs(delta_vel).max() if config.dynamic else 0.0)),
            nonholonomic=float(np.abs(delta_nh).max()),
            velocity=float(np.abs(delta_vel).max()),
            lr=lr,
            field_loss=field_loss,
        )
        if (done >= config.check_from and done % config.check_every == 0) or done == config.iterations:
            best = _check(state, checker, problem, weights, done, checks, best)
            row["checked_free"] = float(checks[-1]["collision_free"])
            tick = clock.add("collision_checks", tick)
        row["wall_s"] = time.perf_counter() - t_start
        trace.append(row)
    check_interrupt()

    return _result(state, best, checks, trace, clock, problem, weights, config, time.perf_counter() - t_start)


def _reparametrise(state: _State, reparam: Any, problem: Problem, config: AdamConfig) -> None:
    poses, (lam_nh, lam_vel) = reparam(state.poses(), [state.lam_nh, state.lam_vel], config.min_duration)
    if not config.dynamic:
        poses = times_at_speed(poses, problem.desired_speed)
    state.load(poses, lam_nh, lam_vel)


def _check(
    state: _State,
    checker: Any,
    problem: Problem,
    weights: Weights,
    done: int,
    checks: list,
    best: tuple[float, np.ndarray, int] | None,
) -> tuple[float, np.ndarray, int] | None:
    """Check the current iterate exactly; keep it if collision-free and cheaper than the best so far.

    An iterate whose times do not increase (possible between two reparametrisations when the times are
    optimised) is no trajectory a car can drive, so it counts as not collision-free without asking
    ``checker`` (whose exact check rejects it with a ValueError)."""
    poses = state.poses()
    free = bool(np.all(np.diff(poses[:, 3]) > 0.0)) and bool(checker(poses))
    cost = trajectory_cost(poses, problem, weights)
    checks.append({"iter": done, "collision_free": free, "cost": cost})
    if free and (best is None or cost < best[0]):
        return cost, poses, done
    return best


def _result(
    state: _State,
    best: tuple[float, np.ndarray, int] | None,
    checks: list,
    trace: list,
    clock: _Clock,
    problem: Problem,
    weights: Weights,
    config: AdamConfig,
    seconds: float,
) -> SolveResult:
    last = state.poses()
    if best is None:
        poses, status, best_iter = last, Status.FAILED, config.iterations
        message = f"no collision-free iterate in {config.iterations} iterations ({len(checks)} checks)"
    else:
        _, poses, best_iter = best
        status = Status.SOLVED
        message = f"best collision-free iterate at iteration {best_iter} of {config.iterations}"
    res = residuals(poses, problem, config.angle_in_norm)
    return SolveResult(
        poses=poses,
        status=status,
        iterations=config.iterations,
        objective=trajectory_cost(poses, problem, weights),
        seconds=seconds,
        trace=trace,
        warm={"poses": last, "multipliers": {"nonholonomic": state.lam_nh, "velocity": state.lam_vel}},
        message=message,
        extra={
            "timings": dict(clock.seconds),
            "checks": checks,
            "best_iteration": best_iter,
            "residuals": res.as_dict(),
        },
    )
