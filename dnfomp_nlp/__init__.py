"""dnfomp-nlp: DNFOMP motion planning among moving obstacles, posed as a nonlinear program.

The public face of the project::

    import dnfomp_nlp
    result = dnfomp_nlp.plan("crossing", method="ipopt", seed=0)
    result.success, result.collision_free, result.timings, result.metrics

Methods (``dnfomp_nlp.METHODS``): ``ipopt`` and ``sqp_osqp`` (the NLP), ``adam`` (the paper's
optimiser, DNFOMP), ``nfomp`` (its static baseline), ``replan`` (continuous replanning), and ``ompl``
when the optional peer is installed and ``compare.peers_ompl`` imported.
"""

from dnfomp_nlp.astar import astar_trajectory
from dnfomp_nlp.geometry import CollisionReport, check_trajectory, collision_mask
from dnfomp_nlp.metrics import path_metrics
from dnfomp_nlp.planning import PlanResult, plan
from dnfomp_nlp.registry import METHODS
from dnfomp_nlp.scenario import (
    EgoSpec,
    MovingObstacle,
    Scenario,
    StartGoalPose,
    load_scenario,
    problem_from_scenario,
    save_scenario,
)
from dnfomp_nlp.scenarios import SCENARIOS, random_city
from dnfomp_nlp.trajectory import Trajectory

__all__ = [
    "METHODS",
    "SCENARIOS",
    "CollisionReport",
    "EgoSpec",
    "MovingObstacle",
    "PlanResult",
    "Scenario",
    "StartGoalPose",
    "Trajectory",
    "astar_trajectory",
    "check_trajectory",
    "collision_mask",
    "load_scenario",
    "path_metrics",
    "plan",
    "problem_from_scenario",
    "random_city",
    "save_scenario",
]
