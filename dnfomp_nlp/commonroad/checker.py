"""CommonRoad's solution checker, part by part, as a JSON-able verdict.

``commonroad_dc.feasibility.solution_checker.valid_solution`` (commonroad-drivability-checker
2025.4; the check of CommonRoad's benchmark) accepts a solution when all of these hold:

1. ``solved_all_problems``: the solution has a trajectory for every planning problem of the file.
2. ``goal_reached``: some state of the trajectory is in the goal region (``PlanningProblem.goal_reached``:
   position set, time-step interval, orientation and velocity intervals where given).
3. ``starts_at_correct_state``: the first state equals the initial state in every attribute both
   have (time step, position, orientation with ``atol`` 0.1; velocity with ``atol`` 2.0).
4. ``obstacle_collision``: at every time step of the trajectory the vehicle rectangle (l x w, centred
   at the state position, with its orientation) misses every obstacle's occupancy at that step
   (a dynamic obstacle exists from its initial to its last predicted time step).
5. ``boundary_collision``: at every time step the rectangle misses the road boundary: triangles
   that fill the area between the lanelets' outer bounds (and the start edges of lanelets without
   predecessor; lanelet ends without successor stay open) and a hull about 1 m outside them. A start
   footprint that reaches behind the first lanelet's start edge (ZAM-Ramp-1_1-T-1) is rejected here.
6. ``ego_collision``: the ego vehicles of several planning problems do not collide.
7. ``solution_feasible``: for a state trajectory, ``trajectory_feasibility``: each transition is
   reproduced by an input within the bounds (see ``solution``; 0.02 m, 0.03 rad).

Only the time steps are checked, not the motion between them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dnfomp_nlp.commonroad._compat import quietly, rect_polygon, shapely_of

PARTS = ("all_problems_solved", "goal", "initial_state", "obstacle_collision", "road_boundary",
         "ego_collision", "feasibility")  # fmt: skip


def checker_available() -> tuple[bool, str]:
    """(True, "") when commonroad-drivability-checker imports, else (False, why)."""
    try:
        import commonroad_dc.feasibility.solution_checker  # noqa: F401
    except Exception as err:  # noqa: BLE001  (an ImportError, or a commonroad-io it does not fit)
        return False, f"commonroad-drivability-checker is not importable ({type(err).__name__}: {err})"
    return True, ""


def _read_solution(solution):
    from commonroad.common.solution import CommonRoadSolutionReader, Solution

    if isinstance(solution, Solution):
        return solution
    path = Path(solution)
    if not path.is_file():
        raise ValueError(f"solution file {path} does not exist")
    try:
        return CommonRoadSolutionReader.open(str(path))
    except Exception as err:  # noqa: BLE001
        raise ValueError(
            f"{path} is not a readable CommonRoad solution ({type(err).__name__}: {err})"
        ) from None


def _message(err: BaseException) -> str:
    text = str(err).strip() or type(err).__name__
    cause = err.__cause__
    if cause is not None and str(cause).strip():
        text += f" (cause: {type(cause).__name__}: {str(cause).strip().splitlines()[0]})"
    return " ".join(text.split())


def _goal_detail(problem, trajectory) -> str:
    """Which goal conditions the trajectory's states meet (the checker only says 'not reached')."""
    states = trajectory.state_list
    goal = problem.goal
    parts = []
    for gs in goal.state_list:
        tsi = getattr(gs, "time_step", None)
        in_time = [s for s in states if tsi is None or tsi.contains(s.time_step)]
        pos = getattr(gs, "position", None)
        ok_pos = [s for s in in_time if pos is None or pos.contains_point(np.asarray(s.position))]
        o = getattr(gs, "orientation", None)
        ok_or = [s for s in ok_pos if o is None or o.contains(s.orientation)]
        v = getattr(gs, "velocity", None)
        ok_v = [s for s in ok_or if v is None or v.contains(s.velocity)]
        last = states[-1]
        parts.append(
            f"states in the time window {_iv(tsi)}: {len(in_time)}, of them in the position set: "
            f"{len(ok_pos)}, "
            f"with orientation in {_iv(o)}: {len(ok_or)}, with velocity in {_iv(v)}: {len(ok_v)}; last state "
            f"k={last.time_step} at ({last.position[0]:.2f}, {last.position[1]:.2f}), "
            f"orientation {last.orientation:.3f}, velocity {last.velocity:.2f}"
        )
    return " | ".join(parts)


def _iv(interval) -> str:
    if interval is None:
        return "any"
    return f"[{float(interval.start):.4g}, {float(interval.end):.4g}]"


