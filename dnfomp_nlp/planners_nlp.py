"""NLP planners: the generic outer loop (field <-> solver) and the ``ipopt`` method.

The outer loop, for any NLP solver (IPOPT here, SQP/OSQP in ``planners_sqp``)::

    initial path -> train the field around it to a held-out accuracy target -> export it to CasADi
    -> build the NLP -> [solve -> check the solution against the exact geometry]  (one round)
    -> collision-free, converged? stop
    -> else refine the field around the solution, refresh the export, warm-start the next round.

One round is :func:`solve_round`, used by the outer loop (:func:`run_nlp_outer_loop`) and by warm
re-solves after the world changed (:func:`resolve_warm`); each round leaves a :class:`RoundRecord`.
The solver comes in as a :class:`Solver` (solve and prepare callables), so a new solver reuses the
loop unchanged. Settings: :class:`NlpPlanConfig` (field, training, NLP, loop, weights); the method's
config adds ``solver``.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any

import numpy as np

from dnfomp_nlp.config import FieldConfig
from dnfomp_nlp.geometry import (
    CollisionReport,
    check_scenario,
    check_trajectory,
    label_function,
    moving_focus_poses,
)
from dnfomp_nlp.registry import MethodOutput, register_method
from dnfomp_nlp.scenario import problem_from_scenario
from dnfomp_nlp.trajectory import Trajectory
from field.export import refresh_casadi, to_casadi
from field.model import CollisionField
from field.training import FieldTrainer, TrainConfig
from formulations import ipopt
from formulations.nlp import Nlp, NlpConfig, build_nlp, n_field_points, pack
from formulations.problem import Problem, Weights, trajectory_cost
from formulations.result import SolveResult

SolveFn = Callable[[Nlp, np.ndarray, "dict | None"], SolveResult]
PrepareFn = Callable[[Nlp, bool], None]

FIELD_FORMS = ("fast", "plain")


@dataclass(frozen=True)
class LoopConfig:
    """The outer loop around the NLP solver.

    n_rounds: maximum solve rounds (1 = no refinement). target_accuracy / train_max_steps: the first
    training stops at this held-out accuracy near the initial path or after this many steps (150
    steps, about 0.6 s, then cheap refinement rounds, reached a collision-free plan sooner than
    training longer up front); refine_steps: training steps per refinement round. field_form: "fast"
    (refreshed in place between rounds, so one NLP and one IPOPT instance serve every round) or
    "plain" (re-exported and rebuilt each round). time_budget_s: no new round starts once the plan has
    run this long (s); the best round so far is returned with its status, so a slow solver fails in
    bounded time. safety_margin (m): the field learns, and each round is accepted against, the ego
    footprint grown by this much on every side (our addition: with 0 one plan passed the crossing
    car at 0.02 m and its drive collided); plan() still verifies the real footprint. 0 turns it
    off; if the grown footprint already touches something at the start or goal, the real one is used.
    focus: also train around the moving obstacles' poses near the initial path
    (``geometry.moving_focus_poses``): the crossing car occupies a sliver of the (x, y, t) tube
    around the route, which samples around the route alone rarely hit. focus_window_s: when a
    solution collides, the refinement samples around its densified stretch within this many seconds
    of the first collision. trust_xy (m), trust_t (s): each solve keeps every pose within this box of
    the round's start point, because the field is only trained near it (without it IPOPT left the
    trained region and diverged on the crossing scenario). warm_resolve: re-solve a round from the
    previous round's primal and multipliers with the solver's warm-start options, else from its
    primal only. replan_refine_steps: field refinement steps of a warm re-solve after the world changed.
    """

    n_rounds: int = 8
    target_accuracy: float = 0.93
    train_max_steps: int = 150
    refine_steps: int = 50
    field_form: str = "fast"
    time_budget_s: float = 30.0
    safety_margin: float = 0.3
    focus: bool = True
    focus_window_s: float = 2.0
    trust_xy: float = 8.0
    trust_t: float = 3.0
    warm_resolve: bool = True
    replan_refine_steps: int = 20

    def __post_init__(self) -> None:
        if self.n_rounds < 1:
            raise ValueError(f"n_rounds must be at least 1, got {self.n_rounds}")
        if not 0.5 < self.target_accuracy <= 1.0:
            raise ValueError(f"target_accuracy is a fraction in (0.5, 1], got {self.target_accuracy}")
        if self.field_form not in FIELD_FORMS:
            raise ValueError(f"field_form must be one of {FIELD_FORMS}, got {self.field_form!r}")
        for name in ("train_max_steps", "refine_steps", "replan_refine_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("time_budget_s", "trust_xy", "trust_t"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.safety_margin >= 0 or not self.focus_window_s >= 0:
            raise ValueError("safety_margin and focus_window_s must be >= 0")


#: the per-plan field of the NLP planners: tanh, not the paper's ReLU, because IPOPT assumes
#: twice-differentiable functions (with a ReLU field it stalled at the kinks: 200 iterations
#: without converging on most downtown/overpass runs, where a tanh field converged in 20-60);
#: Fourier features on (x, y, t): the crossing car is a slanted band in space-time (accuracy around
#: it 0.70 -> 0.87). "relu" stays available and is benchmarked beside it (ipopt_relu).
NLP_FIELD = FieldConfig(activation="tanh", fourier_features=16, fourier_time=True)


@dataclass(frozen=True)
class NlpPlanConfig:
    """Everything an NLP planner reads but its solver: the field network, its training, how the
    problem is posed, the outer loop and the loss weights (Table I; the sensitivity study varies them)."""

    field: FieldConfig = NLP_FIELD
    train: TrainConfig = TrainConfig()
    nlp: NlpConfig = NlpConfig()
    loop: LoopConfig = LoopConfig()
    weights: Weights = Weights()


@dataclass(frozen=True)
class IpoptPlanConfig(NlpPlanConfig):
    """The ``ipopt`` method: the NLP planner settings plus IPOPT's options."""

    solver: ipopt.IpoptConfig = ipopt.IpoptConfig()


