"""The paper's decentralized ECBF-NMPC, solved by safeguarded SQP on a condensed problem.

Optimal control problem (one vehicle, horizon ``N`` intervals of ``dt``; paper section IV-B):

- decision variables: the motor thrusts ``U = [u_0 ... u_{N-1}]`` (4 N), piecewise constant; the states follow by
  integrating the full rigid-body model (:mod:`flightstack.model.quadrotor`) with RK4 from the measured state
  (single shooting, so the QP has only 4 N primal variables plus slacks);
- cost: ``sum_k |x_k - x*_k|_Q^2 + |u_k - u*_k|_R^2`` with a terminal weight, ``x*`` from the minimum-jerk reference
  (position, velocity, the flat attitude of the reference acceleration) and ``u*`` its flat thrust;
- constraints: motor thrusts, body rates and the arena (floor, walls, ceiling) are hard; the speed limit
  ``|v_k| <= v_max`` and the tilt limit share one slack; one ECBF ``G_jk >= 0`` per detected neighbour ``j`` at the
  nodes ``k = 1 .. N-1``, with the conservative relative velocity and constant-velocity neighbours
  (:mod:`flightstack.control.ecbf`), softened by one slack per neighbour. The slacks carry exact L1 penalties: the
  solution equals the hard-constrained one whenever that is feasible.

Neighbours enter through a fixed number of constraint slots (``max_constraints``), so the compiled problem never
changes: the C code evaluates every slot and only the rows of occupied slots are handed to the QP.

Solution strategy (the speed/safety trade-off of ``shared/notes/nmpc_solver_notes.md``):

1. Gauss-Newton SQP, warm-started from the previous solution shifted by the elapsed time; the condensed dense QP
   (4 N variables) is solved by DAQP, a dual active-set solver, warm-started from the previous active set.
2. Without neighbours in range this is a real-time iteration: one linearization, one QP, one full step.
3. With neighbours in range every step is checked against the *exact nonlinear* ECBF: the new thrusts are rolled
   out through the nonlinear model and ``G`` re-evaluated at every node. A quadrotor's position is a strongly
   nonlinear function of its motor thrusts over one second (thrust differences act through the attitude), so a full
   QP step can promise barrier satisfaction that the rollout does not deliver: this is what cost the one-iteration
   RTI prototypes up to 0.7 m of the safety distance. Steps are therefore kept inside a trust region on the thrust
   change and accepted only when an exact-penalty (L1) merit function falls by a fair share of what the QP
   predicted; the radius adapts and carries over between control steps. Iterations stop as soon as a step inside
   the region leaves the exact ECBF satisfied, and never exceed ``max_sqp_iterations``.
4. A QP failure or a non-finite state never raises: the previous plan (shifted) is reused while it is fresh, and
   after that a braking controller takes over; the step is reported as infeasible.
"""

from __future__ import annotations

import hashlib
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
from flightstack.control.codegen import build_function
from flightstack.control.fallback import BrakingController
from flightstack.model import quadrotor
from flightstack.model.flatness import flat_attitude

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from flightstack.config import ControllerConfig, VehicleConfig

Array = NDArray[np.float64]

#: RK4 steps per shooting interval (one step over 0.1 s keeps rotations at 6 rad/s accurate to ~1e-3).
RK4_SUBSTEPS = 1
#: Bump when the generated functions change so cached compiled code is rebuilt.
FORMULATION_VERSION = "condensed-ss-v7"
#: Slot parameters: other entity's position (3), velocity (3), required distance D (1).
SLOT_PARAMS = 7
#: Exact (L1) penalties of the slack variables, which are shared by the merit function so that the QP minimizes a
#: model of the merit (an Sl1QP method): per m^2 of ECBF violation (G / alpha1, one slack per neighbour), per unit
#: of the relative speed/tilt violation (one slack shared by both), and per unit of an exact violation of the hard
#: constraints (body rate in rad/s, arena in m) along a nonlinear rollout.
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
#: Trust region on the thrust change of one SQP iteration (N): initial, smallest, largest.
TRUST_INIT_N = 1.0
TRUST_MIN_N = 0.05
TRUST_MAX_N = 4.0
#: Factor by which the trust radius regrows at the start of each control step.
TRUST_REGROWTH = 2.0
#: Accept an SQP step when the merit falls by at least this fraction of the QP's predicted decrease.
TRUST_ACCEPT = 0.1
#: Stop iterating once an accepted step changes no thrust by more than this (N).
STEP_TOLERANCE_N = 0.02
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

    @property
    def infeasible(self) -> bool:
        """True when the step could not satisfy the hard problem (relaxed, reused or braking)."""
        return self.status != "ok"


