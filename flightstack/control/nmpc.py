"""The paper's decentralized ECBF-NMPC, solved by safeguarded SQP on a condensed problem.

The optimal control problem (paper section IV-B) and its generated C functions are in
:mod:`flightstack.control.ocp`: motor thrusts as the decision variables over ``N`` intervals, single shooting
through the full rigid-body model, hard motor-thrust, tilt, body-rate and arena limits, a softened speed limit and
one softened ECBF per detected neighbour at the ECBF nodes (``k = 1 .. N-1``, and with
``controller.ecbf_first_node`` (the paper's form) also node 0, the measured state under the applied input). The
slacks carry exact L1 penalties: the solution equals the hard-constrained one whenever that is feasible.

Neighbours enter through a fixed number of constraint slots (``max_constraints``), so the compiled problem never
changes: only the rows of occupied slots are handed to the QP.

Solution strategy: a *trust-region real-time iteration*.

1. Gauss-Newton SQP on the condensed problem, warm-started from the previous solution shifted by the elapsed time;
   the dense QP (4 N thrust steps plus one slack per neighbour and one for the speed limit) is solved by DAQP, a
   dual active-set solver, warm-started from the previous active set. Hard rows that cannot become active within
   one step (tilt and body rates well below their limits, walls far away) are screened out.
2. Without neighbours in range this is a plain real-time iteration: one linearization, one QP, one full step.
   With neighbours in range every step is checked against the *exact nonlinear* ECBF. A quadrotor's position is a
   strongly nonlinear function of its motor thrusts over one second (thrust differences act through the attitude),
   so a full QP step can promise barrier satisfaction that the rollout does not deliver; a one-iteration RTI
   loses up to 0.7 m of the safety distance this way. Each step is therefore confined to a trust region on the
   thrust change and applied only if the exact-penalty (L1) merit of the rolled-out plan falls by a fair share of
   what the QP predicted. A rejected step first gets a second-order correction (the QP once more, its bounds
   shifted by the overshoot the rollout showed: steps that meet a limit in the QP overshoot it slightly and would
   be rejected at any radius); if that fails too, the previous plan (shifted) is kept and the region shrinks,
   which carries over to the next control step. Because the QP minimizes a model of that same merit (an Sl1QP
   method), steps are accepted whenever the linearization is trustworthy. By default a control step runs one
   such iteration when its result keeps the promises of the QP and a second one otherwise
   (``max_sqp_iterations = 2``).
3. Outside the flight envelope (tilt or body rates well beyond their limits) the linearization is not trusted:
   the braking controller's attitude loop takes over until the vehicle is back inside.
4. A QP failure or a non-finite state never raises: the previous plan (shifted) is reused while it is fresh, and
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

import daqp
import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack.control.deadlock import StuckDetector, right_hand_offset, side_step_goal
from flightstack.control.fallback import BrakingController, Hazards
from flightstack.control.ocp import (
    ECBF_PENALTY,
    INF,
    LIMIT_PENALTY,
    SLOT_PARAMS,
    CondensedOcp,
    Linearization,
    Plan,
    ecbf_node_weights,
)
from flightstack.model import quadrotor

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from flightstack.config import ControllerConfig, VehicleConfig

Array = NDArray[np.float64]

#: Small quadratic penalty on the slacks (keeps the QP Hessian positive definite).
SLACK_QUADRATIC = 1e2
#: A nonlinear ECBF violation below this (m^2, G / alpha1) counts as satisfied, and so does a QP slack below
#: ``SLACK_TOLERANCE``.
ECBF_TOLERANCE = 1e-4
SLACK_TOLERANCE = 1e-6
#: Arena walls are kept this far beyond the vehicle radius (m).
ARENA_MARGIN_M = 0.1
#: DAQP exit flag of an infeasible problem, and iteration cap.
DAQP_EXIT_INFEASIBLE = -1
QP_ITERATION_LIMIT = 1000
#: Hard rows screened out of the QP: body rates below this fraction of the limit, arena walls farther than this.
SCREEN_FRACTION = 0.5
SCREEN_DISTANCE_M = 1.5
#: ECBF rows whose smallest value over the step's bounds exceeds their bound by more than this are screened out.
ECBF_SCREEN_MARGIN = 1e-6
#: DAQP warm-start flags of an active constraint and of an active lower bound.
DAQP_ACTIVE = 1
DAQP_LOWER = 2
#: Trust region on the thrust change of one SQP iteration (N): initial and largest (the smallest is
#: ``controller.trust_region_min_n``).
TRUST_INIT_N = 1.0
TRUST_MAX_N = 4.0
#: Accept an SQP step when the merit falls by at least this fraction of the QP's predicted decrease.
TRUST_ACCEPT = 0.1
#: Relative excess of the exact ECBF violation over the QP's slacks that still counts as "as promised".
PROMISE_SLACK = 0.5
#: The braking fallback takes over while the tilt exceeds the vehicle's limit by this factor, or the body rates
#: their limit by ``RECOVERY_RATE_FACTOR``.
RECOVERY_TILT_FACTOR = 1.3
RECOVERY_RATE_FACTOR = 1.5
#: Repeated warnings of one kind are logged at most this often (s).
LOG_INTERVAL_S = 1.0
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

@dataclass
class _Context:
    """What stays fixed during one control step: initial state, the sampled reference (9, N), the node references
    (N, 13) and (N, 4), slots."""

    x0: Array
    ref: Array
    x_ref: Array
    u_ref: Array
    slots: Array
    n_active: int

@dataclass(frozen=True)
class _QpBuffers:
    """The arrays of the QP of one neighbour count, whose constant parts (slack columns, penalties, the slacks'
    bounds) are set once: ``H`` (nv, nv), ``f`` (nv,), ``A`` (n_rows, nv), ``bu``/``bl`` (nv + n_rows,) with ``nv =
    4 N + n_active + 1`` and ``n_rows = n_state_rows + K n_active`` (see :meth:`EcbfNmpc._qp`)."""

    H: Array
    f: Array
    A: Array
    bu: Array
    bl: Array

    @classmethod
    def allocate(cls, nu: int, n: int, n_state_rows: int, n_ecbf_nodes: int, n_active: int) -> _QpBuffers:
        """Buffers for ``nu`` thrust steps, ``n`` speed rows, the state rows and ``n_active`` neighbours."""
        nv = nu + n_active + 1
        H = np.zeros((nv, nv))
        H[np.arange(nu, nv), np.arange(nu, nv)] = SLACK_QUADRATIC
        f = np.empty(nv)
        f[nu: nu + n_active] = ECBF_PENALTY
        f[-1] = LIMIT_PENALTY
        A = np.zeros((n_state_rows + n_ecbf_nodes * n_active, nv))
        A[:n, -1] = -1.0  # speed: row - s <= upper
        # ECBF row kk * n_active + j uses slack j with the weight of node kk.
        A[n_state_rows:, nu: nu + n_active] = np.kron(ecbf_node_weights(n_ecbf_nodes)[:, None], np.eye(n_active))
        bu = np.full(nv + A.shape[0], INF)
        bl = np.zeros(nv + A.shape[0])  # the slacks are non-negative
        return cls(H=H, f=f, A=A, bu=bu, bl=bl)


def _merit_ratio(plan: Plan, trial: Plan, predicted: float) -> float:
    """The merit decrease from ``plan`` to ``trial`` over the QP's predicted decrease (+-1 when none was
    predicted)."""
    actual = plan.merit - trial.merit
    return actual / predicted if predicted > 1e-9 else (1.0 if actual >= 0.0 else -1.0)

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
        self.n_ecbf_nodes = len(self.ecbf_nodes)
        self.nu_total = 4 * self.n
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
        self._n_state_rows = self.ocp.n_state_rows
        self._qp_buffers: dict[int, _QpBuffers] = {}
        self._cos_tilt = math.cos(vehicle.max_tilt_rad)
        self._cos_recover = math.cos(min(math.pi, RECOVERY_TILT_FACTOR * vehicle.max_tilt_rad))
        self._rate_max = vehicle.max_body_rate_rad_s
        self._fallback = BrakingController(vehicle, controller)
        self._u_plan: Array | None = None
        self._t_plan: float | None = None
        self._t_last_good: float = -math.inf
        self._trust_n = TRUST_INIT_N
        self._no_slots = np.zeros((SLOT_PARAMS, self.m_slots))
        self._hazards = Hazards(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
        self._active_set: dict[int, Array] = {}
        self._stuck = StuckDetector()
        self._side_step_goal: Array | None = None
        self._log_state: dict[str, tuple[float, int]] = {}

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
    def _log(self, level: int, key: str, msg: str, *args: object, exc_info: bool = False) -> None:
        """Log at most once per ``LOG_INTERVAL_S`` and kind of event; say how many were held back meanwhile.

        A controller in trouble at 100 Hz would otherwise drown the log (and the loop) in identical lines.
        """
        now = time.monotonic()
        last, held = self._log_state.get(key, (-math.inf, 0))
        if now - last < LOG_INTERVAL_S:
            self._log_state[key] = (last, held + 1)
            return
        if held:
            msg += f" ({held} more since the last report)"
        log.log(level, msg, *args, exc_info=exc_info)
        self._log_state[key] = (now, 0)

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
        if not np.all(np.isfinite(x0)) or np.linalg.norm(x0[6:10]) < 1e-6:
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
            result = self._solve(t_s, x0, ref, slots, len(chosen))
        except Exception as exc:
            self._log(logging.ERROR, "exception", "NMPC step failed: %s", exc, exc_info=True)
            return self._fallback_output(t_s, x0, start, f"exception: {exc}")
        if result is None:
            return self._fallback_output(t_s, x0, start, "QP failed")
        plan, iterations, relaxed = result
        self._u_plan, self._t_plan, self._t_last_good = plan.U, t_s, t_s
        min_h = math.inf
        if chosen:
            p_rel = slots[0:3, : len(chosen)].T - x0[0:3]
            min_h = float(np.min(np.sum(p_rel * p_rel, axis=1) - slots[6, : len(chosen)] ** 2))
        max_violation = max(0.0, float(np.max(-plan.G, initial=0.0)))
        status = "relaxed" if (relaxed or max_violation > ECBF_TOLERANCE) else "ok"
        return ControlOutput(
            thrusts_n=np.clip(plan.U[0], self._umin, self._umax),
            predicted_states=np.vstack([x0, plan.X]),
            status=status,
            solve_ms=(time.perf_counter() - start) * 1e3,
            sqp_iterations=iterations,
            n_constraints=len(chosen),
            min_h_m2=min_h,
            min_g=float(np.min(plan.G, initial=math.inf)),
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

    def _solve(self, t_s: float, x0: Array, ref: Array, slots: Array,
               n_active: int) -> tuple[Plan, int, bool] | None:
        """Trust-region SQP on the exact-penalty merit; ``None`` when the very first QP fails.

        Returns the applied plan, the iterations used and whether the last accepted QP needed an ECBF slack.
        """
        n, nu = self.n, self.nu_total
        U = self._warm_start(t_s)
        plan, lin, ctx = self._linearize(x0, U, ref, slots, n_active)
        if not lin.finite:
            return None  # the rollout itself diverged: nothing to linearize around
        if n_active == 0:
            z = self._solve_qp(n_active, U, *self._qp(plan, lin, ctx, math.inf))
            if z is None:
                return None
            # Nothing to avoid: a plain real-time iteration, one full step, states predicted by the linearization.
            d = z[:nu]
            U_new = np.clip(U + d.reshape(n, 4), self._umin, self._umax)
            X_new = plan.X + (lin.S @ d).reshape(n, 13)
            return Plan(U=U_new, X=X_new, cost=plan.cost, state_penalty=plan.state_penalty, G=plan.G,
                        ecbf_violation=0.0), 1, False
        iterations = 0
        relaxed = False
        # The trust radius carries over from the previous control step: it is the last one the model earned.
        for it in range(1, self.config.max_sqp_iterations + 1):
            if lin is None:
                lin = self._linearize_at(plan, ctx)
                if not lin.finite:
                    break
            qp = self._qp(plan, lin, ctx, self._trust_n)
            z = self._solve_qp(n_active, plan.U, *qp)
            if z is None:
                if it == 1:
                    return None
                break
            iterations = it
            d = z[:nu]
            slack = z[nu: nu + n_active]
            predicted = plan.merit - self._model_merit(plan, lin, qp, z)
            trial = self._rollout(np.clip(plan.U + d.reshape(n, 4), self._umin, self._umax), ctx)
            ratio = _merit_ratio(plan, trial, predicted)
            step_inf = float(np.max(np.abs(d)))
            if ratio < TRUST_ACCEPT:
                corrected = self._corrected_step(plan, lin, ctx, qp, z, trial)
                if corrected is not None:
                    z, trial = corrected
                    d, slack = z[:nu], z[nu: nu + n_active]
                    ratio = TRUST_ACCEPT
            if ratio < TRUST_ACCEPT:
                self._trust_n = max(self.config.trust_region_min_n, 0.25 * min(self._trust_n, step_inf))
                continue
            if ratio > 0.75 and step_inf >= 0.9 * self._trust_n:
                self._trust_n = min(TRUST_MAX_N, 2.0 * self._trust_n)
            plan, lin, relaxed = trial, None, bool(np.max(slack, initial=0.0) > SLACK_TOLERANCE)
            # Stop once the exact ECBF violation along the new plan is no worse than the QP's slacks promised (zero
            # when the barriers are feasible): the linearization held. Otherwise iterate from the new plan.
            if plan.ecbf_violation <= float(np.sum(slack)) * (1.0 + PROMISE_SLACK) + ECBF_TOLERANCE:
                break
        return plan, iterations, relaxed

    def _corrected_step(self, plan: Plan, lin: Linearization, ctx: _Context,
                        qp: tuple[Array, Array, Array, Array, Array], z: Array,
                        trial: Plan) -> tuple[Array, Plan] | None:
        """A second-order correction of a rejected step; ``(z, trial)`` when its merit test passes, else ``None``.

        A step that takes a constraint to its bound in the QP overshoots it along the nonlinear rollout by a
        second-order amount, and the merit rejects it however small the trust region (the Maratos effect: a speed
        limit met at 1.501 m/s, every step rejected, the plan replayed open loop). The correction solves the QP once
        more, with each row's bound shifted by what the rollout of the rejected step showed beyond the row's linear
        prediction, and keeps that step when the merit falls by ``TRUST_ACCEPT`` of its predicted decrease.
        """
        H, f, A, bu, bl = qp
        nu, nb = self.nu_total, H.shape[0]
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging rollout: no correction
            change = self.ocp.state_values(trial.X, lin.speed_dir) - self.ocp.state_values(plan.X, lin.speed_dir)
            if ctx.n_active:
                change = np.concatenate([change, (trial.G - plan.G).reshape(-1)])
            shift = change - A[:, :nu] @ z[:nu]
        if not np.all(np.isfinite(shift)):
            return None
        bu_c, bl_c = bu.copy(), bl.copy()
        bu_c[nb:] -= shift
        bl_c[nb:] -= shift
        z_c = self._solve_qp(ctx.n_active, plan.U, H, f, A, bu_c, bl_c)
        if z_c is None:
            return None
        predicted = plan.merit - self._model_merit(plan, lin, qp, z_c)
        corrected = self._rollout(np.clip(plan.U + z_c[:nu].reshape(self.n, 4), self._umin, self._umax), ctx)
        if _merit_ratio(plan, corrected, predicted) < TRUST_ACCEPT:
            return None
        return z_c, corrected

    def _rollout(self, U: Array, ctx: _Context) -> Plan:
        """Roll ``U`` (N, 4) out through the nonlinear model: states, cost, penalties, exact ECBF values."""
        return self.ocp.rollout(ctx.x0, U, ctx.x_ref, ctx.u_ref, self._arena_param, ctx.slots, ctx.n_active)

    def _linearize(self, x0: Array, U: Array, ref: Array, slots: Array,
                   n_active: int) -> tuple[Plan, Linearization, _Context]:
        """First evaluation of a control step: the rollout, its references and linearization."""
        plan, lin, x_ref, u_ref = self.ocp.linearize(x0, U, ref, self._yaw_half, self._arena_param, slots, n_active)
        return plan, lin, _Context(x0=x0, ref=ref, x_ref=x_ref, u_ref=u_ref, slots=slots, n_active=n_active)

    def _linearize_at(self, plan: Plan, ctx: _Context) -> Linearization:
        """Linearization around an accepted plan (later SQP iterations)."""
        return self.ocp.linearize(ctx.x0, plan.U, ctx.ref, self._yaw_half, self._arena_param, ctx.slots,
                                  ctx.n_active)[1]

    def _model_merit(self, plan: Plan, lin: Linearization, qp: tuple[Array, Array, Array, Array, Array],
                     z: Array) -> float:
        """The merit the QP's linear-quadratic model predicts for its solution ``z = [d, slacks]``."""
        f = qp[1]
        nu = self.nu_total
        d = z[:nu]
        cost = plan.cost + float(lin.grad @ d + 0.5 * d @ (lin.H @ d))
        return cost + float(f[nu:] @ z[nu:])

    def _qp(self, plan: Plan, lin: Linearization, ctx: _Context,
            trust_n: float) -> tuple[Array, Array, Array, Array, Array]:
        """The condensed QP in ``z = [d (4 N), s_ecbf (n_active), s_speed]``, ``d`` the thrust step.

        ``min 0.5 z'Hz + f'z`` subject to ``bl <= [z; A z] <= bu``. Rows: speed (N), relative to the limit, softened
        by ``s_speed``; tilt (N), body rates (3 N) and arena (3 N, if any), hard; the ECBF rows (K x n_active),
        each softened by its neighbour's slack. The arrays are the controller's buffers for this ``n_active``,
        overwritten by the next call with the same count.
        """
        nu, n_active, ns = self.nu_total, ctx.n_active, self._n_state_rows
        qp = self._qp_buffers.get(n_active)
        if qp is None:
            qp = self._qp_buffers[n_active] = _QpBuffers.allocate(nu, self.n, ns, self.n_ecbf_nodes, n_active)
        qp.H[:nu, :nu] = lin.H
        qp.f[:nu] = lin.grad
        qp.A[:ns, :nu] = lin.rows
        qp.bl[nu + n_active + 1: nu + n_active + 1 + ns] = lin.lower
        qp.bu[nu + n_active + 1: nu + n_active + 1 + ns] = lin.upper
        if n_active:
            qp.A[ns:, :nu] = lin.ecbf_rows
            qp.bl[nu + n_active + 1 + ns:] = -plan.G.reshape(-1)
        U = plan.U.reshape(-1)
        np.maximum(self._umin - U, -trust_n, out=qp.bl[:nu])
        np.minimum(self._umax - U, trust_n, out=qp.bu[:nu])
        return qp.H, qp.f, qp.A, qp.bu, qp.bl

    def _solve_qp(self, n_active: int, U: Array, H: Array, f: Array, A: Array, bu: Array,
                  bl: Array) -> Array | None:
        """Solve with DAQP; returns ``z`` or ``None`` (logged) on failure.

        Hard rows far from their bounds (tilt below half the limit, body rates below ``SCREEN_FRACTION`` of the
        limit, the arena more than ``SCREEN_DISTANCE_M`` away) cannot become active within one step and are left
        out of the QP, and so are the ECBF rows that every thrust step inside the step's bounds satisfies (an exact
        reduction: most neighbours in range are far from binding); the rest is solved warm-started from the
        previous active set of the same layout (``n_active``). If the hard rows cannot be met inside the trust
        region, the QP is solved once more with the whole thrust range (the ECBF rows screened anew for it), then
        without the tilt and body-rate rows, then without the arena rows.
        """
        nb = H.shape[0]
        rows = self._screen_rows(bl[nb:], bu[nb:], A, bl[:self.nu_total], bu[:self.nu_total])
        keep = np.concatenate([np.arange(nb), nb + rows])
        A_k, bu_k, bl_k = A[rows], bu[keep], bl[keep]
        sense = np.zeros(len(keep), dtype=np.int32)
        prev = self._active_set.get(n_active)
        if prev is not None:
            lam = prev[keep]
            sense[lam != 0.0] = DAQP_ACTIVE
            sense[lam < 0.0] |= DAQP_LOWER
        z, _, exitflag, info = daqp.solve(H, f, A_k, bu_k, bl_k, sense, iter_limit=QP_ITERATION_LIMIT)
        if exitflag == DAQP_EXIT_INFEASIBLE:
            nu = self.nu_total
            bu_d, bl_d = (self._umax - U).reshape(-1), (self._umin - U).reshape(-1)
            rows = self._screen_rows(bl[nb:], bu[nb:], A, bl_d, bu_d)
            keep = np.concatenate([np.arange(nb), nb + rows])
            A_k, bu_k, bl_k = A[rows], bu[keep], bl[keep]
            bu_k[:nu], bl_k[:nu] = bu_d, bl_d
            self._log(logging.INFO, "trust", "hard constraints unreachable within the trust region: solving over the "
                      "whole thrust range")
            z, _, exitflag, info = daqp.solve(H, f, A_k, bu_k, bl_k, np.zeros(len(keep), dtype=np.int32),
                                              iter_limit=QP_ITERATION_LIMIT)
        n, ns = self.n, self._n_state_rows
        for (first, last), label in (((n, 5 * n), "tilt and body-rate"), ((n, ns), "tilt, body-rate and arena")):
            if exitflag != DAQP_EXIT_INFEASIBLE:
                break
            # The state is already outside these limits and cannot be brought back within one horizon: solve this
            # step without their rows (their exact violation still weighs in the merit).
            kept = np.flatnonzero((rows < first) | (rows >= last))
            sub = np.concatenate([np.arange(nb), nb + kept])
            self._log(logging.WARNING, "hard", "hard state constraints infeasible: solving this step without the %s "
                      "rows", label)
            z, _, exitflag, info = daqp.solve(H, f, A_k[kept], bu_k[sub], bl_k[sub], np.zeros(len(sub), dtype=np.int32),
                                              iter_limit=QP_ITERATION_LIMIT)
            keep = np.concatenate([np.arange(nb), nb + rows[kept]])
        if exitflag < 1 or not np.all(np.isfinite(z)):
            self._active_set.pop(n_active, None)  # start the next solve of this layout from scratch
            self._log(logging.WARNING, "qp", "QP solver failed (DAQP exit flag %d)", exitflag)
            return None
        full = np.zeros(len(bu))
        full[keep] = info["lam"]
        self._active_set[n_active] = full
        return np.array(z)

    def _screen_rows(self, lower: Array, upper: Array, A: Array, step_lower: Array, step_upper: Array) -> Array:
        """Indices of the constraint rows to hand to the QP (see :meth:`_solve_qp`).

        ``lower``/``upper`` are the rows' bounds, ``A`` the rows (their first ``4 N`` columns act on the thrust
        step ``d``) and ``step_lower <= d <= step_upper`` the step's bounds.
        """
        n, ns = self.n, self._n_state_rows
        keep = np.ones(len(lower), dtype=bool)
        if len(lower) > ns:
            # ECBF row r: A_r d + w s >= lower_r. Its smallest value over the step's box, with the slack at zero;
            # a row that holds there holds for every step the QP can take.
            a = A[ns:, : len(step_lower)]
            reach = np.minimum(a * step_lower, a * step_upper).sum(axis=1)
            keep[ns:] = reach < lower[ns:] + ECBF_SCREEN_MARGIN
        # Tilt rows: lower = cos(max_tilt) - cos(tilt); far when the tilt is below half the limit.
        keep[n: 2 * n] = lower[n: 2 * n] > self._cos_tilt - math.cos(0.5 * self.vehicle.max_tilt_rad)
        rate = slice(2 * n, 5 * n)
        # Rate rows: lower = -max - omega, upper = max - omega; far from both when |omega| is small.
        margin = np.minimum(upper[rate], -lower[rate])
        keep[rate] = margin < (1.0 - SCREEN_FRACTION) * self._rate_max
        if ns > 5 * n:
            arena = slice(5 * n, ns)
            keep[arena] = np.minimum(upper[arena], -lower[arena]) < SCREEN_DISTANCE_M
        return np.flatnonzero(keep)

    # ------------------------------------------------------------------ fallback
    def _fallback_output(self, t_s: float, x0: Array, start: float, why: str) -> ControlOutput:
        """Replay the previous plan while it is fresh, else brake; never raises."""
        x_safe = np.nan_to_num(x0)
        predicted = np.tile(x_safe, (self.n + 1, 1))
        command = None
        if self._u_plan is not None and self._t_plan is not None and t_s - self._t_last_good <= PLAN_REUSE_S \
                and np.all(np.isfinite(x0)):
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

