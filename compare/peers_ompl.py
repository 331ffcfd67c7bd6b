"""An optional peer no one here wrote: OMPL's sampling-based planners (``pip install '.[peers]'``).

The method ``ompl`` plans a geometric path in OMPL's SE(2) car spaces (Dubins: forward only, or
Reeds-Shepp: forward and reverse, both with the ego's minimum turning radius 1 / max_curvature)
with an asymptotically optimal planner (BIT* by default; RRT*, Informed RRT*, or plain RRT),
shortest path length as the objective. The state validity checker is the exact ground truth of the static map
(``geometry.collision_mask`` with the moving obstacles left out); OMPL's motion validator checks
poses along each edge at ``check_resolution`` of the space's extent.

What it ignores, by construction: the moving obstacles and time. The path is timed afterwards at
the constant desired speed (``Trajectory.with_times_at_speed``) and then verified and scored by
``plan()`` like every other method, so a collision with the moving car shows in the table.

:func:`register` adds ``ompl`` to ``dnfomp_nlp.registry.METHODS`` when the bindings import
(``AVAILABLE`` says whether they did); :func:`compare.peers.register_peers` calls it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from dnfomp_nlp.geometry import collision_mask
from dnfomp_nlp.registry import METHODS, MethodOutput, register_method
from dnfomp_nlp.trajectory import Trajectory
from formulations.se2 import cumulative_arclength, wrap_angle
from formulations.status import Status

try:
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    AVAILABLE = True
except ImportError:  # the optional extra is not installed
    AVAILABLE = False

#: planner name -> OMPL geometric planner class name (looked up on ``ompl.geometric``)
PLANNERS = {"rrtstar": "RRTstar", "informed_rrtstar": "InformedRRTstar", "bitstar": "BITstar", "rrt": "RRT"}
#: space name -> OMPL state space class name (constructed with the turning radius in m)
SPACES = {"dubins": "DubinsStateSpace", "reedsshepp": "ReedsSheppStateSpace"}


@dataclass(frozen=True)
class OmplConfig:
    """Settings of the OMPL peer.

    planner: a key of ``PLANNERS``; BIT* by default because RRT* and Informed RRT* assume a symmetric
    distance, which the Dubins space is not (OMPL warns; use them with "reedsshepp").
    space: a key of ``SPACES`` ("dubins" never reverses, as the
    other methods; "reedsshepp" may, which shows as cusps). time_limit: planning time in s, spent in
    ``slices`` equal parts so that the best path length can be traced over time (the anytime planners
    keep improving between slices). check_resolution: edge collision-check step as a fraction of the
    space's maximum extent. simplify: run OMPL's path simplifier (shortcutting) on the result.
    """

    planner: str = "bitstar"
    space: str = "dubins"
    time_limit: float = 5.0
    slices: int = 10
    check_resolution: float = 0.002
    simplify: bool = True

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ValueError(f"planner must be one of {sorted(PLANNERS)}, got {self.planner!r}")
        if self.space not in SPACES:
            raise ValueError(f"space must be one of {sorted(SPACES)}, got {self.space!r}")
        if not (math.isfinite(self.time_limit) and self.time_limit > 0):
            raise ValueError(f"time_limit must be a positive number of seconds, got {self.time_limit}")
        if int(self.slices) != self.slices or self.slices < 1:
            raise ValueError(f"slices must be a positive integer, got {self.slices}")
        if not (0 < self.check_resolution < 1):
            raise ValueError(f"check_resolution must be in (0, 1), got {self.check_resolution}")


def describe(config: OmplConfig = OmplConfig()) -> str:
    """A truthful one-line label of what the peer does and ignores."""
    return (f"OMPL {PLANNERS[config.planner]} in a {SPACES[config.space]} (min turning radius "
            "1/max_curvature), shortest path on the static map only: ignores the moving car and time; "
            "timed at the desired speed")


def _path_array(path) -> np.ndarray:
    """(K, 3) x, y, theta of an OMPL PathGeometric over SE(2)."""
    return np.array([[s.getX(), s.getY(), s.getYaw()] for s in path.getStates()], dtype=float)


def _timed(xyth: np.ndarray, speed: float, n: int) -> Trajectory:
    """``n`` poses evenly spaced along the path, timed at constant ``speed`` (m/s).

    Repeated positions (a Reeds-Shepp cusp) are merged first; start and goal differ, so two remain.
    """
    keep = np.concatenate([[True], np.hypot(np.diff(xyth[:, 0]), np.diff(xyth[:, 1])) > 1e-9])
    p = xyth[keep]
    s = cumulative_arclength(p[:, 0], p[:, 1])
    return Trajectory(p[:, 0], p[:, 1], p[:, 2], s / speed).respaced_arclength(n)


def _setup(scenario, config: OmplConfig):
    space = getattr(ob, SPACES[config.space])(1.0 / scenario.ego.max_curvature)
    xmin, ymin, xmax, ymax = scenario.bounds
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(0, xmin)
    bounds.setHigh(0, xmax)
    bounds.setLow(1, ymin)
    bounds.setHigh(1, ymax)
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)

    def valid(state) -> bool:
        pose = np.array([[state.getX(), state.getY(), state.getYaw(), 0.0]])
        return not bool(collision_mask(scenario, pose, include_moving=False)[0])

    ss.setStateValidityChecker(valid)
    start, goal = space.allocState(), space.allocState()
    for st, pose in ((start, scenario.start), (goal, scenario.goal)):
        st.setX(pose.x)
        st.setY(pose.y)
        st.setYaw(float(wrap_angle(pose.theta)))  # SO(2) bounds are [-pi, pi); pi itself is "invalid"
    ss.setStartAndGoalStates(start, goal)
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(config.check_resolution)
    ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    ss.setPlanner(getattr(og, PLANNERS[config.planner])(si))
    ss.setup()
    return ss


def run_ompl(scenario, initial: Trajectory, seed: int, config: OmplConfig) -> MethodOutput:
    """Plan with OMPL on the static map; the result has ``initial.n`` poses timed at the desired speed.

    Without an exact solution in ``time_limit`` the status is FAILED and the trajectory is the
    approximate path when OMPL has one, else the A* start (``initial``), as the message says.
    """
    ou.setLogLevel(ou.LOG_NONE)
    ou.RNG.setSeed(int(seed) + 1)  # OMPL treats seed 0 as "pick one"; wall-clock limits still make runs vary
    t0 = time.perf_counter()
    ss = _setup(scenario, config)
    t_build = time.perf_counter() - t0
    trace, t_solve = [], time.perf_counter()
    for k in range(int(config.slices)):
        ss.solve(config.time_limit / config.slices)
        if ss.haveSolutionPath():
            trace.append({"iter": k + 1, "wall_s": time.perf_counter() - t0,
                          # path length (m) is not the other methods' loss: kept apart from "objective"
                          "objective": math.nan, "path_length": float(ss.getSolutionPath().length()),
                          "violation": math.nan,
                          "exact": float(ss.haveExactSolutionPath())})
    exact = bool(ss.haveExactSolutionPath())
    if ss.haveSolutionPath() and exact and config.simplify:
        ss.simplifySolution(0.1 * config.time_limit)
    seconds = time.perf_counter() - t_solve
    if ss.haveSolutionPath():
        path = ss.getSolutionPath()
        path.interpolate(4 * int(initial.n))
        traj = _timed(_path_array(path), scenario.ego.desired_speed, int(initial.n))
        length = float(path.length())
        message = (f"{PLANNERS[config.planner]}: exact solution, {length:.1f} m" if exact
                   else f"{PLANNERS[config.planner]}: only an approximate path (goal not reached)")
    else:
        traj, length = initial, math.nan
        message = f"{PLANNERS[config.planner]}: no path in {config.time_limit} s; trajectory is the A* start"
    return MethodOutput(
        trajectory=traj,
        status=Status.SOLVED if exact else Status.FAILED,
        iterations=len(trace),
        objective=length,
        timings={"field_training": 0.0, "build": t_build, "solve": seconds},
        trace=trace,
        rounds=1,
        message=message + "; ignores the moving car",
        extra={"planner": PLANNERS[config.planner], "space": SPACES[config.space]},
    )


def register() -> bool:
    """Add the method ``ompl`` to ``dnfomp_nlp.registry.METHODS`` when the bindings import.

    Called by :func:`compare.peers.register_peers`; importing this module registers nothing.
    Idempotent. Returns whether ``ompl`` is registered.
    """
    if AVAILABLE and "ompl" not in METHODS:
        register_method("ompl", OmplConfig, describe())(run_ompl)
    return "ompl" in METHODS
