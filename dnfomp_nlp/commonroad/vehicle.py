"""CommonRoad vehicle types -> our EgoSpec, with the parameters of the commonroad-vehicle-models package.

CommonRoad's conventions for the kinematic single-track (KS) model, as the drivability checker
(commonroad-drivability-checker 2025.4, ``commonroad_dc/feasibility/vehicle_dynamics.py``,
``KinematicSingleTrackDynamics``) reads a solution:

- The KS *dynamics* (``vehiclemodels.vehicle_dynamics_ks``) have their reference point at the rear
  axle: x' = v cos(psi), y' = v sin(psi), delta' = u1, v' = u2, psi' = v tan(delta) / (a + b).
- The *position of a KS state in a solution file* is the vehicle centre: the checker subtracts
  ``b`` (centre of gravity -> rear axle) along the heading before it integrates, and adds it back
  for the states it simulates.
- The checker's vehicle shape is ``Rectangle(l, w)`` centred at that position, with the state's
  orientation (for collisions with obstacles and with the road boundary).

So our footprint centre is CommonRoad's state position, and the rear axle, where the
non-holonomic constraint holds, is ``b`` behind it: ``EgoSpec.rear_axle = b``.
"""

from __future__ import annotations

import math

from dnfomp_nlp.scenario import EgoSpec

#: CommonRoad vehicle type ids with a KS model (4, the truck, needs the trailer model KST)
VEHICLE_TYPES = {1: "FORD_ESCORT", 2: "BMW_320i", 3: "VW_VANAGON"}
DEFAULT_VEHICLE_TYPE = 2


def check_vehicle_type(vehicle_type) -> int:
    """``vehicle_type`` as an int in VEHICLE_TYPES; ValueError otherwise."""
    if (
        isinstance(vehicle_type, bool)
        or not isinstance(vehicle_type, int)
        or vehicle_type not in VEHICLE_TYPES
    ):
        choices = ", ".join(f"{k} ({v})" for k, v in VEHICLE_TYPES.items())
        raise ValueError(f"vehicle_type must be one of {choices}, got {vehicle_type!r}")
    return vehicle_type


def vehicle_parameters(vehicle_type: int = DEFAULT_VEHICLE_TYPE):
    """The ``vehiclemodels.vehicle_parameters.VehicleParameters`` of a CommonRoad vehicle type.

    Fields used here: l, w (m; footprint), a, b (m; centre of gravity to front / rear axle),
    steering.min/max (rad), steering.v_min/v_max (rad/s), longitudinal.a_max (m/s^2),
    longitudinal.v_min/v_max/v_switch (m/s).
    """
    vt = check_vehicle_type(vehicle_type)
    try:
        from vehiclemodels import parameters_vehicle1, parameters_vehicle2, parameters_vehicle3
    except ImportError as err:
        raise ImportError(
            "CommonRoad vehicle parameters need commonroad-vehicle-models: pip install '.[commonroad]'"
        ) from err
    make = {
        1: parameters_vehicle1.parameters_vehicle1,
        2: parameters_vehicle2.parameters_vehicle2,
        3: parameters_vehicle3.parameters_vehicle3,
    }[vt]
    return make()


#: share of the friction circle's radius a_max the plan may use laterally (see ``ego_spec``)
LATERAL_SHARE = 0.9


def ego_spec(vehicle_type: int = DEFAULT_VEHICLE_TYPE, desired_speed: float = 40.0 / 3.6) -> EgoSpec:
    """EgoSpec of a CommonRoad vehicle type (1 Ford Escort, 2 BMW 320i, 3 VW Vanagon).

    length, width = l, w; wheelbase = a + b; max_curvature = tan(max steering angle) / wheelbase;
    rear_axle = b (the KS reference point behind the footprint centre, module docstring);
    max_steering_rate = the steering rate bound (rad/s); max_lateral_accel = LATERAL_SHARE x the
    friction circle's a_max (m/s^2; the rest is left to the longitudinal acceleration, which shares
    the circle: at 0.9 a_max lateral, sqrt(1 - 0.81) a_max = 0.44 a_max remains, 5 m/s^2 for the
    BMW 320i, above the NLP's 3 m/s^2); desired_speed as given (m/s).
    """
    p = vehicle_parameters(vehicle_type)
    wheelbase = float(p.a + p.b)
    max_steer = min(abs(float(p.steering.min)), abs(float(p.steering.max)))
    return EgoSpec(
        length=float(p.l),
        width=float(p.w),
        wheelbase=wheelbase,
        max_curvature=math.tan(max_steer) / wheelbase,
        desired_speed=float(desired_speed),
        rear_axle=float(p.b),
        max_steering_rate=min(abs(float(p.steering.v_min)), abs(float(p.steering.v_max))),
        max_lateral_accel=LATERAL_SHARE * float(p.longitudinal.a_max),
        vehicle_type=int(vehicle_type),
    )
