"""Vehicle and mission YAML files -> frozen, validated dataclasses.

Every configuration object is a frozen dataclass whose fields are checked when it is built, whether from a file
(:func:`load_vehicle`, :func:`load_mission`), from a dictionary (:func:`vehicle_from_dict`,
:func:`mission_from_dict`) or directly in code (``ControllerConfig(dt_s=0.05)``, ``dataclasses.replace``). A bad
value raises :class:`ConfigError`, whose message names the file, the key path, the value and what is allowed::

    missions/x.yaml: vehicles[1].start_m: inside obstacle 'o1' (obstacles[0]): 0.3 m from its centre,
    got (0.0, 0.7, 1.5); at least 0.55 m = radius 0.15 + vehicle radius 0.2 + safety_distance_obstacle_m 0.2

The package: :mod:`flightstack.config.rules` (the error, the field rules, the section reader),
:mod:`flightstack.config.controller` (the controller section), :mod:`flightstack.config.schema` (the other
sections) and :mod:`flightstack.config.files` (the YAML files). How it works: each dataclass field carries a
*rule* in its metadata (a number with bounds, a list of three numbers, one of some words, a nested section, ...).
``__post_init__`` applies the rules (type check, range check, conversion to float and tuple) and then the
cross-field checks of the class. The YAML reader uses the same fields to know the
allowed keys, the required keys and how to build nested sections, so a new field needs one line.

Mission files (top-level keys; unknown keys anywhere are errors)::

    name: two_swap
    duration_s: 20
    vehicle_file: ../vehicles/voxl2_quad.yaml   # default vehicle file, relative to the mission file's folder
    arena: {min_m: [-5, -5, 0], max_m: [5, 5, 4]}
    goal_tolerance_m: 0.3
    plant_dt_s: 0.001
    controller: {horizon_s: 1.0, dt_s: 0.1, ..., detection_range_quad_m: auto, weights: {...}}
    reference: {kind: minimum_jerk, legs: 1, hover_s: 2.0, start_delay_s: 0, peak_speed_m_s: null}
    vehicles:
      - {id: 0, start_m: [-3, 0.05, 1.5], goal_m: [3, 0.05, 1.5], yaw_rad: 0, vehicle_file: optional override}
    obstacles:
      - {name: o1, position_m: [0, 1, 1.5], radius_m: 0.15, motion: {kind: static}}

Detection ranges (``controller.detection_range_quad_m`` and ``controller.detection_range_obstacle_m``) take a number
of metres, ``inf`` (or YAML ``.inf``) for no limit, or ``auto`` (the default when the key is left out) for the
paper's non-conservative discrete bound, see :func:`auto_detection_ranges`.
"""

from flightstack.config.controller import (
    CONTROLLER_PROFILES,
    DEADLOCK_MODES,
    DETECTION_RANGE_KEYS,
    RELATIVE_VELOCITY_MODES,
    ControllerConfig,
    WeightsConfig,
    auto_detection_ranges,
)
from flightstack.config.files import (
    MAX_FILE_BYTES,
    load_mission,
    load_vehicle,
    mission_from_dict,
    vehicle_from_dict,
    write_mission,
)
from flightstack.config.rules import (
    ConfigError,
    check_numbers,
    require_positive,
)
from flightstack.config.schema import (
    MOTION_KINDS,
    REFERENCE_KINDS,
    ArenaConfig,
    MissionConfig,
    ObstacleConfig,
    ObstacleMotion,
    ReferenceConfig,
    VehicleConfig,
    VehicleEntry,
    vehicle_name,
)

__all__ = [
    "CONTROLLER_PROFILES",
    "DEADLOCK_MODES",
    "DETECTION_RANGE_KEYS",
    "MAX_FILE_BYTES",
    "MOTION_KINDS",
    "REFERENCE_KINDS",
    "RELATIVE_VELOCITY_MODES",
    "ArenaConfig",
    "ConfigError",
    "ControllerConfig",
    "MissionConfig",
    "ObstacleConfig",
    "ObstacleMotion",
    "ReferenceConfig",
    "VehicleConfig",
    "VehicleEntry",
    "WeightsConfig",
    "auto_detection_ranges",
    "check_numbers",
    "load_mission",
    "load_vehicle",
    "mission_from_dict",
    "require_positive",
    "vehicle_from_dict",
    "vehicle_name",
    "write_mission",
]
