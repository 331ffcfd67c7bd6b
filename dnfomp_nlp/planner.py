"""``Planner``: plan once, then replan warm as the car drives on and the world changes.

    planner = dnfomp_nlp.Planner("crossing", method="ipopt", seed=0)
    first = planner.plan()                      # a PlanResult, like dnfomp_nlp.plan()
    later = planner.replan(t0=1.0)              # 1 s later, from where the plan says the car is
    moved = planner.replan(moving_obstacles=new_predictions)

A replan keeps the NLP (one expression graph per structure: the start, goal, start speed, the start
time ``t0`` and, with the factored field, the obstacles' trajectories are NLP parameters), the
solver instance and the collision model, and solves warm from the previous solution: its
remainder after ``t0``, re-timed to start at 0 and resampled to the same number of poses. Every
replan is verified like every plan (exact geometry on the scenario's clock, the goal region).

Clocks: ``t0`` and the returned trajectories are on the scenario's clock (the first plan starts at 0;
a replan from ``t0`` returns poses whose times start at ``t0``); ``moving_obstacles`` too.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from dnfomp_nlp.planners_nlp import (
    NLP_SOLVERS,
    LoopState,
    Timings,
    run_rounds,
    times_ok,
    verify_on_clock,
    with_margin,
)
from dnfomp_nlp.planning import PlanResult, _check_args, make_config, plan, verified_result
from dnfomp_nlp.registry import MethodOutput
from dnfomp_nlp.scenario import MovingObstacle, Scenario, problem_from_scenario
from dnfomp_nlp.trajectory import Trajectory
from formulations.problem import goal_on_branch

#: rounds of a replan (each a warm solve; a colliding one adapts the collision model and solves again)
REPLAN_ROUNDS = 3


def _pose_and_speed(traj: Trajectory, tau: float) -> tuple[tuple[float, float, float], float]:
    """The pose (x, y, theta) at time ``tau`` of ``traj`` (its own clock) and the speed there (m/s)."""
    pose = traj.at(np.array([tau]))[0]
    i = int(np.clip(np.searchsorted(traj.t, tau, side="right") - 1, 0, traj.n - 2))
    return (float(pose[0]), float(pose[1]), float(pose[2])), float(traj.speeds[i])


def _remainder(traj: Trajectory, tau: float, start: tuple[float, float, float], n: int) -> Trajectory:
    """The part of ``traj`` after ``tau`` from ``start``, on a clock starting at 0, ``n`` poses."""
    rest = traj.poses[traj.t > tau + 1e-9]
    if rest.shape[0] < 1:
        raise ValueError(f"the plan ends at {traj.t[-1]:.2f} s: nothing is left to replan after {tau:.2f} s")
    head = np.array([[*start, tau]])
    poses = np.concatenate([head, rest], axis=0)
    poses[:, 3] -= tau
    if poses.shape[0] < 2 or poses[-1, 3] <= 1e-6:
        raise ValueError("nothing is left to replan: the plan has reached its goal")
    return Trajectory.from_poses(poses).respaced_arclength(n)


def _check_start(start: Any) -> tuple[tuple[float, float, float], float | None]:
    values = list(start)
    if len(values) not in (3, 4) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in values
    ):
        raise TypeError(f"start must be (x, y, theta) or (x, y, theta, v) numbers, got {start!r}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"start must be finite, got {start!r}")
    v = float(values[3]) if len(values) == 4 else None
    if v is not None and v < 0:
        raise ValueError(f"start speed must be >= 0 m/s, got {v}")
    return (float(values[0]), float(values[1]), float(values[2])), v


class Planner:
    """A planner that keeps its NLP, solver and collision model between plans (see the module docstring).

    scenario: a Scenario, a built-in name or a file. method: an NLP method ("ipopt" or "sqp_osqp")
    for replanning; any registered method can ``plan()``. options: the method's config tree (as for
    ``dnfomp_nlp.plan``), e.g. ``field_model="factored"``.
    """

    def __init__(
        self,
        scenario: Scenario | str,
        method: str = "ipopt",
        seed: int = 0,
        n_poses: int = 100,
        **options: Any,
    ) -> None:
        self.scenario = _check_args(scenario, seed, n_poses, None)
        self.config = make_config(method, options)
        self.method, self.seed, self.n_poses, self.options = method, int(seed), int(n_poses), dict(options)
        self.t0 = 0.0
        self.last: PlanResult | None = None
        self._state: LoopState | None = None

    def plan(self) -> PlanResult:
        """The first plan from the scenario's start (t = 0); resets the planner."""
        result = plan(self.scenario, self.method, self.seed, self.n_poses, **self.options)
        self.t0, self.last = 0.0, result
        self._state = result.extra.get("warm_state")
        return result

    def replan(
        self,
        start: Any = None,
        t0: float | None = None,
        moving_obstacles: tuple[MovingObstacle, ...] | list | None = None,
    ) -> PlanResult:
        """Re-solve warm from the last plan.

        t0: the new start's time on the scenario clock (s; default: the last plan's start time);
        start: (x, y, theta[, v]) there (default: where the last plan is at ``t0``, at its speed);
        moving_obstacles: new predictions on the scenario clock (default: unchanged). Returns a
        PlanResult on the scenario clock (times from ``t0``), verified like every plan.
        """
        if self._state is None or self.last is None:
            raise ValueError("replan() needs a plan first: call plan()")
        if self.method not in NLP_SOLVERS:
            raise ValueError(f"method {self.method!r} cannot replan warm; use one of {sorted(NLP_SOLVERS)}")
        t_start = time.perf_counter()
        t_new = self.t0 if t0 is None else float(t0)
        if not math.isfinite(t_new) or t_new < self.t0:
            raise ValueError(f"t0 must be a time >= the last plan's start {self.t0} s, got {t0!r}")
        scenario = self.scenario
        if moving_obstacles is not None:
            obstacles = tuple(moving_obstacles)
            if not all(isinstance(m, MovingObstacle) for m in obstacles):
                raise TypeError("moving_obstacles must be MovingObstacle instances")
            scenario = scenario.with_moving_obstacles(obstacles)
        own = Trajectory(
            self.last.trajectory.x,
            self.last.trajectory.y,
            self.last.trajectory.theta,
            self.last.trajectory.t - self.t0,
        )  # the last plan on its own clock
        tau = t_new - self.t0
        given = None if start is None else _check_start(start)
        pose, speed = _pose_and_speed(own, tau)  # where the last plan is at tau
        if given is not None:
            (gx, gy, gtheta), given_speed = given
            # a heading given on another branch (a simulator's wrapped angle): the same pose, moved by
            # whole turns onto the plan's branch, so that the warm start's headings stay continuous
            pose = (gx, gy, pose[2] + math.remainder(gtheta - pose[2], 2 * math.pi))
            speed = given_speed
        state = self._state
        guess = _remainder(own, tau, pose, self.n_poses)
        problem = goal_on_branch(
            problem_from_scenario(scenario, self.n_poses, start=pose, start_speed=speed, t0=t_new),
            float(guess.theta[-1]),
        )
        timings = Timings()
        loop = state.config.loop
        guarded = with_margin(scenario, loop.safety_margin)
        model = state.model.fork()  # the last plan's model stays as it was
        keeps_nlp = True
        if moving_obstacles is not None or tau > 0:
            seconds = model.seconds
            keeps_nlp = (
                model.retarget(scenario, guarded, guess.poses) if moving_obstacles is not None else True
            )
            timings.field_training += model.seconds - seconds
        nlp = state.nlp.with_problem(problem) if keeps_nlp and state.nlp is not None else None
        # the previous multipliers: the resampled remainder keeps the constraint layout, and starting
        # from them took a median 13.5 IPOPT iterations against 18 from the primal alone (24 replans of
        # the built-ins at t0 = 0.1 .. 2 s, crossing/downtown/overpass seed 0)
        warm = state.warm
        new = dataclasses.replace(state, problem=problem, guarded=guarded, nlp=nlp, warm=warm, model=model)
        best, outcomes = run_rounds(
            new, guess.poses[1:].reshape(-1), timings, REPLAN_ROUNDS, t_start, math.inf
        )
        res = best.result
        new.poses, new.warm = res.poses, res.warm
        poses = np.array(res.poses if times_ok(res.poses) else guess.poses)  # no trajectory: the guess
        poses[:, 3] += t_new
        out = MethodOutput(
            trajectory=Trajectory.from_poses(poses),
            status=res.status,
            iterations=sum(o.record.iterations for o in outcomes),
            objective=res.objective,
            timings={**timings.as_dict(), **model.one_off_timings()},  # a first-time compile
            trace=res.trace,
            rounds=len(outcomes),
            field=model.field,
            message=f"replan at t0 = {t_new:.2f} s: {res.message}",
            extra={
                "warm_state": new,
                "t0": t_new,
                "rounds": [o.record.as_dict() for o in outcomes],
                "warm_duals": warm is not None,
                "field_model": model.name,
            },
        )
        guess_abs = Trajectory(guess.x, guess.y, guess.theta, guess.t + t_new)
        result = verified_result(
            scenario, self.method, self.seed, guess_abs, out, self.config, {}, t_start, problem=problem
        )
        self.t0, self.last, self._state, self.scenario = t_new, result, new, scenario
        return result


__all__ = ["Planner", "REPLAN_ROUNDS", "verify_on_clock"]
