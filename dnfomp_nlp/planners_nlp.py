"""NLP planners: the generic outer loop (field <-> solver) and the ``ipopt`` method.

The outer loop, for any NLP solver (IPOPT here, SQP/OSQP in ``planners_sqp``)::

    A* start -> train the field around it to a held-out accuracy target -> export it to CasADi
    -> build the NLP -> solve -> check the solution against the exact geometry
    -> collision-free, converged and the field accurate around the solution? stop
    -> else refine the field around the solution, re-export, rebuild, warm-start the next solve.

``run_nlp_outer_loop(scenario, initial, seed, config, solver_name, solve_fn, prepare_fn)`` takes the
solver as two callables so a new solver reuses the loop unchanged; ``config`` is any dataclass with
the fields of :class:`OuterLoopConfig` (the method's own config adds its solver options).
``resolve_warm(previous, scenario)`` re-plans after a small change of the obstacles: a short field
refine and a warm-started solve from the previous solution and multipliers.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dnfomp_nlp.geometry import check_scenario, check_trajectory, label_function, moving_focus_poses
from dnfomp_nlp.registry import MethodOutput, register_method
from dnfomp_nlp.scenario import problem_from_scenario
from dnfomp_nlp.trajectory import Trajectory
from field.export import refresh_casadi, to_casadi
from field.model import CollisionField
from field.training import FieldTrainer, TrainConfig
from formulations import ipopt
from formulations.nlp import Nlp, NlpConfig, build_nlp, n_field_points
from formulations.problem import Problem, Weights, trajectory_cost
from formulations.result import SolveResult
from formulations.status import Status

SolveFn = Callable[[Nlp, np.ndarray, "dict | None"], SolveResult]
PrepareFn = Callable[[Nlp, bool], None]


@dataclass(frozen=True)
class OuterLoopConfig:
    """The field/NLP settings every NLP method shares.

    activation, hidden: the field network (3 x 128 as the paper). The default activation is tanh, not
    the paper's ReLU: IPOPT assumes twice-differentiable functions, and with a ReLU field it stalled at
    the kinks (200 iterations without converging on most downtown/overpass runs) where a tanh field
    converged in 20-60 iterations; "relu" stays available and is benchmarked beside it.
    fourier_features, fourier_time: Fourier features, on (x, y, t) when fourier_time (see
    field.CollisionField; off in the Adam baseline, which keeps the paper's field). field_form: "fast"
    (refreshed in place between rounds, so one NLP and one IPOPT instance serve every round) or
    "plain" (re-exported and rebuilt each round). n_rounds: maximum solve rounds (1 = no refinement).
    velocity, collision, collision_margin, segment_u, dt_min, accel_limit: see
    :class:`formulations.nlp.NlpConfig`.
    target_accuracy / train_max_steps: the first training stops at this held-out accuracy near the A*
    start or after this many steps (150 steps, about 0.6 s, then cheap refinement rounds, reached a
    collision-free plan sooner than training longer up front); refine_steps: training steps per
    refinement round. weights: the loss weights (Table I by default; the sensitivity study varies them).
    time_budget_s: no new round starts once the plan has run this long (s); the best round so far is
    returned with its status, so a slow solver fails in bounded time instead of running on.
    safety_margin (m): the field learns, and each round is accepted against, the ego footprint grown by
    this much on every side (our addition: with 0 one plan passed the crossing car at 0.02 m and its
    drive collided); plan() still verifies the real footprint. 0 turns it off; if the grown footprint
    already touches something at the start, the real one is used.
    focus: also train around the moving obstacles' poses near the A* route
    (``geometry.moving_focus_poses``): the crossing car occupies a sliver of the (x, y, t) tube
    around the route, which samples around the route alone rarely hit. focus_window_s: when a
    solution collides, the refinement samples around its densified stretch within this many
    seconds of the first collision. trust_xy (m), trust_t (s): each solve keeps every pose within
    this box of the round's start point, because the field is only trained near it (without it
    IPOPT left the trained region and diverged on the crossing scenario); a solution on the box edge
    starts another round. warm_resolve: re-solve a round from the previous round's primal and
    multipliers with IPOPT's warm-start options (one more solver instance), else from its primal only.
    """

    activation: str = "tanh"
    hidden: tuple[int, ...] = (128, 128, 128)
    fourier_features: int = 16
    fourier_time: bool = True
    field_form: str = "fast"
    n_rounds: int = 8
    velocity: str = "max_speed"
    collision: str = "penalty"
    collision_margin: float = 1.0
    segment_u: tuple[float, ...] = (0.5,)
    dt_min: float = 1e-2
    accel_limit: float | None = 3.0
    target_accuracy: float = 0.93
    train_max_steps: int = 150
    refine_steps: int = 50
    focus_window_s: float = 2.0
    trust_xy: float = 8.0
    trust_t: float = 3.0
    replan_refine_steps: int = 20
    focus: bool = True
    warm_resolve: bool = True
    weights: Weights = Weights()
    time_budget_s: float = 30.0
    safety_margin: float = 0.3

    def __post_init__(self) -> None:
        if self.n_rounds < 1:
            raise ValueError(f"n_rounds must be at least 1, got {self.n_rounds}")
        if not 0.5 < self.target_accuracy <= 1.0:
            raise ValueError(f"target_accuracy is a fraction in (0.5, 1], got {self.target_accuracy}")


@dataclass(frozen=True)
class IpoptPlanConfig(OuterLoopConfig):
    """The ``ipopt`` method: the outer loop plus IPOPT's options (see formulations.ipopt.IpoptConfig)."""

    max_iter: int = 200
    tol: float = 1e-8
    hessian: str = "exact"
    linear_solver: str = "mumps"
    max_wall_time: float = 10.0
    acceptable_tol: float = 1e-6
    acceptable_iter: int = 15
    acceptable_obj_change_tol: float = 1e20


