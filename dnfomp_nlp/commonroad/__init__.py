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
from dnfomp_nlp.commonroad.vehicle import VEHICLE_TYPES, ego_spec, vehicle_parameters

__all__ = [
    "OBSTACLE_END",
    "VEHICLE_TYPES",
    "commonroad_to_dict",
    "desired_speed",
    "ego_spec",
    "goal_reached_time",
    "hole_free_pieces",
    "largest_box",
    "load_commonroad",
    "load_commonroad_with_info",
    "read_commonroad",
    "vehicle_parameters",
]
