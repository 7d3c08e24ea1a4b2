"""Random scenes of the simulation campaigns: obstacles, starts and goals drawn clear of each other.

Obstacle centres, starts and goals are uniform in the scene box (the paper's ``[-8, 8] x [-8, 8] x [0.5, 2]`` m),
obstacle radii uniform in ``[0.1, 1]`` m. Obstacles are drawn first and may overlap each other. Each start, then
each goal, is redrawn until it is clear of

* every obstacle: centre distance at least ``r_o + r_q + d_so + margin`` (0.9 m + ``r_o`` with the paper's values
  and the default margin of 0.5 m),
* every start drawn before it (starts) or every goal drawn before it (goals): at least ``d_s + 2 r_q + margin``
  (1.3 m).

A start and a goal (of the same or of another vehicle) are not checked against each other. The scene depends only
on ``(seed, N, N_o)`` and the scene settings, so every detection setting of a seed flies the same scene, and so
does every controller override (the rules use the paper's ``d_s`` and ``d_so`` whatever the overrides say).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from flightstack.config import (
    ArenaConfig,
    ConfigError,
)
from flightstack.errors import FlightstackError

if TYPE_CHECKING:
    pass

__all__ = [
    "Scene",
    "SceneError",
    "SceneSpec",
    "generate_scene",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

class SceneError(FlightstackError, RuntimeError):
    """No scene satisfying the clearance rules was found in the allowed number of draws."""


# --------------------------------------------------------------------------------------------------------------------
# Scenes


def _config_error(problem: str, key: str, value: Any, allowed: str) -> ConfigError:
    return ConfigError(problem, key_path=key, value=value, allowed=allowed)


@dataclass(frozen=True)
class SceneSpec:
    """How random scenes are drawn (see the module docstring for the rules).

    Attributes
    ----------
    box_min_m, box_max_m : tuple of 3 float
        Corners of the box that obstacle centres, starts and goals are drawn in, ENU, m.
    obstacle_radius_range_m : tuple of 2 float
        Obstacle radii are uniform in ``[low, high]``, m, ``0 < low <= high``.
    clearance_margin_m : float
        Extra clearance added to the safety distances in the rejection rules, m, >= 0.
    arena_margin_m : float
        The arena (hard walls of the controller) is the box grown by this much horizontally, m, >= 0.
    arena_z_m : tuple of 2 float
        Floor and ceiling of the arena, m; must contain the box's z range.
    max_draws : int
        Draws allowed per start or goal before :class:`SceneError`.
    """

    box_min_m: tuple[float, float, float] = (-8.0, -8.0, 0.5)
    box_max_m: tuple[float, float, float] = (8.0, 8.0, 2.0)
    obstacle_radius_range_m: tuple[float, float] = (0.1, 1.0)
    clearance_margin_m: float = 0.5
    arena_margin_m: float = 2.0
    arena_z_m: tuple[float, float] = (0.0, 4.0)
    max_draws: int = 10_000

    def __post_init__(self) -> None:
        for name in ("box_min_m", "box_max_m", "obstacle_radius_range_m", "arena_z_m"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        lo, hi = np.asarray(self.box_min_m), np.asarray(self.box_max_m)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo) & np.isfinite(hi) & (lo <= hi)):
            raise _config_error("not a box", "scene.box_min_m", (self.box_min_m, self.box_max_m),
                                "two finite 3-vectors with box_min_m <= box_max_m")
        r_lo, r_hi = self.obstacle_radius_range_m
        if not (0.0 < r_lo <= r_hi < math.inf):
            raise _config_error("not a radius range", "scene.obstacle_radius_range_m", self.obstacle_radius_range_m,
                                "0 < low <= high, finite (m)")
        for name in ("clearance_margin_m", "arena_margin_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise _config_error("out of range", f"scene.{name}", value, "a finite number >= 0 (m)")
        z0, z1 = self.arena_z_m
        if not (z0 <= self.box_min_m[2] and self.box_max_m[2] <= z1):
            raise _config_error("arena does not contain the box", "scene.arena_z_m", self.arena_z_m,
                                f"floor <= {self.box_min_m[2]:g} m and ceiling >= {self.box_max_m[2]:g} m")
        if not (isinstance(self.max_draws, int) and self.max_draws >= 1):
            raise _config_error("out of range", "scene.max_draws", self.max_draws, "an integer >= 1")

    @property
    def arena(self) -> ArenaConfig:
        """The arena of the scenes' missions: the box grown by ``arena_margin_m`` in x and y, floor to ceiling."""
        grow = np.array([self.arena_margin_m, self.arena_margin_m, 0.0])
        lo = np.asarray(self.box_min_m) - grow
        hi = np.asarray(self.box_max_m) + grow
        return ArenaConfig(min_m=(lo[0], lo[1], self.arena_z_m[0]), max_m=(hi[0], hi[1], self.arena_z_m[1]))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


