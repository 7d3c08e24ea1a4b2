"""The paper's decentralized ECBF-NMPC, solved by safeguarded SQP on a condensed problem.

Optimal control problem (one vehicle, horizon ``N`` intervals of ``dt``; paper section IV-B):

- decision variables: the motor thrusts ``U = [u_0 ... u_{N-1}]`` (4 N), piecewise constant; the states follow by
  integrating the full rigid-body model (:mod:`flightstack.model.quadrotor`) with RK4 from the measured state
  (single shooting, so the QP has only 4 N primal variables plus slacks);
- cost: ``sum_k |x_k - x*_k|_Q^2 + |u_k - u*_k|_R^2`` with a terminal weight, ``x*`` from the minimum-jerk reference
  (position, velocity, the flat attitude of the reference acceleration) and ``u*`` its flat thrust;
- constraints: motor thrusts, tilt, body rates and the arena (floor, walls, ceiling) are hard (the flight envelope
  in which the model holds); the speed limit ``|v_k| <= v_max`` has one slack (and is linearized along a direction,
  see :meth:`EcbfNmpc._speed_rows`); one ECBF ``G_jk >= 0`` per detected neighbour ``j`` at the nodes
  ``k = 1 .. N-1``, and with ``controller.ecbf_first_node`` (the paper's form) also at node 0, the measured state
  under the applied input, where ``G`` is linear in the input; with the true or the paper's conservative relative
  velocity and constant-velocity neighbours (:mod:`flightstack.control.ecbf`), softened by one slack per
  neighbour. The slacks carry exact L1 penalties: the
  solution equals the hard-constrained one whenever that is feasible.

Neighbours enter through a fixed number of constraint slots (``max_constraints``), so the compiled problem never
changes: the C code evaluates every slot and only the rows of occupied slots are handed to the QP.

Solution strategy (the speed/safety trade-off of ``shared/notes/nmpc_solver_notes.md``): a *trust-region real-time
iteration*.

1. Gauss-Newton SQP on the condensed problem, warm-started from the previous solution shifted by the elapsed time;
   the dense QP (4 N thrust steps plus one slack per neighbour and one for the speed limit) is solved by DAQP, a
   dual active-set solver, warm-started from the previous active set. Hard rows that cannot become active within
   one step (tilt and body rates well below their limits, walls far away) are screened out.
2. Without neighbours in range this is a plain real-time iteration: one linearization, one QP, one full step.
   With neighbours in range every step is checked against the *exact nonlinear* ECBF. A quadrotor's position is a
   strongly nonlinear function of its motor thrusts over one second (thrust differences act through the attitude),
   so a full QP step can promise barrier satisfaction that the rollout does not deliver; this is what cost the
   one-iteration RTI prototypes up to 0.7 m of the safety distance. Each step is therefore confined to a trust
   region on the thrust change and applied only if the exact-penalty (L1) merit of the rolled-out plan falls by a
   fair share of what the QP predicted. A rejected step first gets a second-order correction (the QP once more,
   its bounds shifted by the overshoot the rollout showed: steps that meet a limit in the QP overshoot it
   slightly and would be rejected at any radius); if that fails too, the previous plan (shifted) is kept and the
   region shrinks, which carries over to the next control step. Because the QP minimizes a model of that same merit (an
   Sl1QP method), steps are accepted whenever the linearization is trustworthy. By default a control step runs one
   such iteration when its result keeps the promises of the QP and a second one otherwise
   (``max_sqp_iterations = 2``).
3. Outside the flight envelope (tilt or body rates well beyond their limits) the linearization is not trusted:
   the braking controller's attitude loop takes over until the vehicle is back inside.
4. A QP failure or a non-finite state never raises: the previous plan (shifted) is reused while it is fresh, and
   after that the braking controller takes over; the step is reported as infeasible.

Measured with ``flightstack bench nmpc`` (the notes' squeeze scene): see the closing notes of the core issue and
``tools/bench_acados.py`` for the side-by-side comparison.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import daqp
import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack.control import ecbf
from flightstack.control.codegen import build_function, source_digest
from flightstack.control.deadlock import StuckDetector, right_hand_offset, side_step_goal
from flightstack.control.fallback import BrakingController, Hazards
from flightstack.model import quadrotor
from flightstack.model.flatness import flat_attitude

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from flightstack.config import ControllerConfig, VehicleConfig

Array = NDArray[np.float64]

#: RK4 steps per shooting interval (one step over 0.1 s keeps rotations at 6 rad/s accurate to ~1e-3).
RK4_SUBSTEPS = 1
#: Bump when the generated functions change so cached compiled code is rebuilt.
FORMULATION_VERSION = "condensed-ss-v13"
#: Slot parameters: other entity's position (3), velocity (3), required distance D (1).
SLOT_PARAMS = 7
#: Exact (L1) penalties of the slack variables, which are shared by the merit function so that the QP minimizes a
#: model of the merit (an Sl1QP method): per m^2 of ECBF violation (G / alpha1, one slack per neighbour), per unit
#: of relative speed violation, and per unit of an exact violation of the hard constraints (tilt in cosine, body
#: rate in rad/s, arena in m) along a nonlinear rollout.
ECBF_PENALTY = 1e5
LIMIT_PENALTY = 1e4
HARD_PENALTY = 1e6
#: Small quadratic penalty on the slacks (keeps the QP Hessian positive definite).
SLACK_QUADRATIC = 1e2
#: A nonlinear ECBF violation below this (m^2, G / alpha1) counts as satisfied, and so does a QP slack below
#: ``SLACK_TOLERANCE``.
ECBF_TOLERANCE = 1e-4
SLACK_TOLERANCE = 1e-6
#: Arena walls are kept this far beyond the vehicle radius (m).
ARENA_MARGIN_M = 0.1
#: What DAQP takes as an infinite bound.
INF = 1e30
#: DAQP exit flag of an infeasible problem, and iteration cap.
DAQP_EXIT_INFEASIBLE = -1
QP_ITERATION_LIMIT = 1000
#: Below this fraction of the speed limit a node's speed row points towards its reference, not along its velocity.
SPEED_DIRECTION_MIN = 0.2
#: Hard rows screened out of the QP: body rates below this fraction of the limit, arena walls farther than this.
SCREEN_FRACTION = 0.5
SCREEN_DISTANCE_M = 1.5
#: ECBF rows whose smallest value over the step's bounds exceeds their bound by more than this are screened out.
ECBF_SCREEN_MARGIN = 1e-6
#: DAQP warm-start flags of an active constraint and of an active lower bound.
DAQP_ACTIVE = 1
DAQP_LOWER = 2
#: Trust region on the thrust change of one SQP iteration (N): initial, smallest, largest.
TRUST_INIT_N = 1.0
TRUST_MIN_N = 0.05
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


@functools.lru_cache(maxsize=8)
def ecbf_node_weights(n_nodes: int) -> Array:
    """How much of a neighbour's slack relaxes its ECBF at each node: ``k / K`` for node ``k`` of ``K``, shape (K,).

    One slack per neighbour is shared by its nodes (a small QP); weighting it by node keeps a violation that is
    unavoidable late in the horizon (a neighbour predicted to keep coming) from relaxing the near-term nodes, which
    decide the command, for free.
    """
    weights = np.arange(1, n_nodes + 1) / n_nodes
    weights.flags.writeable = False  # shared by every caller
    return weights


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


@dataclass
class _Plan:
    """A plan ``U`` (N, 4) rolled out: states ``X`` (N, 13) at nodes 1..N, its cost, the merit's penalty of the
    state constraints along it, and ``G`` (K, n_active), the exact ``G / alpha1`` (m^2) at the K ECBF nodes.

    Treated as immutable: the merit is computed once and cached."""

    U: Array
    X: Array
    cost: float
    state_penalty: float
    G: Array

    @functools.cached_property
    def ecbf_violation(self) -> float:
        """Sum over neighbours of the largest node-weighted exact ECBF violation along the plan (m^2).

        Node ``k`` of ``K`` is weighted by ``K / k`` (see :func:`ecbf_node_weights`): a violation in the near future
        costs more than the same one at the end of the horizon.
        """
        if not self.G.size:
            return 0.0
        return float(np.sum(np.max(np.maximum(0.0, -self.G) / ecbf_node_weights(self.G.shape[0])[:, None], axis=0)))

    @functools.cached_property
    def merit(self) -> float:
        """Exact-penalty merit: cost + L1 penalties of the constraint violations."""
        if not np.all(np.isfinite(self.X)):
            return math.inf
        return self.cost + self.state_penalty + ECBF_PENALTY * self.ecbf_violation


@dataclass
class _Linearization:
    """The QP data around a plan: ``S`` (13 N, 4 N) with ``S[13 k + i, 4 j + l] = d x_{k+1, i} / d u_{j, l}``, the
    cost gradient ``grad`` (4 N), the state-constraint rows (n_state, 4 N) with bounds (``lower <= rows d <=
    upper``), the ECBF gradients ``dG`` (K, n_active, 17) in ``(x_k, u_k)`` and the unit directions (N, 3) of the
    speed rows."""

    S: Array
    grad: Array
    rows: Array
    lower: Array
    upper: Array
    dG: Array
    speed_dir: Array

    @property
    def finite(self) -> bool:
        """False when a diverging rollout left non-finite sensitivities or gradients."""
        return bool(np.isfinite(self.S).all() and np.isfinite(self.grad).all() and np.isfinite(self.rows).all())


def _merit_ratio(plan: _Plan, trial: _Plan, predicted: float) -> float:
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
        self._first_predicted = int(controller.ecbf_first_node)  # index of the first ECBF node after node 0
        self.nu_total = 4 * self.n
        self._hover_n = quadrotor.hover_thrust_n(vehicle)
        self._umin = vehicle.motor_thrust_min_n
        self._umax = vehicle.motor_thrust_max_n
        self._arena: Array | None = None
        if arena_min_m is not None and arena_max_m is not None:
            keep = vehicle.radius_m + ARENA_MARGIN_M
            self._arena = np.concatenate([np.asarray(arena_min_m, dtype=float) + keep,
                                          np.asarray(arena_max_m, dtype=float) - keep])
        self._n_state_rows = 5 * self.n + (3 * self.n if self._arena is not None else 0)
        self._arena_param = self._arena if self._arena is not None else np.zeros(6)  # the same array when set
        self._floor_limit_m = float(self._arena[2]) if self._arena is not None else -math.inf
        self._yaw_half = np.array([math.cos(self.yaw_rad / 2.0), math.sin(self.yaw_rad / 2.0)])
        self._compile = compile_code
        self._layout()
        self._build()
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

    # ------------------------------------------------------------------ build
    def _layout(self) -> None:
        """Weights and the index arrays the QP assembly reuses every step."""
        w = self.config.weights
        q_diag = np.concatenate([w.position, w.velocity, w.attitude, w.body_rate]).astype(float)
        q_nodes = np.tile(q_diag, (self.n, 1))
        q_nodes[-1] *= w.terminal_factor
        self._q_nodes = q_nodes  # (N, 13)
        self._sqrt_q_col = np.sqrt(q_nodes).reshape(-1, 1)
        self._r = float(w.thrust)
        self._diag = np.diag_indices(self.nu_total)
        n, k = self.n, self.n_ecbf_nodes
        # ECBF row of node k and slot j: d G / dU = dG/dx_k S_k + dG/du_k E_k, computed as one batched product
        # with the augmented sensitivity [S_k; E_k] (17 x 4N) whose E_k part never changes (nor does S_0 = 0).
        self._s_aug = np.zeros((k, 17, self.nu_total))
        for kk, node in enumerate(self.ecbf_nodes):
            self._s_aug[kk, 13:17, 4 * node: 4 * node + 4] = np.eye(4)
        self._no_rows = np.zeros((k, 0))
        self._no_grad = np.zeros((k, 0, 17))
        self._slack_cols: dict[int, Array] = {}
        node_rows = 8 * np.arange(n)[:, None]
        order = [node_rows[:, 0], node_rows[:, 0] + 1, (node_rows + np.arange(2, 5)).reshape(-1)]
        if self._arena is not None:
            order.append((node_rows + np.arange(5, 8)).reshape(-1))
        self._row_order = np.concatenate(order)
        nu = self.nu_total
        self._slack_diag = {na: (np.arange(nu, nu + na + 1), np.arange(nu, nu + na + 1))
                            for na in range(self.m_slots + 1)}
        self._cos_tilt = math.cos(self.vehicle.max_tilt_rad)
        self._cos_recover = math.cos(min(math.pi, RECOVERY_TILT_FACTOR * self.vehicle.max_tilt_rad))
        self._rate_max = self.vehicle.max_body_rate_rad_s

    def _build(self) -> None:
        """Generate, compile (cached) and load the four C functions of the controller."""
        n, m, k = self.n, self.m_slots, self.n_ecbf_nodes
        vehicle_key = {name: getattr(self.vehicle, name) for name in (
            "mass_kg", "inertia_kg_m2", "arm_length_m", "yaw_torque_coefficient_m", "motor_thrust_min_n",
            "motor_thrust_max_n", "max_body_rate_rad_s", "max_tilt_rad")}
        key = "|".join([
            FORMULATION_VERSION, repr(vehicle_key),
            repr((n, self.dt, m, self.ecbf_nodes.tolist(), self.config.alpha1, self.config.alpha2,
                  self.config.v_max_m_s, RK4_SUBSTEPS, ecbf.NORM_EPS, self._arena is not None,
                  self.config.relative_velocity)),
            repr(self._q_nodes.tolist()), repr(self._r), _source_digest(),
        ])
        shapes = {
            "fs_nmpc_lin": ([(13, 1), (4, n), (9, n), (2, 1), (6, 1)],
                            [(13, n), (13 * n, 4 * n), (4 * n, 1), (8 * n, 4 * n), (13, n), (4, n), (8, n), (1, 1),
                             (1, 1)]),
            "fs_nmpc_roll": ([(13, 1), (4, n), (13, n), (4, n), (6, 1)], [(13, n), (1, 1), (1, 1)]),
            "fs_nmpc_ecbf": ([(13, 1), (13, n), (4, n), (SLOT_PARAMS, m)], [(m * k, 1), (m * k, 17)]),
            "fs_nmpc_ecbf_value": ([(13, 1), (13, n), (4, n), (SLOT_PARAMS, m)], [(m * k, 1)]),
        }
        makers = {"fs_nmpc_lin": lambda: self._make_rollout(True), "fs_nmpc_roll": lambda: self._make_rollout(False),
                  "fs_nmpc_ecbf": lambda: self._make_barrier(True),
                  "fs_nmpc_ecbf_value": lambda: self._make_barrier(False)}
        infos = {}
        for name, (ins, outs) in shapes.items():
            fn, infos[name] = build_function(makers[name], key, name, ins, outs, compile_code=self._compile)
            setattr(self, "_" + name.removeprefix("fs_nmpc_"), fn)
        self.build_info = {
            "build_s": sum(float(i["build_s"]) for i in infos.values()),
            "cached": all(bool(i["cached"]) for i in infos.values()),
            "backend": infos["fs_nmpc_lin"]["backend"],
        }
        log.info("NMPC functions ready in %.2f s (cached=%s, %s)", self.build_info["build_s"],
                 self.build_info["cached"], self.build_info["backend"])

    def _make_rollout(self, linearize: bool):
        """RK4 rollout of nodes 1..N from ``x0`` under ``U`` and the state-constraint quantities at each node.

        With ``linearize``: ``(x0, U, ref, yaw_half, arena) -> (X, S, grad, rows, x_ref, u_ref, c, cost,
        penalty)``: the condensed sensitivities ``S`` (13 N, 4 N), ``S[13 k + i, 4 j + l] = d x_{k+1, i} / d u_{j, l}``
        (recursion ``S_{k+1} = A_k S_k + B_k E_k`` over each interval's Jacobians), the tracking cost's gradient
        (4 N), the rows ``d c_k / d U`` (8 N, 4 N, node-major) of the constrained quantities ``c_k = [|v|^2,
        cos(tilt), omega (3), p (3)]`` whose values are ``c`` (8, N), the node references ``x_ref``/``u_ref``
        (attitude and thrust from the reference acceleration by differential flatness; ``ref`` (9, N) is the
        reference position, velocity and acceleration at nodes 1..N), and the plan's cost and penalty (below).
        Without: ``(x0, U, x_ref, u_ref, arena) -> (X, cost, penalty)``, for the merit of trial steps: the tracking
        cost ``0.5 (sum |x_k - x*_k|_Q^2 + R |u_k - u*_k|^2)`` and the merit's penalty of the state constraints
        (weighted by ``LIMIT_PENALTY`` and ``HARD_PENALTY``: the relative speed violation, and the largest tilt
        (cosine), body-rate (rad/s) and arena (m) violation).
        """
        import casadi as ca

        f = quadrotor.casadi_dynamics(self.vehicle)
        xk = ca.SX.sym("xk", 13)
        uk = ca.SX.sym("uk", 4)
        h = self.dt / RK4_SUBSTEPS
        x = xk
        for _ in range(RK4_SUBSTEPS):
            k1 = f(x, uk)
            k2 = f(x + 0.5 * h * k1, uk)
            k3 = f(x + 0.5 * h * k2, uk)
            k4 = f(x + h * k3, uk)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs = ca.SX.sym("xs", 13)
        v, qx, qy = xs[3:6], xs[7], xs[8]
        c_of = ca.vertcat(ca.dot(v, v), 1.0 - 2.0 * (qx * qx + qy * qy), xs[10:13], xs[0:3])
        c_fun = ca.Function("node_c", [xs], [c_of, ca.jacobian(c_of, xs)])
        c_val, c_jac = c_fun(x)
        if linearize:
            step = ca.Function("rk4", [xk, uk], [x, ca.jacobian(x, xk), ca.jacobian(x, uk), c_val, c_jac])
        else:
            step = ca.Function("rk4", [xk, uk], [x, c_val])
        x0 = ca.MX.sym("x0", 13)
        U = ca.MX.sym("U", 4, self.n)
        outs: dict[str, list] = {"X": [], "A": [], "B": [], "c": [], "cj": []}
        x = x0
        for k in range(self.n):
            if linearize:
                x, a, b, c, cj = step(x, U[:, k])
                outs["A"].append(a)
                outs["B"].append(b)
                outs["cj"].append(cj)
            else:
                x, c = step(x, U[:, k])
            outs["X"].append(x)
            outs["c"].append(c)
        X, C = ca.horzcat(*outs["X"]), ca.horzcat(*outs["c"])
        arena = ca.MX.sym("arena", 6)

        def cost_and_penalty(x_ref, u_ref):
            err, du = X - x_ref, U - u_ref
            cost = 0.5 * (ca.sum1(ca.sum2(ca.DM(self._q_nodes.T) * err * err)) + self._r * ca.sum1(ca.sum2(du * du)))
            v2, cos_max, rate_max = self.config.v_max_m_s ** 2, self._cos_tilt, self._rate_max
            soft = ca.mmax(ca.vertcat(0, ca.vec((C[0, :] - v2) / v2)))
            hard = [ca.vec(cos_max - C[1, :]), ca.vec(ca.fabs(C[2:5, :]) - rate_max)]
            if self._arena is not None:
                hard += [ca.vec(ca.repmat(arena[0:3], 1, self.n) - C[5:8, :]),
                         ca.vec(C[5:8, :] - ca.repmat(arena[3:6], 1, self.n))]
            return cost, LIMIT_PENALTY * soft + HARD_PENALTY * ca.mmax(ca.vertcat(0, *hard))

        if not linearize:
            x_ref = ca.MX.sym("x_ref", 13, self.n)
            u_ref = ca.MX.sym("u_ref", 4, self.n)
            return ca.Function("fs_nmpc_roll", [x0, U, x_ref, u_ref, arena], [X, *cost_and_penalty(x_ref, u_ref)])
        refk = ca.SX.sym("refk", 9)
        yh = ca.SX.sym("yh", 2)
        q_ref, thrust_ref = flat_attitude(ca, refk[6], refk[7], refk[8], yh[0], yh[1], self.vehicle.mass_kg)
        x_ref = ca.vertcat(refk[0:6], *q_ref, 0, 0, 0)
        u_ref = ca.fmin(ca.fmax(thrust_ref / 4.0, self._umin), self._umax) * ca.DM.ones(4)
        node_ref = ca.Function("node_ref", [refk, yh], [x_ref, u_ref]).map(self.n)
        ref = ca.MX.sym("ref", 9, self.n)
        yaw_half = ca.MX.sym("yaw_half", 2)
        XR, UR = node_ref(ref, ca.repmat(yaw_half, 1, self.n))
        # Condensing: S_{k+1} = A_k S_k + B_k E_k, node by node, with the cost gradient and constraint rows.
        n = self.n
        grad = self._r * (ca.vec(U) - ca.vec(UR))
        blocks, rows = [], []
        sens = None
        for k in range(n):
            a, b = ca.densify(outs["A"][k]), ca.densify(outs["B"][k])
            right = ca.MX(13, 4 * (n - k - 1))
            if sens is None:
                sens = ca.horzcat(b, right)
            else:
                sens = ca.horzcat(ca.mtimes(a, sens[:, : 4 * k]), b, right)
            blocks.append(sens)
            rows.append(ca.mtimes(ca.densify(outs["cj"][k]), sens))
            grad = grad + ca.mtimes(sens.T, ca.DM(self._q_nodes[k]) * (outs["X"][k] - XR[:, k]))
        outputs = [X, ca.vertcat(*blocks), grad, ca.vertcat(*rows), XR, UR, C, *cost_and_penalty(XR, UR)]
        return ca.Function("fs_nmpc_lin", [x0, U, ref, yaw_half, arena], [ca.densify(o) for o in outputs])

    def _make_barrier(self, with_gradient: bool):
        """``(x0, X, U, slots) -> G [, dG]``: ECBF of every slot at the ECBF nodes, and its gradient in ``(x_k, u_k)``.

        ``x0`` is the state at node 0, ``X`` (13, N) the states at nodes 1..N.
        """
        import casadi as ca

        f = quadrotor.casadi_dynamics(self.vehicle)
        xk = ca.SX.sym("xk", 13)
        uk = ca.SX.sym("uk", 4)
        prm = ca.SX.sym("prm", SLOT_PARAMS)
        tk = ca.SX.sym("tk")
        acc = f(xk, uk)[3:6]
        p_other = prm[0:3] + prm[3:6] * tk
        g_expr = ecbf.ecbf_constraint(ca, p_other - xk[0:3], prm[3:6] - xk[3:6], acc, prm[6],
                                      self.config.alpha1, self.config.alpha2,
                                      conservative=self.config.relative_velocity == "conservative") / self.config.alpha1
        outs = [g_expr, ca.jacobian(g_expr, ca.vertcat(xk, uk))] if with_gradient else [g_expr]
        g_fun = ca.Function("g_slot", [xk, uk, prm, tk], outs)
        m, nodes = self.m_slots, self.ecbf_nodes
        x0 = ca.MX.sym("x0", 13)
        X = ca.MX.sym("X", 13, self.n)
        U = ca.MX.sym("U", 4, self.n)
        slots = ca.MX.sym("slots", SLOT_PARAMS, m)
        # Columns in node-major order: column kk * m + j is slot j at node nodes[kk].
        xk_all = ca.horzcat(*[ca.repmat(x0 if k == 0 else X[:, k - 1], 1, m) for k in nodes])
        uk_all = ca.horzcat(*[ca.repmat(U[:, k], 1, m) for k in nodes])
        prm_all = ca.repmat(slots, 1, len(nodes))
        t_all = ca.DM(np.repeat(nodes * self.dt, m)).T
        res = g_fun.map(m * len(nodes))(xk_all, uk_all, prm_all, t_all)
        if not with_gradient:
            return ca.Function("fs_nmpc_ecbf_value", [x0, X, U, slots], [ca.densify(res.T)])
        g_all, grad_all = res
        grad = ca.reshape(grad_all, 17, m * len(nodes)).T
        return ca.Function("fs_nmpc_ecbf", [x0, X, U, slots], [ca.densify(g_all.T), ca.densify(grad)])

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
               n_active: int) -> tuple[_Plan, int, bool] | None:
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
            return _Plan(U=U_new, X=X_new, cost=plan.cost, state_penalty=plan.state_penalty, G=plan.G), 1, False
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
                self._trust_n = max(TRUST_MIN_N, 0.25 * min(self._trust_n, step_inf))
                continue
            if ratio > 0.75 and step_inf >= 0.9 * self._trust_n:
                self._trust_n = min(TRUST_MAX_N, 2.0 * self._trust_n)
            plan, lin, relaxed = trial, None, bool(np.max(slack, initial=0.0) > SLACK_TOLERANCE)
            # Stop once the exact ECBF violation along the new plan is no worse than the QP's slacks promised (zero
            # when the barriers are feasible): the linearization held. Otherwise iterate from the new plan.
            if plan.ecbf_violation <= float(np.sum(slack)) * (1.0 + PROMISE_SLACK) + ECBF_TOLERANCE:
                break
        return plan, iterations, relaxed

    def _corrected_step(self, plan: _Plan, lin: _Linearization, ctx: _Context,
                        qp: tuple[Array, Array, Array, Array, Array], z: Array,
                        trial: _Plan) -> tuple[Array, _Plan] | None:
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
            change = self._state_values(trial.X, lin.speed_dir) - self._state_values(plan.X, lin.speed_dir)
            change[:self.n] /= self.config.v_max_m_s ** 2  # the QP's speed rows are relative to the limit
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

    def _state_values(self, X: Array, speed_dir: Array) -> Array:
        """The constrained quantities of the state rows along the plan ``X`` (N, 13), in the rows' order: speed
        (``2 v_max e_k . v_k``, see :meth:`_speed_rows`), cos(tilt), body rates, position."""
        c = np.empty((self.n, 8))
        c[:, 0] = 2.0 * self.config.v_max_m_s * np.sum(speed_dir * X[:, 3:6], axis=1)
        c[:, 1] = 1.0 - 2.0 * (X[:, 7] ** 2 + X[:, 8] ** 2)
        c[:, 2:5] = X[:, 10:13]
        c[:, 5:8] = X[:, 0:3]
        return c.reshape(-1)[self._row_order]

    def _rollout(self, U: Array, ctx: _Context) -> _Plan:
        """Roll ``U`` (N, 4) out through the nonlinear model: states, cost, penalties, exact ECBF values."""
        X, cost, penalty = self._roll(ctx.x0, U.T, ctx.x_ref.T, ctx.u_ref.T, self._arena_param)
        X = X.T.copy()
        G = self._no_rows
        if ctx.n_active:
            G = self._ecbf_value(ctx.x0, X.T, U.T, ctx.slots)[0].reshape(self.n_ecbf_nodes, self.m_slots)
            G = G[:, :ctx.n_active].copy()
        return _Plan(U=U, X=X, cost=float(cost[0, 0]), state_penalty=float(penalty[0, 0]), G=G)

    def _linearize(self, x0: Array, U: Array, ref: Array, slots: Array,
                   n_active: int) -> tuple[_Plan, _Linearization, _Context]:
        """First evaluation of a control step: the rollout, its references and linearization."""
        X, S, grad, rows, XR, UR, C, cost, penalty = self._lin(x0, U.T, ref, self._yaw_half, self._arena_param)
        ctx = _Context(x0=x0, ref=ref, x_ref=XR.T.copy(), u_ref=UR.T.copy(), slots=slots, n_active=n_active)
        X = X.T.copy()
        G, dG = self._no_rows, self._no_grad
        if n_active:
            G, dG = self._ecbf(x0, X.T, U.T, slots)
            k, m = self.n_ecbf_nodes, self.m_slots
            G = G.reshape(k, m)[:, :n_active].copy()
            dG = dG.reshape(k, m, 17)[:, :n_active, :].copy()
        plan = _Plan(U=U, X=X, cost=float(cost[0, 0]), state_penalty=float(penalty[0, 0]), G=G)
        return plan, self._state_rows(S, grad, rows, C.T, dG, X, ref), ctx

    def _linearize_at(self, plan: _Plan, ctx: _Context) -> _Linearization:
        """Linearization around an accepted plan (later SQP iterations)."""
        _, S, grad, rows, _, _, C, _, _ = self._lin(ctx.x0, plan.U.T, ctx.ref, self._yaw_half, self._arena_param)
        dG = self._no_grad
        if ctx.n_active:
            _, dG = self._ecbf(ctx.x0, plan.X.T, plan.U.T, ctx.slots)
            dG = dG.reshape(self.n_ecbf_nodes, self.m_slots, 17)[:, :ctx.n_active, :].copy()
        return self._state_rows(S, grad, rows, C.T, dG, plan.X, ctx.ref)

    def _state_rows(self, S: Array, grad: Array, rows: Array, C: Array, dG: Array, X: Array,
                    ref: Array) -> _Linearization:
        """Order the constraint rows by group (speed, tilt, body rates, arena) and attach their bounds.

        ``rows`` (8 N, 4 N) is node-major ``d c_k / d U``, ``C`` (N, 8) the values ``c_k``, ``X`` (N, 13) the plan's
        states and ``ref`` (9, N) the reference at nodes 1..N. The speed rows replace ``d |v_k|^2 / d U`` by
        :meth:`_speed_rows`.
        """
        n = self.n
        inf = np.full(n, INF)
        speed_rows, speed_upper, speed_dir = self._speed_rows(S, X, ref)
        rows = rows[self._row_order]  # a copy; the speed rows come first
        rows[:n] = speed_rows
        lower = [-inf, self._cos_tilt - C[:, 1], (-self._rate_max - C[:, 2:5]).reshape(-1)]
        upper = [speed_upper, inf, (self._rate_max - C[:, 2:5]).reshape(-1)]
        if self._arena is not None:
            lower.append((self._arena[0:3] - C[:, 5:8]).reshape(-1))
            upper.append((self._arena[3:6] - C[:, 5:8]).reshape(-1))
        return _Linearization(S=np.array(S), grad=grad[:, 0].copy(), rows=rows,
                              lower=np.concatenate(lower), upper=np.concatenate(upper), dG=dG, speed_dir=speed_dir)

    def _speed_rows(self, S: Array, X: Array, ref: Array) -> tuple[Array, Array, Array]:
        """The speed limit ``|v_k| <= v_max`` linearized along a direction ``e_k`` per node: ``e_k . v_k <= v_max``.

        ``|v|^2`` has no gradient at rest, so its tangent lets a QP step from hover accelerate to any speed; any unit
        ``e_k`` gives a necessary condition of the limit instead, and the tangent of ``|v|`` when ``e_k = v_k /
        |v_k|``. Below ``SPEED_DIRECTION_MIN`` of the limit the node's direction towards its reference position is
        taken (where the step will go), or the row is left out (zero) when the plan sits on it. The rows stand for
        ``|v_k|^2`` by its tangent at the limit, ``2 v_max e_k . v_k - v_max^2``, so that the QP's speed slack keeps
        the merit's measure ``(|v|^2 - v_max^2) / v_max^2`` to first order.

        Returns
        -------
        rows : ndarray, shape (N, 4 N)
        upper : ndarray, shape (N,)
        directions : ndarray, shape (N, 3)
            The unit ``e_k`` (zero where the row is left out).
        """
        n, v_max = self.n, self.config.v_max_m_s
        v = X[:, 3:6]
        scale = 2.0 * v_max
        with np.errstate(invalid="ignore", over="ignore"):  # a diverged rollout: non-finite rows, see ``finite``
            slow = np.linalg.norm(v, axis=1) < SPEED_DIRECTION_MIN * v_max
            e = np.where(slow[:, None], ref[0:3, :].T - X[:, 0:3], v)
            size = np.linalg.norm(e, axis=1)
            e = np.divide(e, size[:, None], out=np.zeros_like(e), where=size[:, None] > 1e-9)
            rows = np.einsum("ki,kij->kj", e, S.reshape(n, 13, -1)[:, 3:6, :]) * scale
            return rows, (v_max - np.sum(e * v, axis=1)) * scale, e

    def _model_merit(self, plan: _Plan, lin: _Linearization, qp: tuple[Array, Array, Array, Array, Array],
                     z: Array) -> float:
        """The merit the QP's linear-quadratic model predicts for its solution ``z = [d, slacks]``."""
        H, f, _, _, _ = qp
        nu = self.nu_total
        d = z[:nu]
        cost = plan.cost + float(lin.grad @ d + 0.5 * d @ (H[:nu, :nu] @ d))
        return cost + float(f[nu:] @ z[nu:])

    def _qp(self, plan: _Plan, lin: _Linearization, ctx: _Context,
            trust_n: float) -> tuple[Array, Array, Array, Array, Array]:
        """The condensed QP in ``z = [d (4 N), s_ecbf (n_active), s_speed]``, ``d`` the thrust step.

        ``min 0.5 z'Hz + f'z`` subject to ``bl <= [z; A z] <= bu``. Rows: speed (N), relative to the limit, softened
        by ``s_speed``; tilt (N), body rates (3 N) and arena (3 N, if any), hard; the ECBF rows (K x n_active),
        each softened by its neighbour's slack.
        """
        nu, n, n_active = self.nu_total, self.n, ctx.n_active
        nv = nu + n_active + 1
        J = lin.S * self._sqrt_q_col
        H = np.zeros((nv, nv))
        H[:nu, :nu] = J.T @ J
        H[self._diag] += self._r
        H[self._slack_diag[n_active]] = SLACK_QUADRATIC
        f = np.empty(nv)
        f[:nu] = lin.grad
        f[nu: nu + n_active] = ECBF_PENALTY
        f[-1] = LIMIT_PENALTY
        ns = self._n_state_rows
        A = np.zeros((ns + self.n_ecbf_nodes * n_active, nv))
        lo = np.empty(A.shape[0])
        up = np.empty(A.shape[0])
        scale = 1.0 / self.config.v_max_m_s ** 2  # the speed rows, relative to the limit
        A[:n, :nu] = lin.rows[:n] * scale
        lo[:n] = lin.lower[:n] * scale
        up[:n] = lin.upper[:n] * scale
        A[:n, -1] = -1.0  # speed: row - s <= upper
        A[n:ns, :nu] = lin.rows[n:]
        lo[n:ns] = lin.lower[n:]
        up[n:ns] = lin.upper[n:]
        if n_active:
            k0 = self._first_predicted
            self._s_aug[k0:, :13, :] = lin.S.reshape(n, 13, nu)[self.ecbf_nodes[k0:] - 1]
            A[ns:, :nu] = np.matmul(lin.dG, self._s_aug).reshape(-1, nu)
            A[ns:, nu: nu + n_active] = self._slack_columns(n_active)
            lo[ns:] = -plan.G.reshape(-1)
            up[ns:] = INF
        U = plan.U
        bl = np.concatenate([np.maximum(self._umin - U, -trust_n).reshape(-1), np.zeros(n_active + 1)])
        bu = np.concatenate([np.minimum(self._umax - U, trust_n).reshape(-1), np.full(n_active + 1, INF)])
        return H, f, A, np.concatenate([bu, up]), np.concatenate([bl, lo])

    def _slack_columns(self, n_active: int) -> Array:
        """The ECBF rows' slack columns: row ``kk * n_active + j`` uses slack ``j`` with the weight of node ``kk``,
        shape (K n_active, n_active)."""
        cols = self._slack_cols.get(n_active)
        if cols is None:
            weights = ecbf_node_weights(self.n_ecbf_nodes)
            cols = self._slack_cols[n_active] = np.kron(weights[:, None], np.eye(n_active))
        return cols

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


def _source_digest() -> str:
    """Hash of the modules whose expressions end up in the generated C function (with FORMULATION_VERSION)."""
    here = Path(__file__).resolve().parent
    return source_digest([here / "ecbf.py", here.parent / "model" / "quadrotor.py"])
