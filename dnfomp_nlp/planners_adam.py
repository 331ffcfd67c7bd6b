"""The paper's optimiser as planning methods: ``adam`` (DNFOMP), ``nfomp`` (static) and ``replan``.

- ``adam``: DNFOMP. A dynamic field (x, y, theta, t) with the moving obstacles in its labels, trained
  online alongside the Adam/Lagrange trajectory optimiser; ground-truth checks include the movers.
- ``nfomp``: the paper's static baseline. The field has no time input and its labels ignore the moving
  obstacles, so do the checks; times are set from the arc length at the desired speed. ``plan()``
  then checks the result against the moving obstacles and reports it as it is.
- ``replan``: the continuous replanning the paper argues against (Sec. III.A, Fig. 2). Every
  ``interval_s`` of driving, every moving obstacle is frozen at its current pose, the static
  optimiser replans from the current pose to the goal (a short run warm-started from the remainder of
  the previous plan, the same field trained on), and the next interval of that plan is driven. The
  driven, concatenated trajectory is the result.

Each run function: ``(scenario, initial: Trajectory, seed, config) -> MethodOutput``; timings in s by
phase (``field_training``, ``solve``, ``collision_checks``); the trained field in ``field``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from dnfomp_nlp.config import FieldConfig
from dnfomp_nlp.geometry import check_trajectory, label_function
from dnfomp_nlp.registry import MethodOutput, register_method
from dnfomp_nlp.scenario import MovingObstacle, Scenario, problem_from_scenario
from dnfomp_nlp.trajectory import Trajectory
from field import CollisionField
from field.training import FieldTrainer, TrainConfig
from formulations.adam import AdamConfig, solve
from formulations.problem import Weights, trajectory_cost
from formulations.result import SolveResult
from formulations.status import Status


@dataclass(frozen=True)
class ReplanSettings:
    """Continuous replanning against frozen snapshots of the moving obstacles.

    interval_s: driving time between replans (s). iterations: Adam iterations of each replan after
    the first (the first plan runs ``solver.iterations``); those short runs check the ground truth
    every ``check_every`` iterations from the start. max_replans: safety cap on the number of plans.
    """

    interval_s: float = 2.0
    iterations: int = 100
    check_every: int = 25
    max_replans: int = 100

    def __post_init__(self) -> None:
        if not (np.isfinite(self.interval_s) and self.interval_s > 0):
            raise ValueError(f"interval_s must be a positive number of seconds, got {self.interval_s}")
        for name in ("iterations", "check_every", "max_replans"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")


@dataclass(frozen=True)
class AdamPlannerConfig:
    """The ``adam`` method (DNFOMP): the paper's field, its online training, the optimiser, the weights.

    field: the paper's plain MLP by default (with 16 Fourier features on (x, y) the online-trained
    field never learned the crossing car: 0/3 seeds collision-free on crossing against 3/3 without).
    weights: Table I by default (the sensitivity study varies them).
    """

    field: FieldConfig = FieldConfig()
    train: TrainConfig = TrainConfig()
    solver: AdamConfig = AdamConfig()
    weights: Weights = Weights()


@dataclass(frozen=True)
class NfompConfig(AdamPlannerConfig):
    """The static NFOMP baseline: the same optimiser without time (``solver.dynamic`` stays False)."""

    solver: AdamConfig = AdamConfig(dynamic=False)


@dataclass(frozen=True)
class ReplanConfig(AdamPlannerConfig):
    """Continuous replanning (paper Sec. III.A) with the static optimiser."""

    solver: AdamConfig = AdamConfig(dynamic=False)
    replan: ReplanSettings = ReplanSettings()


def make_field(scenario: Scenario, config: AdamPlannerConfig, seed: int) -> CollisionField:
    """The paper's field for ``scenario``: normalised by its bounds and time horizon."""
    return config.field.build(scenario, seed, dynamic=config.solver.dynamic)


def make_trainer(
    model: CollisionField, scenario: Scenario, include_moving: bool, config: AdamPlannerConfig, seed: int
) -> FieldTrainer:
    """An online trainer of ``model`` with the exact labels of ``scenario``."""
    return FieldTrainer(
        model, label_function(scenario, include_moving=include_moving), config=config.train, seed=seed
    )


def make_checker(scenario: Scenario, include_moving: bool):
    """``checker(poses (N, 4)) -> bool``: the exact collision-free verdict the optimiser keeps iterates by."""

    def checker(poses: np.ndarray) -> bool:
        return bool(check_trajectory(scenario, poses, include_moving=include_moving).collision_free)

    return checker


def _timings(res: SolveResult) -> dict[str, float]:
    return dict(res.extra["timings"])


def _output(res: SolveResult, model: CollisionField) -> MethodOutput:
    return MethodOutput(
        trajectory=Trajectory.from_poses(res.poses),
        status=res.status,
        iterations=res.iterations,
        objective=res.objective,
        timings=_timings(res),
        trace=res.trace,
        field=model,
        message=res.message,
        extra={k: v for k, v in res.extra.items() if k != "timings"},
    )


def _run_single(
    scenario: Scenario, initial: Trajectory, seed: int, config: AdamPlannerConfig, include_moving: bool
) -> MethodOutput:
    model = make_field(scenario, config, seed)
    seen = scenario if include_moving else scenario.without_moving_obstacles()
    trainer = make_trainer(model, seen, include_moving, config, seed)
    res = solve(
        problem_from_scenario(scenario, initial.n),
        initial.poses,
        trainer,
        make_checker(seen, include_moving),
        config.solver,
        config.weights,
        seed,
    )
    return _output(res, model)


