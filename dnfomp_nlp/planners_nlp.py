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

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any

import numpy as np

from dnfomp_nlp.collision_models import COLLISION_MODELS, CollisionModel
from dnfomp_nlp.config import FieldConfig
from dnfomp_nlp.factored import FactoredConfig
from dnfomp_nlp.geometry import CollisionReport, check_scenario, check_trajectory
from dnfomp_nlp.registry import MethodOutput, register_method
from dnfomp_nlp.scenario import problem_from_scenario
from dnfomp_nlp.trajectory import Trajectory
from field.training import TrainConfig
from formulations import ipopt
from formulations.nlp import Nlp, NlpConfig, pack
from formulations.problem import Problem, Weights, goal_on_branch, trajectory_cost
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
    smooth_relu: for a ReLU per-scenario field (``field.activation="relu"``, the paper's), the export
    evaluates softplus of this beta (1 / logit units) in place of each ReLU, so that IPOPT sees a
    twice-differentiable function (the torch model and its training keep the ReLU); None: the trained
    activation as it is (issue 14, item 4; ``scripts/bench_nlp.py`` variant ``ipopt_relu_smooth``).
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
    smooth_relu: float | None = None

    def __post_init__(self) -> None:
        if self.n_rounds < 1:
            raise ValueError(f"n_rounds must be at least 1, got {self.n_rounds}")
        if not 0.5 < self.target_accuracy <= 1.0:
            raise ValueError(f"target_accuracy is a fraction in (0.5, 1], got {self.target_accuracy}")
        if self.field_form not in FIELD_FORMS:
            raise ValueError(f"field_form must be one of {FIELD_FORMS}, got {self.field_form!r}")
        if self.smooth_relu is not None and not (0.0 < self.smooth_relu < float("inf")):
            raise ValueError(f"smooth_relu must be a positive beta or None, got {self.smooth_relu}")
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


FIELD_MODELS = ("factored", "scenario")


@dataclass(frozen=True)
class NlpPlanConfig:
    """Everything an NLP planner reads but its solver.

    field_model: where the collision term comes from (``dnfomp_nlp.collision_models``): "factored"
    (default), the cached map field and the shipped pair field (``factored``), nothing trained per plan
    once a map's field exists; or "scenario", the paper's per-plan field F(x, y, theta, t) trained on
    this scenario (``field``, ``train``), the faithful mode. Measured (scripts/bench_robustness.py,
    random_city seeds 0-9 and the 7 traffic cases, ipopt): factored 10/10 and 5/7 solved, scenario
    4/10 and 5/7 (its per-plan field errs by decimetres at street corners). nlp: how the problem is
    posed; loop: the rounds; weights: the loss weights (Table I; the sensitivity study varies them).
    """

    field_model: str = "factored"
    field: FieldConfig = NLP_FIELD
    train: TrainConfig = TrainConfig()
    factored: FactoredConfig = FactoredConfig()
    nlp: NlpConfig = NlpConfig()
    loop: LoopConfig = LoopConfig()
    weights: Weights = Weights()

    def __post_init__(self) -> None:
        if self.field_model not in FIELD_MODELS:
            raise ValueError(f"field_model must be one of {FIELD_MODELS}, got {self.field_model!r}")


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
    #: of solve_s, the seconds in the NLP's function evaluations by the solver's own clocks (IPOPT's
    #: through CasADi); NaN for a solver that does not clock them
    evaluation_s: float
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
    """What the rounds of one plan share (and what a later warm re-solve or replan continues from)."""

    config: NlpPlanConfig
    solver: Solver
    problem: Problem
    model: CollisionModel
    guarded: Any  # the scenario with the safety margin the rounds are accepted against
    seed: int
    nlp: Nlp | None = None  # the last NLP; its analytic part, export and solver instances are reused
    poses: np.ndarray | None = None  # the last solution (N, 4), on the plan's clock
    warm: dict | None = None  # the last solution's primal and multipliers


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


def _trust_radius(nlp: Nlp, loop: LoopConfig) -> np.ndarray:
    per_pose = [loop.trust_xy, loop.trust_xy, np.inf, loop.trust_t]
    return np.tile(per_pose, nlp.n_poses - 1)


def _at_trust_bound(nlp: Nlp, z: np.ndarray, tol: float = 1e-5) -> bool:
    """Does the solution sit on a trust-region bound (not a problem bound)? Then it may move further."""
    lo = (nlp.lbz > nlp.problem_lbz) & (z - nlp.lbz < tol)
    hi = (nlp.ubz < nlp.problem_ubz) & (nlp.ubz - z < tol)
    return bool(np.any(lo | hi))


def verify_on_clock(scenario, poses: np.ndarray, t0: float, clearances: bool = True) -> CollisionReport:
    """The exact check of plan poses (N, 4) whose clock starts at ``t0`` on the scenario's clock
    (clearances: see ``geometry.check_trajectory``)."""
    if t0 == 0.0:
        return check_trajectory(scenario, poses, clearances=clearances)
    shifted = np.array(poses, dtype=float)
    shifted[:, 3] += t0
    return check_trajectory(scenario, shifted, clearances=clearances)


def times_ok(poses: np.ndarray) -> bool:
    """Do the poses' times increase strictly? (A failed solve's best iterate may break the dt rows.)"""
    return bool(np.all(np.diff(np.asarray(poses)[:, 3]) > 0))


def disorder(poses: np.ndarray) -> CollisionReport:
    """The report of poses whose times do not increase: not a trajectory, so not collision-free."""
    i = int(np.argmax(np.diff(np.asarray(poses)[:, 3]) <= 0))
    x, y, th, t = (float(v) for v in poses[i + 1])
    first = {"index": i + 1, "segment": i, "t": t, "x": x, "y": y, "theta": th, "what": "time_order"}
    return CollisionReport(False, first, 0)


def solve_round(
    state: LoopState, z0: np.ndarray, index: int, timings: Timings, t_start: float
) -> RoundOutcome:
    """One round: the model prepares the NLP, a solve from ``z0`` inside the trust box (warm from the
    state's last solution when it has one), the exact check; updates ``state`` and ``timings``.
    t_start: perf_counter() when the plan started (for the trace's wall times)."""
    cfg = state.config
    t0 = time.perf_counter()
    one_off = state.model.one_off_seconds  # a first-time compile in the build is reported apart
    if state.nlp is None:
        state.nlp = state.model.build(state.problem, cfg)
        first = True
    else:
        first = False
    state.nlp = state.model.before_round(state.nlp, first)
    state.solver.prepare(state.nlp, state.warm is not None)
    nlp = state.nlp.with_trust_region(z0, _trust_radius(state.nlp, cfg.loop))
    timings.build += time.perf_counter() - t0 - (state.model.one_off_seconds - one_off)
    t0 = time.perf_counter()
    res = state.solver.solve(nlp, z0, state.warm)
    started = t0 - t_start
    timings.solve += time.perf_counter() - t0
    t0 = time.perf_counter()
    report = (  # the verdict and the first collision; the plan's clearances come with its verification
        verify_on_clock(state.guarded, res.poses, state.problem.t0, clearances=False)
        if times_ok(res.poses)
        else disorder(res.poses)
    )
    accuracy = state.model.accuracy(res.poses)
    timings.check += time.perf_counter() - t0
    state.poses, state.warm = res.poses, res.warm
    record = RoundRecord(
        round=index + 1,
        status=res.status.value,
        iterations=res.iterations,
        solve_s=res.seconds,
        evaluation_s=float(res.extra.get("evaluation_s", math.nan)),
        collision_free=report.collision_free,
        field_accuracy=accuracy,
        cost=trajectory_cost(res.poses, state.problem),
        at_trust_bound=_at_trust_bound(nlp, res.warm["x"]),
        first_collision=report.first_collision,
    )
    return RoundOutcome(record, res, report, started)


def _better(a: RoundOutcome | None, b: RoundOutcome) -> bool:
    """Is round b a better answer than a? Valid (converged and collision-free) first, then a trajectory
    at all (increasing times), then cost."""

    def rank(o: RoundOutcome) -> tuple:
        return o.valid, times_ok(o.result.poses), -o.record.cost

    return a is None or rank(b) > rank(a)


def run_rounds(
    state: LoopState, z0: np.ndarray, timings: Timings, max_rounds: int, t_start: float, budget_s: float
) -> tuple[RoundOutcome, list[RoundOutcome]]:
    """Rounds until one is valid, the model has nothing left to try, the budget is spent (s, not
    counting the model's one-offs: a first-time map field or compile) or ``max_rounds`` ran; the best
    and all of them."""
    best, outcomes = None, []
    one_off = state.model.one_off_seconds
    for r in range(max_rounds):
        out = solve_round(state, z0, r, timings, t_start)
        outcomes.append(out)
        if _better(best, out):
            best = out
        spent = time.perf_counter() - t_start - (state.model.one_off_seconds - one_off)
        if out.valid or spent > budget_s or r + 1 == max_rounds:
            break
        seconds = state.model.seconds
        adapted = state.model.adapt(out.result.poses, out.report)
        timings.field_training += state.model.seconds - seconds
        if not adapted:
            break
        z0 = out.result.warm["x"]
        if not state.config.loop.warm_resolve:
            state.warm = None
    return best, outcomes


def run_nlp_outer_loop(
    scenario, initial: Trajectory, seed: int, config: NlpPlanConfig, solver: Solver
) -> MethodOutput:
    """The rounds around an NLP solver with the configured collision model; see the module docstring.

    Returns the best round's trajectory (valid rounds first, then the lowest trajectory_cost).
    """
    loop = config.loop
    t_start = time.perf_counter()
    timings = Timings()
    problem = goal_on_branch(problem_from_scenario(scenario, initial.n), float(initial.theta[-1]))
    guarded = with_margin(scenario, loop.safety_margin)
    model = COLLISION_MODELS[config.field_model](scenario, guarded, initial.poses, config, seed)
    timings.field_training += model.seconds
    state = LoopState(config=config, solver=solver, problem=problem, model=model, guarded=guarded, seed=seed)
    budget = loop.time_budget_s + model.one_off_seconds  # a first-time map field does not eat the budget
    # (one-offs during the rounds, a first-time compile, are left out of the budget by run_rounds)
    best, outcomes = run_rounds(state, pack(initial.poses), timings, loop.n_rounds, t_start, budget)
    res = best.result
    state.poses, state.warm = res.poses, res.warm
    # no round gave increasing times: the plan handed back is the initial path, with the solver's status
    plan_poses = res.poses if times_ok(res.poses) else initial.poses
    trace = [
        dict(row, wall_s=out.started_s + row.get("wall_s", float("nan")), round=float(out.record.round - 1))
        for out in outcomes
        for row in out.result.trace
    ]
    extra = {
        "warm_state": state,
        "field_model": model.name,
        "field_accuracy": best.record.field_accuracy,
        "best_round": best.record.round,
        "rounds": [o.record.as_dict() for o in outcomes],
        "solver": solver.name,
    }
    out_timings = {**timings.as_dict(), **model.one_off_timings()}
    return MethodOutput(
        trajectory=Trajectory.from_poses(plan_poses),
        status=res.status,
        iterations=sum(o.record.iterations for o in outcomes),
        objective=res.objective,
        timings=out_timings,
        trace=trace,
        rounds=len(outcomes),
        field=model.field,
        message=f"{solver.name}: {res.message}; best round {best.record.round} of {len(outcomes)}",
        extra=extra,
    )


def ipopt_solver(config: IpoptPlanConfig) -> Solver:
    """IPOPT for the outer loop."""
    opts = config.solver

    def solve_fn(nlp: Nlp, z0: np.ndarray, warm: dict | None) -> SolveResult:
        return ipopt.solve(nlp, z0, opts, warm=warm)

    def prepare_fn(nlp: Nlp, warm: bool) -> None:
        ipopt.prepare(nlp, opts, warm)

    return Solver("ipopt", solve_fn, prepare_fn)


#: the NLP methods' solvers by method name (``dnfomp_nlp.Planner`` replans with them)
NLP_SOLVERS: dict[str, Callable[[Any], Solver]] = {"ipopt": ipopt_solver}


@register_method(
    "ipopt",
    IpoptPlanConfig,
    "DNFOMP as an NLP: IPOPT (MUMPS, exact Hessian), non-holonomic and speed constraints with IPOPT's "
    "multipliers, neural collision penalty: a cached map field and the shipped pair field at the cars' "
    "known poses (default), or the paper's per-plan field refined around each solution",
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
    The collision model follows the new world (the scenario field: a copy refined on the new labels;
    the factored field: new obstacle parameters), and the same NLP and solver instance solve warm from
    the previous solution and multipliers; as in the outer loop, a collision starts another round, at
    most ``max_rounds``. The returned state chains. Timings in s: field_training, build, solve, check,
    verification, total.
    """
    state = previous if isinstance(previous, LoopState) else getattr(previous, "extra", {}).get("warm_state")
    if state is None:
        raise ValueError("previous must be a LoopState or the result of an NLP method (extra['warm_state'])")
    if max_rounds < 1:
        raise ValueError(f"max_rounds must be at least 1, got {max_rounds}")
    loop = state.config.loop
    if refine_steps is not None:
        loop = dataclasses.replace(loop, replan_refine_steps=int(refine_steps))
    t_start = time.perf_counter()
    timings = Timings()
    guarded = with_margin(scenario, loop.safety_margin)
    model = state.model.fork()
    model.config = dataclasses.replace(state.config, loop=loop)
    keeps_nlp = model.retarget(scenario, guarded, state.poses)
    timings.field_training += model.seconds
    new = dataclasses.replace(state, model=model, guarded=guarded, nlp=state.nlp if keeps_nlp else None)
    best, outcomes = run_rounds(
        new, new.nlp.pack(state.poses) if new.nlp else pack(state.poses), timings, max_rounds, t_start, np.inf
    )
    res = best.result
    new.poses, new.warm = res.poses, res.warm
    t0 = time.perf_counter()
    poses = res.poses if times_ok(res.poses) else state.poses  # no trajectory at all: keep the last one
    report = best.report if guarded is scenario else verify_on_clock(scenario, poses, new.problem.t0)
    out = timings.as_dict()
    out["verification"] = time.perf_counter() - t0
    out["total"] = time.perf_counter() - t_start
    return WarmResolve(
        trajectory=Trajectory.from_poses(poses),
        status=res.status,
        iterations=sum(o.record.iterations for o in outcomes),
        collision_free=bool(report.collision_free and times_ok(res.poses)),
        timings=out,
        result=res,
        state=new,
        rounds=[o.record.as_dict() for o in outcomes],
    )