def _collision_detail(scenario, trajectory, vehicle, boundary_checker=None) -> str:
    """First time step at which the vehicle rectangle hits an obstacle (with its id) or the road
    boundary (``boundary_checker``: a pycrcc CollisionChecker of the boundary)."""
    length, width = vehicle.shape.length, vehicle.shape.width
    for s in trajectory.state_list:
        x, y = (float(c) for c in s.position)
        if boundary_checker is not None:
            from commonroad_dc.pycrcc import RectOBB

            obb = RectOBB(0.5 * length, 0.5 * width, float(s.orientation), x, y)
            if boundary_checker.collide(obb):
                return (
                    f"time step {s.time_step}: the vehicle at ({x:.2f}, {y:.2f}) overlaps the road boundary"
                )
            continue
        ego = rect_polygon(x, y, length, width, float(s.orientation))
        for obstacle in scenario.obstacles:
            occ = obstacle.occupancy_at_time(s.time_step)
            if occ is not None and shapely_of(occ).intersects(ego):
                return (
                    f"time step {s.time_step}: the vehicle at ({x:.2f}, {y:.2f}) overlaps obstacle "
                    f"{obstacle.obstacle_id}"
                )
    return ""


def check_solution(solution, scenario_path) -> dict:
    """CommonRoad's verdict on a solution, part by part.

    solution: a solution file (or a commonroad-io ``Solution``); scenario_path: its scenario file.
    Returns a JSON-able dict: ``available`` (False when the drivability checker does not import;
    then ``accepted`` is None and ``reason`` says why), ``accepted`` (bool: ``valid_solution``'s
    verdict), ``failed`` (names of the failed parts, in ``PARTS`` order), ``parts`` ({name: {"ok":
    bool, "message": str}} with the checker's exception message, plus a ``detail`` of ours for
    goal, collision and boundary failures), ``planned_problem_ok`` (every part but
    ``all_problems_solved`` passed), ``infeasible_step`` (the first time step whose transition the
    feasibility check rejected, or None) and ``reason`` (the first failure as one line).
    """
    ok, why = checker_available()
    if not ok:
        return {
            "available": False,
            "accepted": None,
            "failed": [],
            "parts": {},
            "planned_problem_ok": None,
            "infeasible_step": None,
            "reason": why,
        }
    from commonroad_dc.feasibility import solution_checker as sc
    from commonroad_dc.feasibility.vehicle_dynamics import VehicleDynamics

    from dnfomp_nlp.commonroad.loader import read_commonroad

    scenario, problems = read_commonroad(scenario_path)
    sol = _read_solution(solution)
    parts: dict[str, dict] = {}
    infeasible_step = None

    def run(name: str, fn, passed) -> None:
        try:
            out = quietly(fn)
            parts[name] = {
                "ok": bool(passed(out)),
                "message": "" if passed(out) else f"{name} check returned {out!r}",
            }
        except Exception as err:  # noqa: BLE001  (the checker signals a failed part by raising)
            parts[name] = {"ok": False, "message": _message(err)}

    run("all_problems_solved", lambda: sc.solved_all_problems(problems, sol), bool)
    run("goal", lambda: sc.goal_reached(scenario, problems, sol), bool)
    run("initial_state", lambda: sc.starts_at_correct_state(sol, problems), bool)
    run("obstacle_collision", lambda: sc.obstacle_collision(scenario, problems, sol), lambda r: r is False)
    run("road_boundary", lambda: sc.boundary_collision(scenario, problems, sol), lambda r: r is False)
    run("ego_collision", lambda: sc.ego_collision(scenario, problems, sol), lambda r: r is False)

    feasible = {}
    try:
        feasible = quietly(sc.solution_feasible, sol, scenario.dt, problems)
        bad = [pid for pid, r in feasible.items() if not r[0]]
        parts["feasibility"] = {
            "ok": not bad,
            "message": "" if not bad else f"infeasible trajectory for planning problem(s) {bad}",
        }
    except Exception as err:  # noqa: BLE001
        parts["feasibility"] = {"ok": False, "message": _message(err)}
    for pps in sol.planning_problem_solutions:
        res = feasible.get(pps.planning_problem_id)
        if res is not None and not res[0]:
            inputs = res[1].state_list
            infeasible_step = int(inputs[-1].time_step) if inputs else int(pps.trajectory.initial_time_step)
            parts["feasibility"]["message"] += (
                f"; the transition from time step {infeasible_step} to "
                f"{infeasible_step + 1} is not reproduced by any input in the bounds"
            )

    for pps in sol.planning_problem_solutions:
        problem = problems.planning_problem_dict.get(pps.planning_problem_id)
        if problem is None:
            continue
        if not parts["goal"]["ok"]:
            parts["goal"]["detail"] = _goal_detail(problem, pps.trajectory)
        vehicle = VehicleDynamics.from_model(pps.vehicle_model, pps.vehicle_type)
        if not parts["obstacle_collision"]["ok"]:
            parts["obstacle_collision"]["detail"] = _collision_detail(scenario, pps.trajectory, vehicle)
        if not parts["road_boundary"]["ok"]:
            checker = quietly(sc._construct_boundary_checker, scenario)
            parts["road_boundary"]["detail"] = _collision_detail(scenario, pps.trajectory, vehicle, checker)

    failed = [p for p in PARTS if p in parts and not parts[p]["ok"]]
    if failed:
        accepted = False  # valid_solution runs these same functions and would raise on the first
    else:
        try:
            accepted = bool(quietly(sc.valid_solution, scenario, problems, sol)[0])
        except Exception as err:  # noqa: BLE001
            accepted = False
            failed = ["valid_solution"]
            parts["valid_solution"] = {"ok": False, "message": _message(err)}
    first = failed[0] if failed else ""
    reason = (
        ""
        if not failed
        else f"{first}: {parts[first]['message']}"
        + (f" [{parts[first]['detail']}]" if parts[first].get("detail") else "")
    )
    return {
        "available": True,
        "accepted": accepted,
        "failed": failed,
        "parts": parts,
        "planned_problem_ok": all(parts[p]["ok"] for p in PARTS if p != "all_problems_solved"),
        "infeasible_step": infeasible_step,
        "reason": reason,
    }