@dataclass(frozen=True)
class Solver:
    """A solver for the outer loop: ``solve(nlp, z0, warm) -> SolveResult`` (warm: None or the previous
    result's ``warm``) and ``prepare(nlp, warm)``, which builds the solver instance ahead of a timed solve."""

    name: str
    solve: SolveFn
    prepare: PrepareFn


@dataclass(frozen=True)
class RoundRecord:
    """One round of the loop, as the records show it."""

    round: int
    status: str
    iterations: int
    solve_s: float
    collision_free: bool
    field_accuracy: float
    cost: float
    at_trust_bound: bool
    first_collision: dict | None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class Timings:
    """Seconds by phase of a plan or re-solve."""

    field_training: float = 0.0
    build: float = 0.0
    solve: float = 0.0
    check: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclass
class LoopState:
    """What the rounds of one plan share (and what a later warm re-solve continues from)."""

    config: NlpPlanConfig
    solver: Solver
    problem: Problem
    trainer: FieldTrainer
    guarded: Any  # the scenario with the safety margin the rounds are accepted against
    seed: int
    nlp: Nlp | None = None  # the last NLP; its analytic part, export and solver instances are reused
    poses: np.ndarray | None = None  # the last solution (N, 4)
    warm: dict | None = None  # the last solution's primal and multipliers

    @property
    def model(self) -> CollisionField:
        return self.trainer.model


@dataclass
class RoundOutcome:
    record: RoundRecord
    result: SolveResult
    report: CollisionReport
    started_s: float  # when its solve started, s since the plan started

    @property
    def valid(self) -> bool:
        return bool(self.result.status.converged and self.report.collision_free)


def with_margin(scenario, margin: float):
    """The scenario with the ego footprint grown by ``margin`` m per side (itself if 0 or if the grown
    car collides at the start or goal)."""
    if margin <= 0:
        return scenario
    ego = dataclasses.replace(
        scenario.ego, length=scenario.ego.length + 2 * margin, width=scenario.ego.width + 2 * margin
    )
    try:
        return check_scenario(dataclasses.replace(scenario, ego=ego))
    except ValueError:  # the grown car collides at the start or goal: plan against the real one
        return scenario


def _export(state: LoopState, warm: bool) -> Nlp:
    """The NLP with the field's current weights, and the solver instance built.

    The first round builds the NLP. Later, with a fast-form export the weights are loaded into it in
    place, so the same NLP and solver instances serve every round; otherwise the field is exported
    anew and the NLP rebuilt on the previous NLP's analytic part.
    """
    cfg, base = state.config, state.nlp
    if base is not None and cfg.loop.field_form == "fast" and base.field_fn is not None:
        refresh_casadi(base.field_fn, state.model)
        nlp = base
    else:
        k = n_field_points(state.problem, cfg.nlp)
        fn = to_casadi(state.model, k, form=cfg.loop.field_form) if k else None
        nlp = base.with_field(fn) if base is not None else build_nlp(state.problem, cfg.weights, fn, cfg.nlp)
    state.solver.prepare(nlp, warm)
    return nlp


def _trust_radius(nlp: Nlp, loop: LoopConfig) -> np.ndarray:
    per_pose = [loop.trust_xy, loop.trust_xy, np.inf, loop.trust_t]
    return np.tile(per_pose, nlp.n_poses - 1)