@dataclass
class _Linearization:
    """Everything one evaluation of the plan ``U`` gives the SQP (shapes for N intervals, K = N - 1 ECBF nodes).

    ``X`` (N, 13) states at nodes 1..N; ``S`` (13 N, 4 N) sensitivities ``d x_{k+1, i} / d u_{j, l}`` at row
    ``13 k + i``, column ``4 j + l``; ``cost`` and ``grad`` (4 N) of the tracking cost; ``rows`` (n_state, 4 N)
    with ``lower``/``upper`` (n_state,): the linearized speed, tilt, body-rate and arena constraints
    ``lower <= rows d <= upper``; ``state_penalty``: the merit's penalty of their exact violations;
    ``G`` (K, n_active) and ``dG`` (K, n_active, 17): ECBF values (``G / alpha1``, m^2) and gradients in
    ``(x_k, u_k)`` for the occupied slots.
    """

    X: Array
    S: Array
    cost: float
    grad: Array
    rows: Array
    lower: Array
    upper: Array
    state_penalty: float
    G: Array
    dG: Array

    @property
    def ecbf_violation(self) -> float:
        """Sum over neighbours of the largest exact ECBF violation along the plan (m^2)."""
        return float(np.sum(np.max(np.maximum(0.0, -self.G), axis=0))) if self.G.size else 0.0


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
        self.ecbf_nodes = np.arange(1, min(self.n, 5 + 1))  # nodes that carry the ECBF (they have an input)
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
        self._n_state_rows = 5 * self.n + (3 * self.n if self._arena is not None else 0)
        self._yaw_half = np.array([math.cos(self.yaw_rad / 2.0), math.sin(self.yaw_rad / 2.0)])
        self._compile = compile_code
        self._layout()
        self._build()
        self._fallback = BrakingController(vehicle, controller)
        self._u_plan: Array | None = None
        self._t_plan: float | None = None
        self._t_last_good: float = -math.inf
        self._trust_n = TRUST_INIT_N
        self._qp_models: dict[int, daqp.Model] = {}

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
        # Speed and tilt rows are made relative to their limits so that they can share one slack.
        self._limit_scale = np.concatenate([
            np.full(n, 1.0 / self.config.v_max_m_s ** 2),
            np.full(n, 1.0 / (1.0 - math.cos(self.vehicle.max_tilt_rad))),
        ])
        # ECBF row of node k and slot j: d G / dU = dG/dx_k S_k + dG/du_k E_k, computed as one batched product
        # with the augmented sensitivity [S_k; E_k] (17 x 4N) whose E_k part never changes.
        self._s_aug = np.zeros((k, 17, self.nu_total))
        for kk, node in enumerate(self.ecbf_nodes):
            self._s_aug[kk, 13:17, 4 * node: 4 * node + 4] = np.eye(4)
        self._no_rows = np.zeros((k, 0))
        self._no_grad = np.zeros((k, 0, 17))

    def _build(self) -> None:
        n, m, k = self.n, self.m_slots, self.n_ecbf_nodes
        vehicle_key = {name: getattr(self.vehicle, name) for name in (
            "mass_kg", "inertia_kg_m2", "arm_length_m", "yaw_torque_coefficient_m", "motor_thrust_min_n",
            "motor_thrust_max_n", "max_body_rate_rad_s", "max_tilt_rad")}
        key = "|".join([
            FORMULATION_VERSION, repr(vehicle_key),
            repr((n, self.dt, m, self.ecbf_nodes.tolist(), self.config.alpha1, self.config.alpha2,
                  self.config.v_max_m_s, RK4_SUBSTEPS, ecbf.NORM_EPS, self._arena is not None)),
            repr(self._q_nodes.tolist()), repr(self._r), _source_digest(),
        ])
        ns = self._n_state_rows
        self._dyn, info_dyn = build_function(
            self._make_dynamics, key, "fs_nmpc_dyn",
            [(13, 1), (4, n), (9, n), (2, 1), (6, 1)],
            [(13, n), (13 * n, 4 * n), (1, 1), (4 * n, 1), (ns, 4 * n), (ns, 1), (ns, 1), (1, 1)],
            compile_code=self._compile)
        self._bar, info_bar = build_function(
            self._make_barrier, key, "fs_nmpc_ecbf", [(13, n), (4, n), (SLOT_PARAMS, m)],
            [(m * k, 1), (m * k, 17)], compile_code=self._compile)
        self.build_info = {
            "build_s": float(info_dyn["build_s"]) + float(info_bar["build_s"]),
            "cached": bool(info_dyn["cached"] and info_bar["cached"]),
            "backend": info_dyn["backend"],
        }
        log.info("NMPC functions ready in %.2f s (cached=%s, %s)", self.build_info["build_s"],
                 self.build_info["cached"], self.build_info["backend"])

    def _make_dynamics(self):
        """``(x0, U, ref, yaw_half, arena) -> (X, S, cost, grad, rows, lower, upper, penalty)``.

        ``ref`` (9, N) is the reference position, velocity and acceleration at nodes 1..N; the attitude and thrust
        references follow from the acceleration by differential flatness. ``penalty`` is the merit's penalty of the
        state constraints' exact violations along the rollout (the largest relative speed/tilt violation and the
        largest hard violation, weighted). ``S`` comes from the recursion
        ``S_{k+1} = A_k S_k + B_k E_k`` over each interval's Jacobians (dense products in the generated C).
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
        step = ca.Function("rk4", [xk, uk], [x, ca.jacobian(x, xk), ca.jacobian(x, uk)])

        # Per-node reference state and thrust, and the node's constraint rows, as small SX functions.
        refk = ca.SX.sym("refk", 9)
        yh = ca.SX.sym("yh", 2)
        q_ref, thrust_ref = flat_attitude(ca, refk[6], refk[7], refk[8], yh[0], yh[1], self.vehicle.mass_kg)
        x_ref = ca.vertcat(refk[0:6], *q_ref, 0, 0, 0)
        u_ref = ca.fmin(ca.fmax(thrust_ref / 4.0, self._umin), self._umax) * ca.DM.ones(4)
        node_ref = ca.Function("node_ref", [refk, yh], [x_ref, u_ref])

        v, qx, qy, omega = xk[3:6], xk[7], xk[8], xk[10:13]
        speed = ca.dot(v, v)
        cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy)
        c_expr = ca.vertcat(speed, cos_tilt, omega, xk[0:3])
        node_con = ca.Function("node_con", [xk], [c_expr, ca.jacobian(c_expr, xk)])

        x0 = ca.MX.sym("x0", 13)
        U = ca.MX.sym("U", 4, self.n)
        ref = ca.MX.sym("ref", 9, self.n)
        yaw_half = ca.MX.sym("yaw_half", 2)
        arena = ca.MX.sym("arena", 6)
        n = self.n
        w = self.config.weights
        q_diag = ca.DM(self._q_nodes[0])
        v_max2 = self.config.v_max_m_s ** 2
        cos_max = math.cos(self.vehicle.max_tilt_rad)
        rate_max = self.vehicle.max_body_rate_rad_s
        xs, blocks = [], []
        cost = 0
        grad = self._r * ca.vec(U)  # + the state part below, minus R u_ref
        rows = {"speed": [], "tilt": [], "rate": [], "pos": []}
        bounds = {"speed": [], "tilt": [], "rate": [], "pos": []}
        viol_soft, viol_hard = [], []
        x = x0
        sens = None
        for k in range(n):
            x, a, b = step(x, U[:, k])
            xs.append(x)
            right = ca.MX(13, 4 * (n - k - 1))
            if sens is None:
                sens = ca.horzcat(ca.densify(b), right)
            else:
                sens = ca.horzcat(ca.mtimes(ca.densify(a), sens[:, : 4 * k]), ca.densify(b), right)
            blocks.append(sens)
            xr, ur = node_ref(ref[:, k], yaw_half)
            qw = q_diag * (w.terminal_factor if k == n - 1 else 1.0)
            err = x - xr
            du = U[:, k] - ur
            cost = cost + 0.5 * (ca.dot(qw * err, err) + self._r * ca.dot(du, du))
            grad = grad + ca.mtimes(sens.T, qw * err)
            grad[4 * k: 4 * k + 4] = grad[4 * k: 4 * k + 4] - self._r * ur
            c_val, c_jac = node_con(x)
            c_rows = ca.mtimes(c_jac, sens)
            rows["speed"].append(c_rows[0, :])
            bounds["speed"].append(ca.vertcat(-INF, v_max2 - c_val[0]))
            rows["tilt"].append(c_rows[1, :])
            bounds["tilt"].append(ca.vertcat(cos_max - c_val[1], INF))
            rows["rate"].append(c_rows[2:5, :])
            bounds["rate"].append(ca.horzcat(-rate_max - c_val[2:5], rate_max - c_val[2:5]).T)
            rows["pos"].append(c_rows[5:8, :])
            bounds["pos"].append(ca.horzcat(arena[0:3] - c_val[5:8], arena[3:6] - c_val[5:8]).T)
            viol_soft += [(c_val[0] - v_max2) / v_max2, (cos_max - c_val[1]) / (1.0 - cos_max)]
            viol_hard.append(ca.fabs(c_val[2:5]) - rate_max)
            if self._arena is not None:
                viol_hard += [arena[0:3] - c_val[5:8], c_val[5:8] - arena[3:6]]
        groups = ["speed", "tilt", "rate"] + (["pos"] if self._arena is not None else [])
        all_rows = ca.vertcat(*[ca.vertcat(*rows[g]) for g in groups])
        all_bounds = ca.horzcat(*[ca.horzcat(*bounds[g]) for g in groups])  # (2, n_state)
        penalty = LIMIT_PENALTY * ca.mmax(ca.vertcat(0, *viol_soft)) + HARD_PENALTY * ca.mmax(ca.vertcat(0, *viol_hard))
        outputs = [ca.horzcat(*xs), ca.vertcat(*blocks), cost, grad, all_rows, all_bounds[0, :].T,
                   all_bounds[1, :].T, penalty]
        return ca.Function("fs_nmpc_dyn", [x0, U, ref, yaw_half, arena], [ca.densify(o) for o in outputs])

    def _make_barrier(self):
        """``(X, U, slots) -> (G, dG)``: ECBF of every slot at nodes 1..N-1 and its gradient in ``(x_k, u_k)``."""
        import casadi as ca

        f = quadrotor.casadi_dynamics(self.vehicle)
        xk = ca.SX.sym("xk", 13)
        uk = ca.SX.sym("uk", 4)
        prm = ca.SX.sym("prm", SLOT_PARAMS)
        tk = ca.SX.sym("tk")
        acc = f(xk, uk)[3:6]
        p_other = prm[0:3] + prm[3:6] * tk
        g_expr = ecbf.ecbf_constraint(ca, p_other - xk[0:3], prm[3:6] - xk[3:6], acc, prm[6],
                                      self.config.alpha1, self.config.alpha2) / self.config.alpha1
        g_fun = ca.Function("g_slot", [xk, uk, prm, tk], [g_expr, ca.jacobian(g_expr, ca.vertcat(xk, uk))])
        m, nodes = self.m_slots, self.ecbf_nodes
        X = ca.MX.sym("X", 13, self.n)
        U = ca.MX.sym("U", 4, self.n)
        slots = ca.MX.sym("slots", SLOT_PARAMS, m)
        # Columns in node-major order: column kk * m + j is slot j at node nodes[kk].
        xk_all = ca.horzcat(*[ca.repmat(X[:, k - 1], 1, m) for k in nodes])
        uk_all = ca.horzcat(*[ca.repmat(U[:, k], 1, m) for k in nodes])
        prm_all = ca.repmat(slots, 1, len(nodes))
        t_all = ca.DM(np.repeat(nodes * self.dt, m)).T
        g_all, grad_all = g_fun.map(m * len(nodes))(xk_all, uk_all, prm_all, t_all)
        grad = ca.reshape(grad_all, 17, m * len(nodes)).T
        return ca.Function("fs_nmpc_ecbf", [X, U, slots], [ca.densify(g_all.T), ca.densify(grad)])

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
            Columns ``[p_j, v_j, D_j]``; unused columns are far away and never passed to the QP.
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
                required = d_s + self.vehicle.radius_m + o.radius_m
                candidates.append((dist - required, o, required))
        candidates.sort(key=lambda c: c[0])
        if len(candidates) > self.m_slots:
            log.warning("%d entities in range, only the %d closest enter the NMPC", len(candidates), self.m_slots)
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
            log.error("invalid state estimate %s: braking fallback", x0)
            return self._fallback_output(t_s, x0, start, "invalid state")
        x0[6:10] /= np.linalg.norm(x0[6:10])
        # q and -q are the same rotation: use the one in the reference's hemisphere (yaw-only reference).
        if x0[6] * self._yaw_half[0] + x0[9] * self._yaw_half[1] < 0.0:
            x0[6:10] = -x0[6:10]
        try:
            ref = self._reference(t_s, reference)
            slots, chosen = self.slot_parameters(x0, others)
            result = self._solve(t_s, x0, ref, slots, len(chosen))
        except Exception as exc:
            log.exception("NMPC step failed: %s", exc)
            return self._fallback_output(t_s, x0, start, f"exception: {exc}")
        if result is None:
            return self._fallback_output(t_s, x0, start, "QP failed")
        u_plan, lin, iterations, relaxed = result
        self._u_plan, self._t_plan, self._t_last_good = u_plan, t_s, t_s
        min_h = math.inf
        if chosen:
            p_rel = slots[0:3, : len(chosen)].T - x0[0:3]
            min_h = float(np.min(np.sum(p_rel * p_rel, axis=1) - slots[6, : len(chosen)] ** 2))
        max_violation = max(0.0, float(np.max(-lin.G, initial=0.0)))
        status = "relaxed" if (relaxed or max_violation > ECBF_TOLERANCE) else "ok"
        return ControlOutput(
            thrusts_n=np.clip(u_plan[0], self._umin, self._umax),
            predicted_states=np.vstack([x0, lin.X]),
            status=status,
            solve_ms=(time.perf_counter() - start) * 1e3,
            sqp_iterations=iterations,
            n_constraints=len(chosen),
            min_h_m2=min_h,
            min_g=float(np.min(lin.G, initial=math.inf)),
            max_violation=max_violation,
            neighbours=tuple(o.ident for o in chosen),
        )

    def _solve(self, t_s: float, x0: Array, ref: Array, slots: Array,
               n_active: int) -> tuple[Array, _Linearization, int, bool] | None:
        """Trust-region SQP on the exact-penalty merit; ``None`` when the very first QP fails.

        Returns the plan ``U`` (N, 4), its linearization, the iterations used and whether the last accepted QP had
        to relax soft constraints.
        """
        n = self.n
        U = self._warm_start(t_s)
        lin = self._evaluate(x0, U, ref, slots, n_active)
        if n_active == 0:
            z = self._solve_qp(n_active, U, *self._qp(U, lin, n_active, math.inf))
            if z is None:
                return None
            # Real-time iteration: one full step, states predicted by the linearization.
            d = z[: self.nu_total]
            U = np.clip(U + d.reshape(n, 4), self._umin, self._umax)
            lin.X = lin.X + (lin.S @ d).reshape(n, 13)
            return U, lin, 1, bool(z[-1] > SLACK_TOLERANCE)
        merit = self._merit(lin)
        iterations = 0
        relaxed = False
        # The radius found by the previous step is a good first guess; let it regrow so that one hard step does not
        # throttle every later one.
        self._trust_n = min(TRUST_MAX_N, TRUST_REGROWTH * self._trust_n)
        for it in range(1, self.config.max_sqp_iterations + 1):
            qp = self._qp(U, lin, n_active, self._trust_n)
            z = self._solve_qp(n_active, U, *qp)
            if z is None:
                if it == 1:
                    return None
                break
            iterations = it
            d = z[: self.nu_total]
            qp_relaxed = bool(np.max(z[self.nu_total:]) > SLACK_TOLERANCE)
            predicted = merit - self._model_merit(lin, qp, z)
            U_try = np.clip(U + d.reshape(n, 4), self._umin, self._umax)
            lin_try = self._evaluate(x0, U_try, ref, slots, n_active)
            merit_try = self._merit(lin_try)
            ratio = (merit - merit_try) / predicted if predicted > 1e-9 else (1.0 if merit_try <= merit else -1.0)
            step_inf = float(np.max(np.abs(d)))
            if ratio < TRUST_ACCEPT:
                self._trust_n = max(TRUST_MIN_N, 0.25 * min(self._trust_n, step_inf))
                continue
            if ratio > 0.75 and step_inf >= 0.9 * self._trust_n:
                self._trust_n = min(TRUST_MAX_N, 2.0 * self._trust_n)
            U, lin, merit, relaxed = U_try, lin_try, merit_try, qp_relaxed
            inside = step_inf < 0.9 * self._trust_n
            if step_inf < STEP_TOLERANCE_N or (inside and float(np.max(-lin.G)) <= ECBF_TOLERANCE):
                break  # converged, or inside the trust region with the exact nonlinear ECBF satisfied
        return U, lin, iterations, relaxed

    def _evaluate(self, x0: Array, U: Array, ref: Array, slots: Array, n_active: int) -> _Linearization:
        """Roll out ``U`` (N, 4) through the nonlinear model and linearize cost and constraints around it."""
        arena = self._arena if self._arena is not None else np.zeros(6)
        X, S, cost, grad, rows, lower, upper, penalty = self._dyn(x0, U.T, ref, self._yaw_half, arena)
        X = X.T.copy()
        lin = _Linearization(
            X=X, S=np.ascontiguousarray(S), cost=float(cost[0, 0]), grad=grad[:, 0].copy(), rows=rows.copy(),
            lower=lower[:, 0].copy(), upper=upper[:, 0].copy(), state_penalty=float(penalty[0, 0]),
            G=self._no_rows, dG=self._no_grad)
        if n_active:
            G, dG = self._bar(X.T, U.T, slots)
            k, m = self.n_ecbf_nodes, self.m_slots
            lin.G = G.reshape(k, m)[:, :n_active].copy()
            lin.dG = dG.reshape(k, m, 17)[:, :n_active, :].copy()
        return lin

    def _merit(self, lin: _Linearization) -> float:
        """Exact-penalty merit of a plan: nonlinear cost + L1 penalties of its constraint violations."""
        if not np.all(np.isfinite(lin.X)):
            return math.inf
        return lin.cost + lin.state_penalty + ECBF_PENALTY * lin.ecbf_violation

    def _model_merit(self, lin: _Linearization, qp: tuple[Array, Array, Array, Array, Array], z: Array) -> float:
        """The merit the QP's linear-quadratic model predicts for its solution ``z = [d, slacks]``."""
        H, f, _, _, _ = qp
        nu = self.nu_total
        d = z[:nu]
        cost = lin.cost + float(lin.grad @ d + 0.5 * d @ (H[:nu, :nu] @ d))
        return cost + float(f[nu:] @ z[nu:])

    def _qp(self, U: Array, lin: _Linearization, n_active: int,
            trust_n: float) -> tuple[Array, Array, Array, Array, Array]:
        """The condensed QP in ``z = [d (4 N), s_ecbf (n_active), s_limits]``, ``d`` the thrust step.

        ``min 0.5 z'Hz + f'z`` subject to ``bl <= [z; A z] <= bu``. Rows: speed (N) and tilt (N), relative to
        their limits, sharing ``s_limits``; body rates (3 N) and arena (3 N, if any), hard and two-sided; the ECBF
        rows (K x n_active), each softened by its neighbour's slack.
        """
        nu, n = self.nu_total, self.n
        nv = nu + n_active + 1
        J = lin.S * self._sqrt_q_col
        H = np.zeros((nv, nv))
        H[:nu, :nu] = J.T @ J
        H[self._diag] += self._r
        H[nu:, nu:][np.diag_indices(n_active + 1)] = SLACK_QUADRATIC
        f = np.empty(nv)
        f[:nu] = lin.grad
        f[nu: nu + n_active] = ECBF_PENALTY
        f[-1] = LIMIT_PENALTY
        ns = self._n_state_rows
        A = np.zeros((ns + self.n_ecbf_nodes * n_active, nv))
        lo = np.empty(A.shape[0])
        up = np.empty(A.shape[0])
        scale = self._limit_scale
        A[: 2 * n, :nu] = lin.rows[: 2 * n] * scale[:, None]
        lo[: 2 * n] = lin.lower[: 2 * n] * scale
        up[: 2 * n] = lin.upper[: 2 * n] * scale
        A[:n, -1] = -1.0  # speed: row - s <= upper
        A[n: 2 * n, -1] = 1.0  # tilt: row + s >= lower
        A[2 * n: ns, :nu] = lin.rows[2 * n:]
        lo[2 * n: ns] = lin.lower[2 * n:]
        up[2 * n: ns] = lin.upper[2 * n:]
        if n_active:
            self._s_aug[:, :13, :] = lin.S.reshape(n, 13, nu)[self.ecbf_nodes - 1]
            A[ns:, :nu] = np.matmul(lin.dG, self._s_aug).reshape(-1, nu)
            A[ns:, nu: nu + n_active] = np.tile(np.eye(n_active), (self.n_ecbf_nodes, 1))
            lo[ns:] = -lin.G.reshape(-1)
            up[ns:] = INF
        bl = np.concatenate([np.maximum(self._umin - U, -trust_n).reshape(-1), np.zeros(n_active + 1)])
        bu = np.concatenate([np.minimum(self._umax - U, trust_n).reshape(-1), np.full(n_active + 1, INF)])
        return H, f, A, np.concatenate([bu, up]), np.concatenate([bl, lo])

    def _solve_qp(self, n_active: int, U: Array, H: Array, f: Array, A: Array, bu: Array,
                  bl: Array) -> Array | None:
        """Solve with DAQP; returns ``z`` or ``None`` (logged) on failure.

        One DAQP workspace is kept per number of occupied slots (the QP's layout), so every solve is warm-started
        from the previous active set of the same layout. If the hard rows cannot be met inside the trust region,
        the QP is solved once more with the whole thrust range.
        """
        model = self._qp_models.get(n_active)
        if model is None:
            model = daqp.Model()
            model.settings = {"iter_limit": QP_ITERATION_LIMIT}
            if model.setup(H, f, A, bu, bl)[0] < 0:
                log.warning("DAQP setup failed")
                return None
            self._qp_models[n_active] = model
        else:
            model.update(H=H, f=f, A=A, bupper=bu, blower=bl)
        z, _, exitflag, _ = model.solve()
        if exitflag == DAQP_EXIT_INFEASIBLE:
            nu = self.nu_total
            bu, bl = bu.copy(), bl.copy()
            bu[:nu] = (self._umax - U).reshape(-1)
            bl[:nu] = (self._umin - U).reshape(-1)
            log.info("hard constraints unreachable within the trust region: solving over the whole thrust range")
            model.update(bupper=bu, blower=bl)
            z, _, exitflag, _ = model.solve()
        if exitflag < 1 or not np.all(np.isfinite(z)):
            del self._qp_models[n_active]  # start the next solve of this layout from scratch
            log.warning("QP solver failed (DAQP exit flag %d)", exitflag)
            return None
        return np.array(z)

    # ------------------------------------------------------------------ fallback
    def _fallback_output(self, t_s: float, x0: Array, start: float, why: str) -> ControlOutput:
        """Replay the previous plan while it is fresh, else brake; never raises."""
        if self._u_plan is not None and self._t_plan is not None and t_s - self._t_last_good <= PLAN_REUSE_S \
                and np.all(np.isfinite(x0)):
            u = self._warm_start(t_s)
            status = "reused"
            thrusts = u[0]
        else:
            thrusts = self._fallback.thrusts(x0)
            status = "braking"
            u = np.tile(thrusts, (self.n, 1))
        log.warning("NMPC fallback (%s): %s", status, why)
        self._u_plan, self._t_plan = u, t_s
        return ControlOutput(
            thrusts_n=np.clip(np.nan_to_num(thrusts, nan=self._hover_n), self._umin, self._umax),
            predicted_states=np.tile(np.nan_to_num(x0), (self.n + 1, 1)),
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
    files = [here / "ecbf.py", here.parent / "model" / "quadrotor.py"]
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]
