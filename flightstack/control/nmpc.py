"""The paper's decentralized ECBF-NMPC, solved by safeguarded SQP on a condensed problem.

The optimal control problem (paper section IV-B) and its generated C functions are in
:mod:`flightstack.control.ocp`: motor thrusts as the decision variables over ``N`` intervals, single shooting
through the full rigid-body model, hard motor-thrust, tilt, body-rate and arena limits, a softened speed limit and
one softened ECBF per detected neighbour at the ECBF nodes (``k = 1 .. N-1``, and with
``controller.ecbf_first_node`` (the paper's form) also node 0, the measured state under the applied input). The
slacks carry exact L1 penalties: the solution equals the hard-constrained one whenever that is feasible.

Neighbours enter through a fixed number of constraint slots (``max_constraints``), so the compiled problem never
changes: only the rows of occupied slots are handed to the QP.

This module is the controller a vehicle runs: it picks the neighbours inside the detection ranges, samples the
reference, applies the deadlock rule, warm-starts the trust-region SQP of :mod:`flightstack.control.sqp` from the
previous plan, and never raises:

- outside the flight envelope (tilt or body rates well beyond their limits) the linearization is not trusted: the
  braking controller's attitude loop takes over until the vehicle is back inside;
- a QP failure, an exception or a non-finite state replays the previous plan (shifted) while it is fresh, and
  after that the braking controller takes over; the step is reported as infeasible.

Timed with ``flightstack bench nmpc``; ``tools/bench_acados.py`` runs acados on the same problem beside it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack.control.deadlock import StuckDetector, right_hand_offset, side_step_goal
from flightstack.control.eventlog import EventLog
from flightstack.control.fallback import BrakingController, Hazards
from flightstack.control.ocp import SLOT_PARAMS, CondensedOcp
from flightstack.control.sqp import ECBF_TOLERANCE, TrustRegionSqp
from flightstack.model import quadrotor

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from flightstack.config import ControllerConfig, VehicleConfig

Array = NDArray[np.float64]

#: Arena walls are kept this far beyond the vehicle radius (m).
ARENA_MARGIN_M = 0.1
#: The braking fallback takes over while the tilt exceeds the vehicle's limit by this factor, or the body rates
#: their limit by ``RECOVERY_RATE_FACTOR``.
RECOVERY_TILT_FACTOR = 1.3
RECOVERY_RATE_FACTOR = 1.5
#: How long a previous plan may be replayed after solver failures before braking takes over (s).
PLAN_REUSE_S = 0.1


class Reference(Protocol):
    """Anything that samples a reference trajectory (see :mod:`flightstack.control.reference`)."""

    def sample(self, times_s: ArrayLike) -> tuple[Array, Array, Array]:  # pragma: no cover - protocol
        """Position, velocity and acceleration (ENU), each shape (K, 3), at ``times_s`` (K,)."""
        ...


@dataclass(frozen=True)
class Other:
    """Another entity as the controller sees it.

    Attributes
    ----------
    pos_enu_m, vel_enu_m_s : ndarray, shape (3,)
        Position and velocity at the time of the control step (already extrapolated by the caller).
    radius_m : float
        Its radius.
    is_quadrotor : bool
        Quadrotors use the inter-robot safety distance and detection range, obstacles the obstacle ones.
    ident : str
        For logs.
    """

    pos_enu_m: Array
    vel_enu_m_s: Array
    radius_m: float
    is_quadrotor: bool
    ident: str = ""


@dataclass
class ControlOutput:
    """One control step's result.

    Attributes
    ----------
    thrusts_n : ndarray, shape (4,)
        Motor thrust command, PX4 motor order (see :mod:`flightstack.model.quadrotor`).
    predicted_states : ndarray, shape (N + 1, 13)
        The plan: node 0 is the measured state.
    status : str
        ``"ok"``; ``"relaxed"`` (the constraints conflicted: the QP relaxed some, or the plan still violates the
        exact ECBF after the last iteration); ``"reused"`` (solver failed, previous plan replayed) or ``"braking"``
        (fallback controller).
    solve_ms : float
        Wall time of the whole step.
    sqp_iterations : int
    n_constraints : int
        ECBF slots in use.
    min_h_m2 : float
        Smallest barrier value ``h`` at the current state among the neighbours in range (inf if none).
    min_g : float
        Smallest predicted ``G / alpha1`` over nodes and neighbours (m^2; inf if none).
    max_violation : float
        Largest violation of the exact ECBF along the applied plan (m^2, ``max(0, -G / alpha1)``).
    neighbours : tuple of str
        Identifiers of the entities in the constraints.
    attitude_target_wxyz : ndarray, shape (4,), or None
        Set by the braking fallback: the attitude (FLU -> ENU) its own attitude controller steers to, for an
        autopilot that takes attitude setpoints (the plan's body rates mean nothing then).
    collective_n : float or None
        The total thrust that goes with ``attitude_target_wxyz``, N.
    detour : bool
        The deadlock rule shifted this step's reference (``controller.deadlock``).
    """

    thrusts_n: Array
    predicted_states: Array
    status: str
    solve_ms: float
    sqp_iterations: int
    n_constraints: int
    min_h_m2: float
    min_g: float
    max_violation: float
    neighbours: tuple[str, ...] = field(default_factory=tuple)
    attitude_target_wxyz: Array | None = None
    collective_n: float | None = None
    detour: bool = False

    @property
    def infeasible(self) -> bool:
        """True when the step could not satisfy the hard problem (relaxed, reused or braking)."""
        return self.status != "ok"

class EcbfNmpc:
    """Decentralized ECBF-NMPC for one quadrotor.

    Parameters
    ----------
    vehicle : VehicleConfig
        The ego vehicle.
    controller : ControllerConfig
        Horizon, gains, limits, detection ranges, slots, iterations and weights.
    yaw_rad : float
        Heading to hold (ENU).
    arena_min_m, arena_max_m : array_like, shape (3,), optional
        Walls, floor and ceiling of the flight volume (ENU); the plan keeps the vehicle's radius plus
        ``ARENA_MARGIN_M`` inside. Without them the volume is unbounded.
    compile_code : bool
        Compile the generated functions to C (default); ``False`` uses CasADi's virtual machine.
    """

    def __init__(self, vehicle: VehicleConfig, controller: ControllerConfig, *, yaw_rad: float = 0.0,
                 arena_min_m: ArrayLike | None = None, arena_max_m: ArrayLike | None = None,
                 compile_code: bool = True) -> None:
        self.vehicle = vehicle
        self.config = controller
        self.yaw_rad = float(yaw_rad)
        self.n = controller.n_intervals
        self.dt = controller.dt_s
        self.m_slots = controller.max_constraints
        last = self.n - 1 if controller.ecbf_nodes is None else controller.ecbf_nodes
        # Nodes that carry the ECBF (they have an input); node 0 is the measured state under the applied input.
        self.ecbf_nodes = np.arange(0 if controller.ecbf_first_node else 1, last + 1)
        self._hover_n = quadrotor.hover_thrust_n(vehicle)
        self._umin = vehicle.motor_thrust_min_n
        self._umax = vehicle.motor_thrust_max_n
        self._arena: Array | None = None
        if arena_min_m is not None and arena_max_m is not None:
            keep = vehicle.radius_m + ARENA_MARGIN_M
            self._arena = np.concatenate([np.asarray(arena_min_m, dtype=float) + keep,
                                          np.asarray(arena_max_m, dtype=float) - keep])
        self._arena_param = self._arena if self._arena is not None else np.zeros(6)  # the same array when set
        self._floor_limit_m = float(self._arena[2]) if self._arena is not None else -math.inf
        self._yaw_half = np.array([math.cos(self.yaw_rad / 2.0), math.sin(self.yaw_rad / 2.0)])
        self.ocp = CondensedOcp(vehicle, controller, self.ecbf_nodes, bounded=self._arena is not None,
                                compile_code=compile_code)
        self.build_info = self.ocp.build_info
        self._log = EventLog(log)
        self.sqp = TrustRegionSqp(self.ocp, vehicle, controller, self._log)
        self._cos_recover = math.cos(min(math.pi, RECOVERY_TILT_FACTOR * vehicle.max_tilt_rad))
        self._rate_max = vehicle.max_body_rate_rad_s
        self._fallback = BrakingController(vehicle, controller)
        self._u_plan: Array | None = None
        self._t_plan: float | None = None
        self._t_last_good: float = -math.inf
        self._no_slots = np.zeros((SLOT_PARAMS, self.m_slots))
        self._hazards = Hazards(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
        self._stuck = StuckDetector()
        self._side_step_goal: Array | None = None

    @property
    def hazards(self) -> Hazards:
        """The entities of the last step's barrier constraints, with their required distances."""
        return self._hazards

    def lower_floor(self, floor_z_m: float | None) -> None:
        """Let the plan go below the arena's floor limit, for a takeoff from (or a descent to) the ground.

        Parameters
        ----------
        floor_z_m : float or None
            Lowest allowed height of the vehicle's centre (ENU z, m) until the next call: the arena's own limit
            (floor + radius + ``ARENA_MARGIN_M``) or this value, whichever is lower. ``None`` restores the limit.
        """
        if self._arena is None:
            return
        limit = self._floor_limit_m if floor_z_m is None else min(self._floor_limit_m, float(floor_z_m))
        self._arena[2] = limit

    # ------------------------------------------------------------------ helpers
    def slot_parameters(self, ego_state: Array, others: Sequence[Other]) -> tuple[Array, list[Other]]:
        """Pick the entities inside the detection ranges and fill the constraint slots.

        Parameters
        ----------
        ego_state : ndarray, shape (13,)
        others : sequence of Other

        Returns
        -------
        slots : ndarray, shape (7, max_constraints)
            Columns ``[p_j, v_j, D_j]`` with ``D_j = d_s + r_i + r_j + controller.barrier_margin_m``; unused columns
            are far away and never passed to the QP.
        chosen : list of Other
            The entities in slot order (closest first; the farthest are dropped beyond ``max_constraints``).
            Empty when the mission switches the barrier off (``controller.ecbf = false``).
        """
        cfg = self.config
        p_i = ego_state[0:3]
        candidates = []
        for o in others if cfg.ecbf else ():
            dist = float(np.linalg.norm(o.pos_enu_m - p_i))
            rng = cfg.detection_range_quad_m if o.is_quadrotor else cfg.detection_range_obstacle_m
            if dist <= rng:
                d_s = cfg.safety_distance_quad_m if o.is_quadrotor else cfg.safety_distance_obstacle_m
                required = d_s + self.vehicle.radius_m + o.radius_m + cfg.barrier_margin_m
                candidates.append((dist - required, o, required))
        candidates.sort(key=lambda c: c[0])
        if len(candidates) > self.m_slots:
            self._log(logging.WARNING, "slots", "%d entities in range, only the %d closest enter the NMPC",
                      len(candidates), self.m_slots)
            candidates = candidates[: self.m_slots]
        slots = np.zeros((SLOT_PARAMS, self.m_slots))
        slots[0, :] = 1e4  # parked far away
        slots[6, :] = 1.0
        for j, (_, o, required) in enumerate(candidates):
            slots[0:3, j] = o.pos_enu_m
            slots[3:6, j] = o.vel_enu_m_s
            slots[6, j] = required
        return slots, [c[1] for c in candidates]

    def _reference(self, t_s: float, reference: Reference) -> Array:
        """Reference position, velocity and acceleration at nodes 1..N, shape (9, N)."""
        pos, vel, acc = reference.sample(t_s + self.dt * np.arange(1, self.n + 1))
        return np.concatenate([pos, vel, acc], axis=1).T

    def _warm_start(self, t_s: float) -> Array:
        """The previous plan shifted by the time elapsed since it was made (hover thrust at first), (N, 4)."""
        if self._u_plan is None or self._t_plan is None:
            return np.full((self.n, 4), self._hover_n)
        shift = max(0.0, (t_s - self._t_plan) / self.dt)
        idx = np.arange(self.n) + shift
        lo = np.minimum(np.floor(idx).astype(int), self.n - 1)
        hi = np.minimum(lo + 1, self.n - 1)
        frac = (idx - np.floor(idx))[:, None]
        return (1.0 - frac) * self._u_plan[lo] + frac * self._u_plan[hi]

    # ------------------------------------------------------------------ step
    def step(self, t_s: float, state: ArrayLike, reference: Reference,
             others: Sequence[Other] = ()) -> ControlOutput:
        """Compute the motor thrusts for the current state. Never raises for numerical trouble.

        Parameters
        ----------
        t_s : float
            Time of the state (s), on the same clock as ``reference``.
        state : array_like, shape (13,)
            Estimated state ``[p, v, q, omega]`` (ENU/FLU).
        reference : Reference
            The vehicle's reference trajectory.
        others : sequence of Other
            Every entity the vehicle knows of; the detection ranges are applied here.

        Returns
        -------
        ControlOutput
        """
        start = time.perf_counter()
        x0 = np.array(state, dtype=float).reshape(13)
        if not np.isfinite(x0).all() or np.linalg.norm(x0[6:10]) < 1e-6:
            self._log(logging.ERROR, "state", "invalid state estimate %s: braking fallback", x0)
            return self._fallback_output(t_s, x0, start, "invalid state")
        x0[6:10] /= np.linalg.norm(x0[6:10])
        # q and -q are the same rotation: use the one in the reference's hemisphere (yaw-only reference).
        if x0[6] * self._yaw_half[0] + x0[9] * self._yaw_half[1] < 0.0:
            x0[6:10] = -x0[6:10]
        try:
            slots, chosen = self.slot_parameters(x0, others)
        except Exception as exc:
            self._log(logging.ERROR, "slots", "neighbour list unusable: %s", exc, exc_info=True)
            slots, chosen = self._no_slots, []
        n_c = len(chosen)
        self._hazards = Hazards(slots[0:3, :n_c].T.copy(), slots[3:6, :n_c].T.copy(), slots[6, :n_c].copy())
        cos_tilt = 1.0 - 2.0 * (x0[7] ** 2 + x0[8] ** 2)
        below_floor = self._arena is not None and x0[2] < self._arena[2] - ARENA_MARGIN_M
        if cos_tilt < self._cos_recover or np.max(np.abs(x0[10:13])) > RECOVERY_RATE_FACTOR * self._rate_max \
                or below_floor:
            # Outside the flight envelope the model's linearization cannot be trusted: the attitude controller of
            # the braking fallback brings the vehicle back first (and climbs back above the floor margin).
            self._u_plan = None
            return self._fallback_output(t_s, x0, start, "outside the flight envelope (tilt, body rate or floor)")
        try:
            ref = self._reference(t_s, reference)
            detour = self._deadlock_rule(t_s, x0, reference, ref, slots, n_c)
            result = self.sqp.solve(x0, self._warm_start(t_s), ref, self._yaw_half, self._arena_param, slots,
                                    len(chosen))
        except Exception as exc:
            self._log(logging.ERROR, "exception", "NMPC step failed: %s", exc, exc_info=True)
            return self._fallback_output(t_s, x0, start, f"exception: {exc}")
        if result is None:
            return self._fallback_output(t_s, x0, start, "QP failed")
        self._u_plan, self._t_plan, self._t_last_good = result.U, t_s, t_s
        min_h = math.inf
        if chosen:
            p_rel = slots[0:3, : len(chosen)].T - x0[0:3]
            min_h = float(np.min(np.sum(p_rel * p_rel, axis=1) - slots[6, : len(chosen)] ** 2))
        max_violation = max(0.0, float(np.max(-result.G, initial=0.0)))
        status = "relaxed" if (result.relaxed or max_violation > ECBF_TOLERANCE) else "ok"
        return ControlOutput(
            thrusts_n=np.clip(result.U[0], self._umin, self._umax),
            predicted_states=np.vstack([x0, result.X]),
            status=status,
            solve_ms=(time.perf_counter() - start) * 1e3,
            sqp_iterations=result.iterations,
            n_constraints=len(chosen),
            min_h_m2=min_h,
            min_g=float(np.min(result.G, initial=math.inf)),
            max_violation=max_violation,
            neighbours=tuple(o.ident for o in chosen),
            detour=detour,
        )

    def _deadlock_rule(self, t_s: float, x0: Array, reference: Reference, ref: Array, slots: Array,
                       n_c: int) -> bool:
        """Apply ``controller.deadlock`` to this step's reference ``ref`` (9, N) in place; whether it changed it.

        ``right_hand`` shifts the reference right of the entities in the way at every step; ``detect`` replaces it
        by a side-step goal while :class:`~flightstack.control.deadlock.StuckDetector` finds the vehicle stuck.
        """
        mode = self.config.deadlock
        if mode == "right_hand" and n_c:
            ref[0:3, :] += right_hand_offset(x0[0:3], ref[0:3, -1] - x0[0:3], slots[0:3, :n_c].T,
                                             slots[6, :n_c])[:, None]
            return True
        if mode != "detect":
            return False
        # The slots are ordered by distance beyond the required one (slot_parameters): slot 0 has the smallest gap.
        gap_m = float(np.linalg.norm(slots[0:3, 0] - x0[0:3]) - slots[6, 0]) if n_c else math.inf
        lag_m = float(np.linalg.norm(reference.sample(t_s)[0][0] - x0[0:3]))
        detections = self._stuck.detections
        on = self._stuck.update(t_s, float(np.linalg.norm(x0[3:6])), lag_m, gap_m)
        if self._stuck.detections > detections:
            goal = side_step_goal(x0[0:3], ref[0:3, -1] - x0[0:3])
            if self._arena is not None:
                goal = np.clip(goal, self._arena[0:3], self._arena[3:6])
            self._side_step_goal = goal
            self._log(logging.INFO, "deadlock", "stuck %.2f m behind the reference, %.2f m from a barrier: side step "
                      "to %s (detection %d)", lag_m, gap_m, np.round(goal, 2), self._stuck.detections)
        if on and self._side_step_goal is not None:
            ref[0:3, :] = self._side_step_goal[:, None]
            ref[3:9, :] = 0.0
        return on

    # ------------------------------------------------------------------ fallback
    def _fallback_output(self, t_s: float, x0: Array, start: float, why: str) -> ControlOutput:
        """Replay the previous plan while it is fresh, else brake; never raises."""
        x_safe = np.nan_to_num(x0)
        predicted = np.tile(x_safe, (self.n + 1, 1))
        command = None
        if self._u_plan is not None and self._t_plan is not None and t_s - self._t_last_good <= PLAN_REUSE_S \
                and np.isfinite(x0).all():
            u = self._warm_start(t_s)
            status = "reused"
            thrusts = u[0]
            # The replayed plan's first interval, so that body-rate setpoints follow it.
            predicted[1] = quadrotor.rk4_step(self.vehicle, x_safe, np.clip(thrusts, self._umin, self._umax),
                                              self.dt)
        else:
            command = self._fallback.command(x0, floor_z_m=None if self._arena is None else float(self._arena[2]),
                                             hazards=self._hazards)
            thrusts = command.thrusts_n
            status = "braking"
            u = np.tile(thrusts, (self.n, 1))
        self._log(logging.WARNING, "fallback", "NMPC fallback (%s): %s", status, why)
        self._u_plan, self._t_plan = u, t_s
        return ControlOutput(
            thrusts_n=np.clip(np.nan_to_num(thrusts, nan=self._hover_n), self._umin, self._umax),
            predicted_states=predicted,
            attitude_target_wxyz=None if command is None else command.q_target_wxyz,
            collective_n=None if command is None else command.collective_n,
            status=status,
            solve_ms=(time.perf_counter() - start) * 1e3,
            sqp_iterations=0,
            n_constraints=0,
            min_h_m2=math.nan,
            min_g=math.nan,
            max_violation=math.nan,
        )