def _at_trust_bound(nlp: Nlp, z: np.ndarray, tol: float = 1e-5) -> bool:
    """Does the solution sit on a trust-region bound (not a problem bound)? Then it may move further."""
    lo = (nlp.lbz > nlp.problem_lbz) & (z - nlp.lbz < tol)
    hi = (nlp.ubz < nlp.problem_ubz) & (nlp.ubz - z < tol)
    return bool(np.any(lo | hi))


def _refine_target(poses: np.ndarray, report: CollisionReport, window_s: float) -> np.ndarray:
    """Where to refine: the whole solution, or its densified stretch around the first collision."""
    if report.first_collision is None or window_s <= 0:
        return poses
    dense = Trajectory.from_poses(poses).densified(max_ds=0.5, max_dt=0.05).poses
    near = dense[np.abs(dense[:, 3] - report.first_collision["t"]) <= window_s]
    return near if near.shape[0] >= 2 else poses


def solve_round(
    state: LoopState, z0: np.ndarray, index: int, timings: Timings, t_start: float
) -> RoundOutcome:
    """One round: the field into the NLP, a solve from ``z0`` inside the trust box (warm from the
    state's last solution when it has one), the exact check; updates ``state`` and ``timings``.
    t_start: perf_counter() when the plan started (for the trace's wall times)."""
    cfg = state.config
    t0 = time.perf_counter()
    state.nlp = _export(state, state.warm is not None)
    nlp = state.nlp.with_trust_region(z0, _trust_radius(state.nlp, cfg.loop))
    timings.build += time.perf_counter() - t0
    t0 = time.perf_counter()
    res = state.solver.solve(nlp, z0, state.warm)
    started = t0 - t_start
    timings.solve += time.perf_counter() - t0
    t0 = time.perf_counter()
    report = check_trajectory(state.guarded, res.poses)
    accuracy = float(state.trainer.evaluate(res.poses)["accuracy"])
    timings.check += time.perf_counter() - t0
    state.poses, state.warm = res.poses, res.warm
    record = RoundRecord(
        round=index + 1,
        status=res.status.value,
        iterations=res.iterations,
        solve_s=res.seconds,
        collision_free=report.collision_free,
        field_accuracy=accuracy,
        cost=trajectory_cost(res.poses, state.problem),
        at_trust_bound=_at_trust_bound(nlp, res.warm["x"]),
        first_collision=report.first_collision,
    )
    return RoundOutcome(record, res, report, started)


def _better(a: RoundOutcome | None, b: RoundOutcome) -> bool:
    """Is round b a better answer than a? Valid (converged and collision-free) first, then cost."""
    return a is None or (b.valid, -b.record.cost) > (a.valid, -a.record.cost)


def _rounds(
    state: LoopState,
    z0: np.ndarray,
    timings: Timings,
    max_rounds: int,
    refine_steps: int,
    t_start: float,
    budget_s: float,
) -> tuple[RoundOutcome, list[RoundOutcome]]:
    """Rounds until one is valid, the budget is spent or ``max_rounds`` ran; the best and all of them."""
    best, outcomes = None, []
    for r in range(max_rounds):
        out = solve_round(state, z0, r, timings, t_start)
        outcomes.append(out)
        if _better(best, out):
            best = out
        if out.valid or time.perf_counter() - t_start > budget_s or r + 1 == max_rounds:
            break
        t0 = time.perf_counter()
        if refine_steps > 0:
            state.trainer.refine(
                _refine_target(out.result.poses, out.report, state.config.loop.focus_window_s), refine_steps
            )
        timings.field_training += time.perf_counter() - t0
        z0 = out.result.warm["x"]
        if not state.config.loop.warm_resolve:
            state.warm = None
    return best, outcomes


def run_nlp_outer_loop(
    scenario, initial: Trajectory, seed: int, config: NlpPlanConfig, solver: Solver
) -> MethodOutput:
    """The field-refinement loop around an NLP solver; see the module docstring.

    Returns the best round's trajectory (valid rounds first, then the lowest trajectory_cost).
    """
    loop = config.loop
    t_start = time.perf_counter()
    timings = Timings()
    problem = problem_from_scenario(scenario, initial.n)

    t0 = time.perf_counter()
    model = config.field.build(scenario, seed)
    focus = moving_focus_poses(scenario, initial.poses) if loop.focus else None
    guarded = with_margin(scenario, loop.safety_margin)
    trainer = FieldTrainer(model, label_function(guarded), config.train, seed, focus=focus)
    trainer.train_to_accuracy(
        initial.poses, target_accuracy=loop.target_accuracy, max_steps=loop.train_max_steps
    )
    timings.field_training += time.perf_counter() - t0

    state = LoopState(
        config=config, solver=solver, problem=problem, trainer=trainer, guarded=guarded, seed=seed
    )
    z0 = pack(initial.poses)
    best, outcomes = _rounds(
        state, z0, timings, loop.n_rounds, loop.refine_steps, t_start, loop.time_budget_s
    )
    res = best.result
    state.poses, state.warm = res.poses, res.warm
    trace = [
        dict(row, wall_s=out.started_s + row.get("wall_s", float("nan")), round=float(out.record.round - 1))
        for out in outcomes
        for row in out.result.trace
    ]
    return MethodOutput(
        trajectory=Trajectory.from_poses(res.poses),
        status=res.status,
        iterations=sum(o.record.iterations for o in outcomes),
        objective=res.objective,
        timings=timings.as_dict(),
        trace=trace,
        rounds=len(outcomes),
        field=model,
        message=f"{solver.name}: {res.message}; best round {best.record.round} of {len(outcomes)}",
        extra={
            "warm_state": state,
            "field_accuracy": best.record.field_accuracy,
            "best_round": best.record.round,
            "rounds": [o.record.as_dict() for o in outcomes],
            "solver": solver.name,
        },
    )