def loop_settings(config: Any) -> OuterLoopConfig:
    """The OuterLoopConfig part of a method config (any dataclass having those fields)."""
    names = [f.name for f in dataclasses.fields(OuterLoopConfig)]
    missing = [n for n in names if not hasattr(config, n)]
    if missing:
        raise ValueError(f"{type(config).__name__} lacks the outer-loop fields {missing}")
    return OuterLoopConfig(**{n: getattr(config, n) for n in names})


def nlp_config(loop: OuterLoopConfig) -> NlpConfig:
    return NlpConfig(
        velocity=loop.velocity,
        collision=loop.collision,
        collision_margin=loop.collision_margin,
        segment_u=tuple(loop.segment_u),
        dt_min=loop.dt_min,
        accel_limit=loop.accel_limit,
    )


@dataclass
class WarmState:
    """What a later warm re-solve needs: the field and its trainer, the last NLP data and solution."""

    model: CollisionField
    trainer: FieldTrainer
    loop: OuterLoopConfig
    problem: Problem
    solver_name: str
    solve_fn: SolveFn
    prepare_fn: PrepareFn | None
    poses: np.ndarray
    warm: dict | None
    seed: int
    nlp: Nlp | None = None  # its analytic part (and derivatives) is reused by the re-solve


def _with_margin(scenario, margin: float):
    """The scenario with the ego footprint grown by ``margin`` m per side (itself if 0 or if invalid)."""
    if margin <= 0:
        return scenario
    ego = dataclasses.replace(
        scenario.ego, length=scenario.ego.length + 2 * margin, width=scenario.ego.width + 2 * margin
    )
    try:
        return check_scenario(dataclasses.replace(scenario, ego=ego))
    except ValueError:  # the grown car collides at the start or goal: plan against the real one
        return scenario


def _new_field(scenario, loop: OuterLoopConfig, seed: int) -> CollisionField:
    return CollisionField(
        activation=loop.activation,
        hidden=tuple(loop.hidden),
        bounds=tuple(scenario.bounds),
        t_range=(0.0, float(scenario.horizon_hint())),
        dynamic=True,
        fourier_features=loop.fourier_features,
        fourier_time=loop.fourier_time,
        seed=seed,
    )