#: the parts a solution holding only the recorded initial state can fail that every solution fails
#: too (each solution starts with that state): the state's footprint hits an obstacle or the road
#: boundary at its time step
START_PARTS = ("obstacle_collision", "road_boundary")


def check_initial_state(scenario_path, vehicle_type: int = 2, planning_problem_id: int | None = None) -> dict:
    """CommonRoad's verdict on the recorded initial state alone: the ceiling of any planner.

    A KS solution whose trajectory is the initial state only (its position, orientation, velocity,
    steering angle 0, at its time step) is judged by :func:`check_solution`. Its goal and
    feasibility parts fail by construction; its ``obstacle_collision`` and ``road_boundary`` parts
    (``START_PARTS``) are the ones every solution of this problem shares, since each starts with
    that state. Returns ``check_solution``'s dict plus ``start_ok`` (bool, None without the
    checker: no part of ``START_PARTS`` failed) and ``start_failed`` (those that did).
    vehicle_type: 1, 2 or 3 (CommonRoad's vehicle types); planning_problem_id: default the first.
    """
    from dnfomp_nlp.commonroad.vehicle import VEHICLE_TYPES, check_vehicle_type

    vehicle_type = check_vehicle_type(vehicle_type)
    ok, why = checker_available()
    if not ok:
        return {**check_solution(None, scenario_path), "start_ok": None, "start_failed": []}
    from commonroad.common.solution import (
        CostFunction,
        PlanningProblemSolution,
        Solution,
        VehicleModel,
        VehicleType,
    )
    from commonroad.scenario.state import KSState
    from commonroad.scenario.trajectory import Trajectory as CrTrajectory

    from dnfomp_nlp.commonroad.loader import _select_problem, read_commonroad

    scenario, problems = read_commonroad(scenario_path)
    problem, _ = _select_problem(problems, planning_problem_id, scenario_path)
    s0 = problem.initial_state
    k0 = int(s0.time_step)
    state = KSState(time_step=k0, position=np.asarray(s0.position, dtype=float), steering_angle=0.0,
                    velocity=float(s0.velocity), orientation=float(s0.orientation))
    pps = PlanningProblemSolution(problem.planning_problem_id, VehicleModel.KS,
                                  VehicleType[VEHICLE_TYPES[vehicle_type]], CostFunction.JB1,
                                  CrTrajectory(k0, [state]))
    verdict = check_solution(Solution(scenario.scenario_id, [pps]), scenario_path)
    failed = [p for p in START_PARTS if not verdict["parts"][p]["ok"]]
    return {**verdict, "start_ok": not failed, "start_failed": failed}


def verdict_summary(verdict: dict) -> str:
    """One line: 'accepted', 'no checker (...)' or 'rejected: <part>, <part>'."""
    if not verdict.get("available"):
        return f"no checker ({verdict.get('reason', '')})"
    if verdict["accepted"]:
        return "accepted"
    return "rejected: " + ", ".join(verdict["failed"])


__all__ = ["PARTS", "START_PARTS", "check_initial_state", "check_solution", "checker_available",
           "verdict_summary"]