def ipopt_solver(config: IpoptPlanConfig) -> Solver:
    """IPOPT for the outer loop."""
    opts = config.solver

    def solve_fn(nlp: Nlp, z0: np.ndarray, warm: dict | None) -> SolveResult:
        return ipopt.solve(nlp, z0, opts, warm=warm)

    def prepare_fn(nlp: Nlp, warm: bool) -> None:
        ipopt.prepare(nlp, opts, warm)

    return Solver("ipopt", solve_fn, prepare_fn)


@register_method(
    "ipopt",
    IpoptPlanConfig,
    "DNFOMP as an NLP: IPOPT (MUMPS, exact Hessian), non-holonomic and speed constraints with IPOPT's "
    "multipliers, neural-field collision penalty (or constraint), field refined around each solution",
)
def run_ipopt(scenario, initial: Trajectory, seed: int, config: IpoptPlanConfig) -> MethodOutput:
    return run_nlp_outer_loop(scenario, initial, seed, config, ipopt_solver(config))


@dataclass
class WarmResolve:
    """A warm re-solve: the new trajectory, its verdict against the real footprint and its timings (s)."""

    trajectory: Trajectory
    status: Any
    iterations: int
    collision_free: bool
    timings: dict[str, float]
    result: SolveResult
    state: LoopState
    rounds: list[dict[str, Any]] = dc_field(default_factory=list)


def resolve_warm(
    previous: Any, scenario, refine_steps: int | None = None, max_rounds: int = 3
) -> WarmResolve:
    """Re-plan for ``scenario`` (the same map and ends, moved obstacles) from a previous plan.

    previous: a PlanResult / MethodOutput of an NLP method (its ``extra["warm_state"]``), or a LoopState.
    The field (a copy: the previous plan's model stays as it was) is refined for a few steps on the
    new labels around the previous solution and loaded into the same NLP and solver instance (fast
    form, in place), and the NLP is solved warm from the previous solution and multipliers; as in the
    outer loop, a collision starts another round, at most ``max_rounds``. The returned state chains.
    Timings in seconds: field_training, build, solve, check, verification, total.
    """
    state = previous if isinstance(previous, LoopState) else getattr(previous, "extra", {}).get("warm_state")
    if state is None:
        raise ValueError("previous must be a LoopState or the result of an NLP method (extra['warm_state'])")
    if max_rounds < 1:
        raise ValueError(f"max_rounds must be at least 1, got {max_rounds}")
    loop = state.config.loop
    steps = loop.replan_refine_steps if refine_steps is None else int(refine_steps)
    t_start = time.perf_counter()
    timings = Timings()
    t0 = time.perf_counter()
    guarded = with_margin(scenario, loop.safety_margin)
    trainer = copy.deepcopy(state.trainer)
    trainer.label_fn = label_function(guarded)
    if loop.focus:
        trainer.focus = moving_focus_poses(scenario, state.poses)
    if steps > 0:
        trainer.refine(state.poses, steps)
    timings.field_training += time.perf_counter() - t0
    new = dataclasses.replace(state, trainer=trainer, guarded=guarded)
    best, outcomes = _rounds(new, new.nlp.pack(state.poses), timings, max_rounds, steps, t_start, np.inf)
    res = best.result
    new.poses, new.warm = res.poses, res.warm
    t0 = time.perf_counter()
    report = best.report if guarded is scenario else check_trajectory(scenario, res.poses)
    out = timings.as_dict()
    out["verification"] = time.perf_counter() - t0
    out["total"] = time.perf_counter() - t_start
    return WarmResolve(
        trajectory=Trajectory.from_poses(res.poses),
        status=res.status,
        iterations=sum(o.record.iterations for o in outcomes),
        collision_free=bool(report.collision_free),
        timings=out,
        result=res,
        state=new,
        rounds=[o.record.as_dict() for o in outcomes],
    )