@dataclass(frozen=True)
class Scene:
    """One random scene.

    Attributes
    ----------
    starts_m, goals_m : ndarray, shape (N, 3)
        Start and goal of each vehicle, ENU, m.
    obstacle_pos_m : ndarray, shape (N_o, 3)
        Obstacle centres, ENU, m.
    obstacle_radius_m : ndarray, shape (N_o,)
        Obstacle radii, m.
    """

    starts_m: Array
    goals_m: Array
    obstacle_pos_m: Array
    obstacle_radius_m: Array


def _draw_clear_points(rng: np.random.Generator, count: int, lo: Array, hi: Array, *, obstacle_pos_m: Array,
                       obstacle_need_m: Array, spacing_m: float, max_draws: int, what: str) -> Array:
    """``count`` points uniform in ``[lo, hi]``, each redrawn until clear of the obstacles and the earlier points."""
    points = np.empty((count, 3))
    for i in range(count):
        for _ in range(max_draws):
            p = rng.uniform(lo, hi)
            if np.all(np.linalg.norm(obstacle_pos_m - p, axis=1) >= obstacle_need_m) and \
                    np.all(np.linalg.norm(points[:i] - p, axis=1) >= spacing_m):
                points[i] = p
                break
        else:
            raise SceneError(f"could not place {what} {i} clear of the obstacles and the other {what}s in "
                             f"{max_draws} draws")
    return points


def generate_scene(n_vehicles: int, n_obstacles: int, seed: int, spec: SceneSpec | None = None, *,
                   vehicle_radius_m: float = 0.2, safety_distance_quad_m: float = 0.4,
                   safety_distance_obstacle_m: float = 0.2) -> Scene:
    """Draw a random scene of the campaign grid.

    Parameters
    ----------
    n_vehicles : int
        Number of quadrotors N, >= 1.
    n_obstacles : int
        Number of static obstacles N_o, >= 0.
    seed : int
        Scene seed, >= 0; the scene depends only on ``(seed, n_vehicles, n_obstacles)`` and the settings.
    spec : SceneSpec, optional
        Box, radii and margins; default the paper's.
    vehicle_radius_m : float
        r_q, m.
    safety_distance_quad_m, safety_distance_obstacle_m : float
        d_s and d_so of the rejection rules, m.

    Returns
    -------
    Scene

    Raises
    ------
    SceneError
        If a start or goal cannot be placed (too many vehicles or obstacles for the box).
    ValueError
        On negative counts or seed.
    """
    spec = spec or SceneSpec()
    if n_vehicles < 1 or n_obstacles < 0 or seed < 0:
        raise ValueError(f"need n_vehicles >= 1, n_obstacles >= 0, seed >= 0; got {n_vehicles}, {n_obstacles}, "
                         f"{seed}")
    rng = np.random.default_rng([int(seed), int(n_vehicles), int(n_obstacles)])
    lo, hi = np.asarray(spec.box_min_m), np.asarray(spec.box_max_m)
    obstacle_pos = rng.uniform(lo, hi, size=(n_obstacles, 3))
    radii = rng.uniform(*spec.obstacle_radius_range_m, size=n_obstacles)
    need = radii + vehicle_radius_m + safety_distance_obstacle_m + spec.clearance_margin_m
    spacing = safety_distance_quad_m + 2.0 * vehicle_radius_m + spec.clearance_margin_m
    common = {"obstacle_pos_m": obstacle_pos, "obstacle_need_m": need, "spacing_m": spacing,
              "max_draws": spec.max_draws}
    starts = _draw_clear_points(rng, n_vehicles, lo, hi, what="start", **common)
    goals = _draw_clear_points(rng, n_vehicles, lo, hi, what="goal", **common)
    return Scene(starts_m=starts, goals_m=goals, obstacle_pos_m=obstacle_pos, obstacle_radius_m=radii)