@register_method(
    "adam", AdamPlannerConfig, "DNFOMP: the paper's Adam/Lagrange optimiser with a dynamic field"
)
def run_adam(scenario: Scenario, initial: Trajectory, seed: int, config: AdamPlannerConfig) -> MethodOutput:
    if not config.solver.dynamic:
        raise ValueError("method 'adam' is the dynamic planner; use method 'nfomp' for solver.dynamic=False")
    return _run_single(scenario, initial, seed, config, include_moving=True)


@register_method("nfomp", NfompConfig, "NFOMP: the static baseline, moving obstacles ignored, timed at v_e")
def run_nfomp(scenario: Scenario, initial: Trajectory, seed: int, config: NfompConfig) -> MethodOutput:
    if config.solver.dynamic:
        raise ValueError("method 'nfomp' is the static planner; use method 'adam' for solver.dynamic=True")
    return _run_single(scenario, initial, seed, config, include_moving=False)


def frozen_at(scenario: Scenario, t: float) -> Scenario:
    """``scenario`` with every moving obstacle standing still at its pose at time ``t`` (s)."""
    frozen = []
    for m in scenario.moving_obstacles:
        x, y, th = m.pose_at(np.array([t]))[0]
        frozen.append(MovingObstacle(m.length, m.width, [0.0], [x], [y], [th]))
    return scenario.with_moving_obstacles(frozen)


def _warm_start(plan: Trajectory, t_cut: float, n: int) -> Trajectory:
    """The remainder of ``plan`` after ``t_cut`` (s), from its pose at t_cut, re-timed from 0, n poses."""
    head = plan.at(np.array([t_cut]))
    rest = plan.poses[plan.t > t_cut + 1e-9]
    poses = np.concatenate([head, rest], axis=0)
    poses[:, 3] -= t_cut
    return Trajectory.from_poses(poses).respaced_arclength(n)


@register_method("replan", ReplanConfig, "continuous replanning against frozen obstacles (paper Sec. III.A)")
def run_replan(scenario: Scenario, initial: Trajectory, seed: int, config: ReplanConfig) -> MethodOutput:
    if config.solver.dynamic:
        raise ValueError("method 'replan' plans with the static field; solver.dynamic must be False")
    n = initial.n
    model = make_field(scenario, config, seed)
    timings = {"field_training": 0.0, "solve": 0.0, "collision_checks": 0.0}
    pieces: list[np.ndarray] = []
    trace: list[dict[str, float]] = []
    replans: list[dict[str, Any]] = []
    t_now, start, warm = 0.0, None, initial
    iterations, wall = 0, 0.0
    finished = False
    settings = config.replan
    for k in range(settings.max_replans):
        snapshot = frozen_at(scenario, t_now)
        first = k == 0
        solver = (
            config.solver
            if first
            else dataclasses.replace(
                config.solver,
                iterations=settings.iterations,
                check_from=0,
                check_every=settings.check_every,
                field_warmup=0,
            )
        )
        trainer = make_trainer(model, snapshot, True, config, seed + k)
        res = solve(
            problem_from_scenario(scenario, n, start),
            warm.poses,
            trainer,
            make_checker(snapshot, True),
            solver,
            config.weights,
            seed + k,
        )
        for key, value in _timings(res).items():
            timings[key] += value
        trace += [
            {**row, "iter": row["iter"] + iterations, "wall_s": row["wall_s"] + wall, "replan": k}
            for row in res.trace
        ]
        iterations += res.iterations
        wall += res.seconds
        plan = Trajectory.from_poses(res.poses)
        replans.append(
            {
                "t": t_now,
                "status": res.status.value,
                "start": list(plan.poses[0, :3]),
                "duration": plan.duration,
                "length": plan.length,
            }
        )
        if plan.duration <= settings.interval_s:
            driven = plan.poses
            finished = True
        else:
            driven = np.concatenate([plan.poses[plan.t < settings.interval_s], plan.at(settings.interval_s)])
        driven = driven.copy()
        driven[:, 3] += t_now
        pieces.append(driven if first else driven[1:])
        if finished:
            break
        start = tuple(float(v) for v in plan.at(settings.interval_s)[0, :3])
        warm = _warm_start(plan, settings.interval_s, n)
        t_now += settings.interval_s
    failed = [r for r in replans if r["status"] != Status.SOLVED.value]
    if not finished:
        status, message = Status.MAX_ITERATIONS, f"goal not reached after {len(replans)} replans"
    elif failed:
        status = Status.FAILED
        message = (
            f"{len(failed)} of {len(replans)} replans found no collision-free plan against their snapshot"
        )
    else:
        status, message = Status.SOLVED, f"goal reached after {len(replans)} plans"
    traj = Trajectory.from_poses(np.concatenate(pieces, axis=0))
    return MethodOutput(
        trajectory=traj,
        status=status,
        iterations=iterations,
        objective=trajectory_cost(traj.poses, problem_from_scenario(scenario, traj.n)),
        timings=timings,
        trace=trace,
        rounds=len(replans),
        field=model,
        message=message,
        extra={"replans": replans},
    )
