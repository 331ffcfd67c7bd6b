"""CommonRoad scenarios in, CommonRoad solutions out (optional extra: ``pip install '.[commonroad]'``).

- ``loader``: a CommonRoad file -> ``Scenario`` (the whole planning problem: start state, goal region,
  obstacles with their existence, the vehicle type's size and limits); works with commonroad-io
  2024.3 and 2026.1 (``_compat``).
- ``vehicle``: CommonRoad vehicle types -> ``EgoSpec`` and the KS conventions.
- ``solution``: a plan -> KS states on the scenario's time grid (``ks_states``) -> a solution file
  (``write_solution``).
- ``checker``: CommonRoad's ``valid_solution`` part by part (``check_solution``; needs
  commonroad-drivability-checker, which imports with commonroad-io 2024.3 only).
"""

from dnfomp_nlp.commonroad.checker import PARTS, check_solution, checker_available, verdict_summary
from dnfomp_nlp.commonroad.loader import (
    OBSTACLE_END,
    commonroad_to_dict,
    desired_speed,
    goal_reached_time,
    load_commonroad,
    load_commonroad_with_info,
    read_commonroad,
)
from dnfomp_nlp.commonroad.shapes import hole_free_pieces, largest_box
from dnfomp_nlp.commonroad.solution import KSStates, ks_states, peer_states, states_centres, write_solution
from dnfomp_nlp.commonroad.vehicle import VEHICLE_TYPES, ego_spec, vehicle_parameters

__all__ = [
    "KSStates",
    "OBSTACLE_END",
    "PARTS",
    "VEHICLE_TYPES",
    "check_solution",
    "checker_available",
    "commonroad_to_dict",
    "desired_speed",
    "ego_spec",
    "goal_reached_time",
    "hole_free_pieces",
    "ks_states",
    "largest_box",
    "load_commonroad",
    "load_commonroad_with_info",
    "peer_states",
    "read_commonroad",
    "states_centres",
    "vehicle_parameters",
    "verdict_summary",
    "write_solution",
]