def _build(
    problem: Problem,
    model: CollisionField,
    loop: OuterLoopConfig,
    prepare_fn,
    warm: bool,
    base: Nlp | None = None,
) -> Nlp:
    """The NLP with ``model``'s current weights; also builds the solver instance (``prepare_fn``)
    so that build and solve are timed apart.

    With a fast-form ``base`` the weights are loaded into its export in place, so the same NLP and
    solver instances serve every round; otherwise the field is exported anew (k points) and the NLP
    rebuilt on ``base``'s analytic part.
    """
    if base is not None and loop.field_form == "fast" and base.field_fn is not None:
        refresh_casadi(base.field_fn, model)
        nlp = base
    else:
        cfg = nlp_config(loop)
        k = n_field_points(problem, cfg)
        fn = to_casadi(model, k, form=loop.field_form) if k else None
        nlp = base.with_field(fn) if base is not None else build_nlp(problem, loop.weights, fn, cfg)
    if prepare_fn is not None:
        prepare_fn(nlp, warm)
    return nlp


def _trust_radius(nlp: Nlp, loop: OuterLoopConfig) -> np.ndarray:
    per_pose = [loop.trust_xy, loop.trust_xy, np.inf, loop.trust_t]
    return np.append(np.tile(per_pose, nlp.n_poses - 2), loop.trust_t)


def _at_trust_bound(nlp: Nlp, z: np.ndarray, tol: float = 1e-5) -> bool:
    """Does the solution sit on a trust-region bound (not a map bound)? Then it may move further."""
    lo = (nlp.lbz > nlp.analytic.lbz) & (z - nlp.lbz < tol)
    hi = (nlp.ubz < nlp.analytic.ubz) & (nlp.ubz - z < tol)
    return bool(np.any(lo | hi))


def _field_accuracy(trainer: FieldTrainer, poses: np.ndarray) -> float:
    return float(trainer.evaluate(poses)["accuracy"])


def _refine_target(poses: np.ndarray, report, window_s: float) -> np.ndarray:
    """Where to refine: the whole solution, or its densified stretch around the first collision."""
    if report.first_collision is None or window_s <= 0:
        return poses
    dense = Trajectory.from_poses(poses).densified(max_ds=0.5, max_dt=0.05).poses
    near = dense[np.abs(dense[:, 3] - report.first_collision["t"]) <= window_s]
    return near if near.shape[0] >= 2 else poses


def _round_trace(res: SolveResult, offset: float, round_index: int) -> list[dict[str, float]]:
    return [
        dict(row, wall_s=offset + row.get("wall_s", float("nan")), round=float(round_index))
        for row in res.trace
    ]


def _better(a: dict | None, b: dict) -> bool:
    """Is round b a better answer than a? Valid (converged and collision-free) first, then cost."""
    if a is None:
        return True
    return (b["valid"], -b["cost"]) > (a["valid"], -a["cost"])


