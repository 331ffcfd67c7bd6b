"""dnfomp-nlp: DNFOMP motion planning among moving obstacles, posed as a nonlinear program.

The public face of the project::

    import dnfomp_nlp
    result = dnfomp_nlp.plan("crossing", method="ipopt", seed=0)
    result.status, result.collision_free, result.timings, result.metrics

    planner = dnfomp_nlp.Planner("crossing", method="ipopt")   # plan, then replan warm
    planner.plan(); planner.replan(t0=1.0)

Methods (``dnfomp_nlp.METHODS``): ``ipopt`` and ``sqp_osqp`` (the NLP), ``adam`` (the paper's
optimiser, DNFOMP), ``nfomp`` (its static baseline), ``replan`` (continuous replanning); the optional
peers (``ompl``, ...) after ``compare.peers.register_peers()``.

The names below load on first use, so ``import dnfomp_nlp`` imports neither torch nor CasADi.
torch runs on one thread (set when torch loads); ``DNFOMP_TORCH_THREADS=N`` in the environment
changes that (see ``field.threads``).
"""

from __future__ import annotations

import importlib
from typing import Any

from field.threads import apply_default_threads

#: public name -> the submodule that defines it
_LAZY = {
    "astar_trajectory": "dnfomp_nlp.astar",
    "initial_trajectory": "dnfomp_nlp.initial_path",
    "InitialPathConfig": "dnfomp_nlp.initial_path",
    "time_profile": "dnfomp_nlp.initial_path",
    "TRAFFIC_CASES": "dnfomp_nlp.traffic",
    "CollisionReport": "dnfomp_nlp.geometry",
    "check_trajectory": "dnfomp_nlp.geometry",
    "collision_mask": "dnfomp_nlp.geometry",
    "path_metrics": "dnfomp_nlp.metrics",
    "PlanResult": "dnfomp_nlp.planning",
    "plan": "dnfomp_nlp.planning",
    "Planner": "dnfomp_nlp.planner",
    "GoalRegion": "dnfomp_nlp.scenario",
    "check_scenario": "dnfomp_nlp.geometry",
    "EgoSpec": "dnfomp_nlp.scenario",
    "MovingObstacle": "dnfomp_nlp.scenario",
    "Scenario": "dnfomp_nlp.scenario",
    "StartGoalPose": "dnfomp_nlp.scenario",
    "load_scenario": "dnfomp_nlp.scenario",
    "problem_from_scenario": "dnfomp_nlp.scenario",
    "save_scenario": "dnfomp_nlp.scenario",
    "SCENARIOS": "dnfomp_nlp.scenarios",
    "random_city": "dnfomp_nlp.scenarios",
    "Trajectory": "dnfomp_nlp.trajectory",
}

__all__ = [
    "METHODS",
    "TRAFFIC_CASES",
    "InitialPathConfig",
    "initial_trajectory",
    "time_profile",
    "SCENARIOS",
    "CollisionReport",
    "EgoSpec",
    "MovingObstacle",
    "GoalRegion",
    "PlanResult",
    "Planner",
    "Scenario",
    "StartGoalPose",
    "Trajectory",
    "astar_trajectory",
    "check_scenario",
    "check_trajectory",
    "collision_mask",
    "load_scenario",
    "path_metrics",
    "plan",
    "problem_from_scenario",
    "random_city",
    "save_scenario",
]

apply_default_threads()


def __getattr__(name: str) -> Any:
    if name == "METHODS":
        # the registry fills as the planners import: load them (through planning) before handing it out
        importlib.import_module("dnfomp_nlp.planning")
        module = "dnfomp_nlp.registry"
    else:
        module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'dnfomp_nlp' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY, "METHODS"})