def run_nlp_outer_loop(
    scenario,
    initial: Trajectory,
    seed: int,
    config: Any,
    solver_name: str,
    solve_fn: SolveFn,
    prepare_fn: PrepareFn | None = None,
) -> MethodOutput:
    """The field-refinement loop around an NLP solver; see the module docstring.

    solve_fn(nlp, z0, warm) -> SolveResult (warm is None or the previous result's ``warm``);
    prepare_fn(nlp, warm: bool) builds the solver instance so that build and solve are timed apart.
    Returns the best round's trajectory (valid rounds first, then the lowest trajectory_cost).
    """
    loop = loop_settings(config)
    t_start = time.perf_counter()
    timings = {"field_training": 0.0, "build": 0.0, "solve": 0.0, "check": 0.0}
    problem = problem_from_scenario(scenario, initial.n)

    t0 = time.perf_counter()
    model = _new_field(scenario, loop, seed)
    focus = moving_focus_poses(scenario, initial.poses) if loop.focus else None
    guarded = _with_margin(scenario, loop.safety_margin)
    trainer = FieldTrainer(model, label_function(guarded), TrainConfig(), seed, focus=focus)
    trainer.train_to_accuracy(
        initial.poses, target_accuracy=loop.target_accuracy, max_steps=loop.train_max_steps
    )
    timings["field_training"] += time.perf_counter() - t0

    z0, warm, best, trace, iterations, rounds, history, base = None, None, None, [], 0, 0, [], None
    for r in range(loop.n_rounds):
        rounds = r + 1
        t0 = time.perf_counter()
        base = _build(problem, model, loop, prepare_fn, warm is not None, base)
        if z0 is None:
            z0 = base.pack(initial.poses)
        nlp = base.with_trust_region(z0, _trust_radius(base, loop))
        timings["build"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        res = solve_fn(nlp, z0, warm)
        timings["solve"] += time.perf_counter() - t0
        iterations += res.iterations
        trace += _round_trace(res, t0 - t_start, r)

        t0 = time.perf_counter()
        report = check_trajectory(guarded, res.poses)
        accuracy = _field_accuracy(trainer, res.poses)
        timings["check"] += time.perf_counter() - t0
        valid = bool(res.status.converged and report.collision_free)
        at_bound = _at_trust_bound(nlp, res.warm["x"])
        entry = {
            "round": r,
            "res": res,
            "report": report,
            "valid": valid,
            "accuracy": accuracy,
            "cost": trajectory_cost(res.poses, problem),
        }
        history.append(
            {
                "round": r + 1,
                "status": res.status.value,
                "iterations": res.iterations,
                "solve_s": res.seconds,
                "collision_free": report.collision_free,
                "field_accuracy": accuracy,
                "cost": entry["cost"],
                "at_trust_bound": at_bound,
                "first_collision": report.first_collision,
            }
        )
        if _better(best, entry):
            best = entry
        if valid or time.perf_counter() - t_start > loop.time_budget_s:
            break
        if r + 1 < loop.n_rounds:
            t0 = time.perf_counter()
            trainer.refine(_refine_target(res.poses, report, loop.focus_window_s), loop.refine_steps)
            timings["field_training"] += time.perf_counter() - t0
            z0, warm = res.warm["x"], (res.warm if loop.warm_resolve else None)

    res = best["res"]
    state = WarmState(
        model=model,
        trainer=trainer,
        loop=loop,
        problem=problem,
        solver_name=solver_name,
        solve_fn=solve_fn,
        prepare_fn=prepare_fn,
        poses=res.poses,
        warm=res.warm,
        seed=seed,
        nlp=base,
    )
    return MethodOutput(
        trajectory=Trajectory.from_poses(res.poses),
        status=res.status,
        iterations=iterations,
        objective=res.objective,
        timings=timings,
        trace=trace,
        rounds=rounds,
        field=model,
        message=f"{solver_name}: {res.message}; best round {best['round'] + 1} of {rounds}",
        extra={
            "warm_state": state,
            "field_accuracy": best["accuracy"],
            "best_round": best["round"] + 1,
            "rounds": history,
            "solver": solver_name,
        },
    )


def ipopt_config(config: IpoptPlanConfig) -> ipopt.IpoptConfig:
    return ipopt.IpoptConfig(
        max_iter=config.max_iter,
        tol=config.tol,
        hessian=config.hessian,
        linear_solver=config.linear_solver,
        max_wall_time=config.max_wall_time,
        acceptable_tol=config.acceptable_tol,
        acceptable_iter=config.acceptable_iter,
        acceptable_obj_change_tol=config.acceptable_obj_change_tol,
    )


def ipopt_solver(config: IpoptPlanConfig) -> tuple[SolveFn, PrepareFn]:
    """The (solve_fn, prepare_fn) pair of IPOPT for the outer loop."""
    opts = ipopt_config(config)

    def solve_fn(nlp: Nlp, z0: np.ndarray, warm: dict | None) -> SolveResult:
        return ipopt.solve(nlp, z0, opts, warm=warm)

    def prepare_fn(nlp: Nlp, warm: bool) -> None:
        ipopt.prepare(nlp, opts, warm)

    return solve_fn, prepare_fn


@register_method(
    "ipopt",
    IpoptPlanConfig,
    "DNFOMP as an NLP: IPOPT (MUMPS, exact Hessian), non-holonomic and speed constraints with IPOPT's "
    "multipliers, neural-field collision penalty (or constraint), field refined around each solution",
)
def run_ipopt(scenario, initial: Trajectory, seed: int, config: IpoptPlanConfig) -> MethodOutput:
    solve_fn, prepare_fn = ipopt_solver(config)
    return run_nlp_outer_loop(scenario, initial, seed, config, "ipopt", solve_fn, prepare_fn)


@dataclass
class WarmResolve:
    """A warm re-solve: the new trajectory, its verdict and its timings (s)."""

    trajectory: Trajectory
    status: Status
    iterations: int
    collision_free: bool
    timings: dict[str, float]
    result: SolveResult
    state: WarmState


def resolve_warm(
    previous: Any, scenario, refine_steps: int | None = None, max_rounds: int = 3
) -> WarmResolve:
    """Re-plan for ``scenario`` (the same map and ends, moved obstacles) from a previous plan.

    previous: a PlanResult / MethodOutput of an NLP method (its ``extra["warm_state"]``), or a WarmState.
    The field (a copy: the previous plan's torch model stays as it was) is refined for a few steps on
    the new labels around the previous solution and loaded into the same NLP and IPOPT instance
    (fast form, in place), and the NLP is solved warm from the previous solution and multipliers;
    as in the outer loop, a collision starts another round, at most ``max_rounds``. The returned
    state chains. Timings in seconds: field_training, build, solve, verification, total.
    """
    state = previous if isinstance(previous, WarmState) else getattr(previous, "extra", {}).get("warm_state")
    if state is None:
        raise ValueError("previous must be a WarmState or the result of an NLP method (extra['warm_state'])")
    if max_rounds < 1:
        raise ValueError(f"max_rounds must be at least 1, got {max_rounds}")
    loop = state.loop
    steps = loop.replan_refine_steps if refine_steps is None else int(refine_steps)
    timings = {"field_training": 0.0, "build": 0.0, "solve": 0.0, "verification": 0.0}
    t0 = time.perf_counter()
    trainer = copy.deepcopy(state.trainer)
    guarded = _with_margin(scenario, loop.safety_margin)
    trainer.label_fn = label_function(guarded)
    if loop.focus:
        trainer.focus = moving_focus_poses(scenario, state.poses)
    timings["field_training"] += time.perf_counter() - t0
    base, poses, warm, target = state.nlp, state.poses, state.warm, state.poses
    iterations = 0
    for _ in range(max_rounds):
        t0 = time.perf_counter()
        if steps > 0:
            trainer.refine(target, steps)
        timings["field_training"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        base = _build(state.problem, trainer.model, loop, state.prepare_fn, warm is not None, base)
        z0 = base.pack(poses)
        nlp = base.with_trust_region(z0, _trust_radius(base, loop))
        timings["build"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        res = state.solve_fn(nlp, z0, warm)
        timings["solve"] += time.perf_counter() - t0
        iterations += res.iterations
        t0 = time.perf_counter()
        report = check_trajectory(guarded, res.poses)
        timings["verification"] += time.perf_counter() - t0
        if res.status.converged and report.collision_free:
            break
        poses, warm = res.poses, res.warm
        target = _refine_target(res.poses, report, loop.focus_window_s)
    t0 = time.perf_counter()
    if guarded is not scenario:  # the verdict we report is the real footprint's
        report = check_trajectory(scenario, res.poses)
    timings["verification"] += time.perf_counter() - t0
    timings["total"] = sum(timings.values())
    new_state = dataclasses.replace(
        state, model=trainer.model, trainer=trainer, poses=res.poses, warm=res.warm, nlp=base
    )
    return WarmResolve(
        trajectory=Trajectory.from_poses(res.poses),
        status=res.status,
        iterations=iterations,
        collision_free=bool(report.collision_free),
        timings=timings,
        result=res,
        state=new_state,
    )
