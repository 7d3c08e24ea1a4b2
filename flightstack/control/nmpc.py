"""The paper's decentralized ECBF-NMPC, solved by safeguarded SQP on a condensed problem.

Optimal control problem (one vehicle, horizon ``N`` intervals of ``dt``; paper section IV-B):

- decision variables: the motor thrusts ``U = [u_0 ... u_{N-1}]`` (4 N), piecewise constant; the states follow by
  integrating the full rigid-body model (:mod:`flightstack.model.quadrotor`) with RK4 from the measured state
  (single shooting, so the QP has only 4 N primal variables plus slacks);
- cost: ``sum_k |x_k - x*_k|_Q^2 + |u_k - u*_k|_R^2`` with a terminal weight, ``x*`` from the minimum-jerk reference
  (position, velocity, the flat attitude of the reference acceleration) and ``u*`` its flat thrust;
- constraints: motor-thrust bounds (hard); speed ``|v_k| <= v_max``, tilt and body-rate bounds (soft, one shared
  slack); one ECBF ``G_jk >= 0`` per detected neighbour ``j`` and node ``k = 1 .. N-1`` (soft, one slack per
  neighbour, exact L1 penalty), with the conservative relative velocity and constant-velocity neighbours
  (:mod:`flightstack.control.ecbf`).

Neighbours enter through a fixed number of constraint slots (``max_constraints``), so the compiled problem never
changes: the C code evaluates every slot and only the rows of occupied slots are handed to the QP.

Solution strategy (the speed/safety trade-off of ``shared/notes/nmpc_solver_notes.md``):

1. Gauss-Newton SQP, warm-started from the previous solution shifted by the elapsed time; the condensed dense QP
   (40 + slots variables) is solved by DAQP, a dual active-set solver that is fast on small dense problems.
2. Without constraints in range this is a real-time iteration: one linearization, one QP.
3. With neighbours in range the step is *checked against the exact nonlinear ECBF*: the new thrusts are rolled out
   through the nonlinear model and ``G`` is re-evaluated at every node. If the nonlinear constraint is violated (the
   linearization was too optimistic) or the step is still large, another SQP iteration follows, up to
   ``max_sqp_iterations``. Every iterate is scored by an exact-penalty merit function and the best one is applied.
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
from flightstack.model.flatness import attitude_and_thrust

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from flightstack.config import ControllerConfig, VehicleConfig

Array = NDArray[np.float64]

#: RK4 steps per shooting interval (one step over 0.1 s keeps rotations at 6 rad/s accurate to ~1e-3).
RK4_SUBSTEPS = 1
#: Bump when the formulation changes so cached compiled code is rebuilt.
FORMULATION_VERSION = "condensed-ss-v4"
#: Slot parameters: other entity's position (3), velocity (3), required distance D (1).
SLOT_PARAMS = 7
#: Exact L1 penalty of the ECBF slacks (per m^2 of G / alpha1) and of the state-constraint slack.
ECBF_L1_PENALTY = 1e5
STATE_L1_PENALTY = 1e4
#: Small quadratic penalty on slacks (keeps the QP Hessian positive definite).
SLACK_L2_PENALTY = 1e4
#: A nonlinear ECBF violation below this (m^2, G / alpha1) counts as satisfied.
ECBF_TOLERANCE = 1e-4
#: Trust region on the thrust change of one SQP iteration (N): initial, smallest, largest.
TRUST_INIT_N = 1.0
TRUST_MIN_N = 0.05
TRUST_MAX_N = 4.0
#: Accept an SQP step when the merit falls by at least this fraction of the QP's predicted decrease.
TRUST_ACCEPT = 0.1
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
        ``"ok"``, ``"relaxed"`` (an ECBF or state constraint needed its slack: the hard problem was infeasible),
        ``"reused"`` (solver failed, previous plan replayed) or ``"braking"`` (fallback controller).
    solve_ms : float
        Wall time of the whole step.
    sqp_iterations : int
    n_constraints : int
        ECBF slots in use.
    min_h_m2 : float
        Smallest barrier value ``h`` at the current state among the neighbours in range (inf if none).
    min_g : float
        Smallest predicted ``G / alpha1`` over nodes and neighbours (m^2; inf if none).
    max_slack : float
        Largest ECBF slack of the applied solution.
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
    max_slack: float
    neighbours: tuple[str, ...] = field(default_factory=tuple)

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
        Horizon, gains, limits, detection ranges, slots and weights.
    yaw_rad : float
        Heading to hold (ENU).
    compile_code : bool
        Compile the linearization to C (default); ``False`` uses CasADi's virtual machine.
    """

    def __init__(self, vehicle: VehicleConfig, controller: ControllerConfig, *, yaw_rad: float = 0.0,
                 compile_code: bool = True) -> None:
        self.vehicle = vehicle
        self.config = controller
        self.yaw_rad = float(yaw_rad)
        self.n = controller.n_intervals
        self.dt = controller.dt_s
        self.m_slots = controller.max_constraints
        self.ecbf_nodes = np.arange(1, self.n)  # nodes that carry the ECBF (they have an input)
        self.n_ecbf_nodes = len(self.ecbf_nodes)
        self.nu_total = 4 * self.n
        self._hover_n = quadrotor.hover_thrust_n(vehicle)
        self._umin = vehicle.motor_thrust_min_n
        self._umax = vehicle.motor_thrust_max_n
        self._build()
        self._weights()
        self._fallback = BrakingController(vehicle, controller)
        self._u_plan: Array | None = None
        self._t_plan: float | None = None
        self._t_last_good: float = -math.inf
        self._trust_n = TRUST_INIT_N

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        n, m, k = self.n, self.m_slots, self.n_ecbf_nodes
        key = "|".join([
            FORMULATION_VERSION,
            repr({name: getattr(self.vehicle, name) for name in (
                "mass_kg", "inertia_kg_m2", "arm_length_m", "yaw_torque_coefficient_m")}),
            repr((n, self.dt, m, self.config.alpha1, self.config.alpha2, RK4_SUBSTEPS, ecbf.NORM_EPS)),
            _source_digest(),
        ])
        self._dyn, info_dyn = build_function(
            self._make_dynamics, key, "fs_nmpc_dyn", [(13, 1), (4, n)], [(13, n), (13, 13 * n), (13, 4 * n)])
        self._bar, info_bar = build_function(
            self._make_barrier, key, "fs_nmpc_ecbf", [(13, n), (4, n), (SLOT_PARAMS, m)],
            [(m * k, 1), (m * k, 17)])
        self.build_info = {
            "build_s": float(info_dyn["build_s"]) + float(info_bar["build_s"]),
            "cached": bool(info_dyn["cached"] and info_bar["cached"]),
            "backend": info_dyn["backend"],
        }
        log.info("NMPC functions ready in %.2f s (cached=%s, %s)", self.build_info["build_s"],
                 self.build_info["cached"], self.build_info["backend"])

    def _make_dynamics(self):
        """``(x0, U) -> (X, A, B)``: RK4 rollout of nodes 1..N and each interval's Jacobians."""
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
        # MX keeps the interval function as one called routine: small C code, fast to compile.
        x0 = ca.MX.sym("x0", 13)
        U = ca.MX.sym("U", 4, self.n)
        xs, As, Bs = [], [], []
        x = x0
        for k in range(self.n):
            x, a, b = step(x, U[:, k])
            xs.append(x)
            As.append(a)
            Bs.append(b)
        return ca.Function("fs_nmpc_dyn", [x0, U],
                           [ca.horzcat(*xs), ca.densify(ca.horzcat(*As)), ca.densify(ca.horzcat(*Bs))])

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

    def _weights(self) -> None:
        w = self.config.weights
        q_diag = np.concatenate([w.position, w.velocity, w.attitude, w.body_rate]).astype(float)
        q_nodes = np.tile(q_diag, (self.n, 1))
        q_nodes[-1] *= w.terminal_factor
        self._sqrt_q = np.sqrt(q_nodes)  # (N, 13)
        self._r = float(w.thrust)
        self._cos_tilt = math.cos(self.vehicle.max_tilt_rad)
        self._rate_max = self.vehicle.max_body_rate_rad_s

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
        """
        cfg = self.config
        p_i = ego_state[0:3]
        candidates = []
        for o in others:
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

    def _reference(self, t_s: float, reference: Reference) -> tuple[Array, Array]:
        times = t_s + self.dt * np.arange(1, self.n + 1)
        pos, vel, acc = reference.sample(times)
        q_ref, thrust_ref = attitude_and_thrust(acc, self.yaw_rad, self.vehicle.mass_kg)
        x_ref = np.concatenate([pos, vel, q_ref, np.zeros((self.n, 3))], axis=1)  # (N, 13)
        u_ref = np.clip(np.repeat(thrust_ref[:, None] / 4.0, 4, axis=1), self._umin, self._umax)  # (N, 4)
        return x_ref, u_ref

    def _warm_start(self, t_s: float) -> Array:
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
        if not np.all(np.isfinite(x0)):
            log.error("non-finite state estimate %s: braking fallback", x0)
            return self._fallback_output(t_s, x0, start, "non-finite state")
        q_norm = np.linalg.norm(x0[6:10])
        x0[6:10] /= q_norm
        try:
            x_ref, u_ref = self._reference(t_s, reference)
            if np.dot(x0[6:10], x_ref[0, 6:10]) < 0.0:
                x0[6:10] = -x0[6:10]  # same rotation, the reference's hemisphere
            slots, chosen = self.slot_parameters(x0, others)
            result = self._solve(t_s, x0, x_ref, u_ref, slots, len(chosen))
        except Exception as exc:
            log.exception("NMPC step failed: %s", exc)
            return self._fallback_output(t_s, x0, start, f"exception: {exc}")
        if result is None:
            return self._fallback_output(t_s, x0, start, "QP failed")
        u_plan, x_plan, iterations, min_g, max_slack, state_slack = result
        self._u_plan, self._t_plan, self._t_last_good = u_plan, t_s, t_s
        min_h = math.inf
        if chosen:
            p_rel = slots[0:3, : len(chosen)].T - x0[0:3]
            min_h = float(np.min(np.sum(p_rel * p_rel, axis=1) - slots[6, : len(chosen)] ** 2))
        status = "relaxed" if (max_slack > ECBF_TOLERANCE or state_slack > 1e-3) else "ok"
        return ControlOutput(
            thrusts_n=np.clip(u_plan[0], self._umin, self._umax),
            predicted_states=np.vstack([x0, x_plan]),
            status=status,
            solve_ms=(time.perf_counter() - start) * 1e3,
            sqp_iterations=iterations,
            n_constraints=len(chosen),
            min_h_m2=min_h,
            min_g=min_g,
            max_slack=max_slack,
            neighbours=tuple(o.ident for o in chosen),
        )

    def _solve(self, t_s: float, x0: Array, x_ref: Array, u_ref: Array, slots: Array,
               n_active: int) -> tuple[Array, Array, int, float, float, float] | None:
        """Trust-region SQP on the exact-penalty merit; ``None`` when the very first QP fails.

        The position of a quadrotor is a strongly nonlinear function of its motor thrusts over a one-second horizon
        (thrust differences act through the attitude), so a full QP step can promise ECBF satisfaction that the
        nonlinear rollout does not deliver. Each step is therefore limited to a box of radius ``trust_n`` around
        the current thrusts and accepted only if the nonlinear merit decreases by a fair share of what the QP
        predicted; the radius adapts and carries over to the next control step.
        """
        n, nu = self.n, self.nu_total
        U = self._warm_start(t_s)
        lin = self._evaluate(x0, U, slots, n_active)
        if n_active == 0:
            qp = self._qp(U, lin, x_ref, u_ref, n_active, math.inf)
            sol = self._solve_qp(*qp)
            if sol is None:
                return None
            # Real-time iteration: one full step, states predicted by the linearization.
            dU = sol[0][:nu].reshape(n, 4)
            U = np.clip(U + dU, self._umin, self._umax)
            X = lin[0] + (lin[1] @ dU.reshape(-1)).reshape(n, 13)
            return U, X, 1, math.inf, 0.0, float(sol[0][-1])
        merit = self._merit(U, lin, x_ref, u_ref)
        iterations = 0
        state_slack = 0.0
        for it in range(1, self.config.max_sqp_iterations + 1):
            qp = self._qp(U, lin, x_ref, u_ref, n_active, self._trust_n)
            sol = self._solve_qp(*qp)
            if sol is None:
                if it == 1:
                    return None
                break
            iterations = it
            z, qp_value = sol
            dU = z[:nu].reshape(n, 4)
            predicted = merit - (self._cost(U, lin[0], x_ref, u_ref) + qp_value)
            U_try = np.clip(U + dU, self._umin, self._umax)
            lin_try = self._evaluate(x0, U_try, slots, n_active)
            merit_try = self._merit(U_try, lin_try, x_ref, u_ref)
            ratio = (merit - merit_try) / predicted if predicted > 1e-9 else (1.0 if merit_try <= merit else -1.0)
            step_inf = float(np.max(np.abs(dU)))
            if ratio < TRUST_ACCEPT:
                self._trust_n = max(TRUST_MIN_N, 0.25 * min(self._trust_n, step_inf))
            else:
                if ratio > 0.75 and step_inf >= 0.9 * self._trust_n:
                    self._trust_n = min(TRUST_MAX_N, 2.0 * self._trust_n)
                U, lin, merit = U_try, lin_try, merit_try
                state_slack = float(z[-1])
                if float(np.max(np.maximum(0.0, -lin[2]), initial=0.0)) <= ECBF_TOLERANCE \
                        and step_inf < 0.9 * self._trust_n:
                    break  # inside the trust region and the exact nonlinear ECBF holds along the plan
        min_g = float(np.min(lin[2]))
        max_violation = float(np.max(np.maximum(0.0, -lin[2]), initial=0.0))
        return U, lin[0], iterations, min_g, max_violation, state_slack

    def _evaluate(self, x0: Array, U: Array, slots: Array, n_active: int) -> tuple[Array, Array, Array, Array]:
        """Nonlinear rollout, condensed sensitivities and the ECBF rows of the occupied slots at ``U``.

        Returns ``X`` (N, 13) nodes 1..N, ``S`` (13 N, 4 N) with ``S[13 k + i, 4 j + l] = d x_{k+1, i} / d u_{j, l}``,
        ``G`` (K, n_active) and ``dG`` (K, n_active, 17) for the K = N - 1 ECBF nodes.
        """
        n, nu = self.n, self.nu_total
        X, A, B = self._dyn(x0, U.T)
        A = A.reshape(13, 13, n, order="F").transpose(2, 0, 1)  # (N, 13, 13): A[k] = d x_{k+1} / d x_k
        B = B.reshape(13, 4, n, order="F").transpose(2, 0, 1)  # (N, 13, 4)
        S = np.zeros((n, 13, nu))
        S[0, :, 0:4] = B[0]
        for k in range(1, n):
            S[k, :, : 4 * k] = A[k] @ S[k - 1, :, : 4 * k]
            S[k, :, 4 * k: 4 * k + 4] = B[k]
        X = X.T.copy()  # (N, 13)
        if n_active == 0:
            empty = np.zeros((self.n_ecbf_nodes, 0))
            return X, S.reshape(13 * n, nu), empty, empty[:, :, None].repeat(17, axis=2)
        G, dG = self._bar(X.T, U.T, slots)
        k, m = self.n_ecbf_nodes, self.m_slots
        G = G.reshape(k, m)[:, :n_active].copy()
        dG = dG.reshape(k, m, 17)[:, :n_active, :].copy()
        return X, S.reshape(13 * n, nu), G, dG

    def _cost(self, U: Array, X: Array, x_ref: Array, u_ref: Array) -> float:
        """Tracking cost ``0.5 (sum |x_k - x*_k|_Q^2 + R |u_k - u*_k|^2)`` of a plan."""
        r_x = self._sqrt_q * (X - x_ref)
        r_u = U - u_ref
        return 0.5 * float(np.sum(r_x * r_x) + self._r * np.sum(r_u * r_u))

    def _merit(self, U: Array, lin: tuple[Array, Array, Array, Array], x_ref: Array, u_ref: Array) -> float:
        """Exact-penalty merit: the nonlinear cost plus the L1 penalties of the QP's slacks, at ``U``."""
        X, _, G, _ = lin
        if not np.all(np.isfinite(X)):
            return math.inf
        cost = self._cost(U, X, x_ref, u_ref)
        ecbf_viol = float(np.sum(np.maximum(0.0, -G)))
        v2 = np.sum(X[:, 3:6] ** 2, axis=1)
        tilt = 1.0 - 2.0 * (X[:, 7] ** 2 + X[:, 8] ** 2)
        state_viol = max(
            float(np.max(v2 - self.config.v_max_m_s ** 2)),
            float(np.max(self._cos_tilt - tilt)),
            float(np.max(np.abs(X[:, 10:13]) - self._rate_max)),
            0.0,
        )
        return cost + ECBF_L1_PENALTY * ecbf_viol + STATE_L1_PENALTY * state_viol

    def _qp(self, U: Array, lin: tuple[Array, Array, Array, Array], x_ref: Array, u_ref: Array,
            n_active: int, trust_n: float) -> tuple[Array, Array, Array, Array, Array]:
        n, nu = self.n, self.nu_total
        X, S, G, dG = lin
        n_slack = self.n_ecbf_nodes * n_active  # one slack per ECBF row: near-term rows are never relaxed for free
        nv = nu + n_slack + 1
        # Gauss-Newton cost.
        J = S * self._sqrt_q.reshape(-1, 1)
        r_x = (self._sqrt_q * (X - x_ref)).reshape(-1)
        H = np.zeros((nv, nv))
        H[:nu, :nu] = J.T @ J + self._r * np.eye(nu)
        H[nu:, nu:] = SLACK_L2_PENALTY * np.eye(n_slack + 1)
        f = np.zeros(nv)
        f[:nu] = J.T @ r_x + self._r * (U - u_ref).reshape(-1)
        f[nu: nu + n_slack] = ECBF_L1_PENALTY
        f[-1] = STATE_L1_PENALTY
        S3 = S.reshape(n, 13, nu)
        # State constraints (soft, shared slack in the last column): speed, tilt, body rates.
        v = X[:, 3:6]
        qx, qy = X[:, 7], X[:, 8]
        rows_speed = np.einsum("ki,kij->kj", 2.0 * v, S3[:, 3:6, :])
        up_speed = self.config.v_max_m_s ** 2 - np.sum(v * v, axis=1)
        rows_tilt = -4.0 * (qx[:, None] * S3[:, 7, :] + qy[:, None] * S3[:, 8, :])
        lo_tilt = self._cos_tilt - (1.0 - 2.0 * (qx * qx + qy * qy))
        rows_rate = S3[:, 10:13, :].reshape(3 * n, nu)
        omega = X[:, 10:13].reshape(-1)
        n_rows = 2 * n + 6 * n + self.n_ecbf_nodes * n_active
        A = np.zeros((n_rows, nv))
        lo = np.full(n_rows, -1e20)
        up = np.full(n_rows, 1e20)
        r = 0
        A[r: r + n, :nu] = rows_speed
        A[r: r + n, -1] = -1.0
        up[r: r + n] = up_speed
        r += n
        A[r: r + n, :nu] = rows_tilt
        A[r: r + n, -1] = 1.0
        lo[r: r + n] = lo_tilt
        r += n
        A[r: r + 3 * n, :nu] = rows_rate
        A[r: r + 3 * n, -1] = -1.0
        up[r: r + 3 * n] = self._rate_max - omega
        r += 3 * n
        A[r: r + 3 * n, :nu] = rows_rate
        A[r: r + 3 * n, -1] = 1.0
        lo[r: r + 3 * n] = -self._rate_max - omega
        r += 3 * n
        if n_active:
            k = self.n_ecbf_nodes
            rows = np.matmul(dG[:, :, :13], S3[self.ecbf_nodes - 1])  # (K, n_active, 4N)
            for kk, node in enumerate(self.ecbf_nodes):
                rows[kk, :, 4 * node: 4 * node + 4] += dG[kk, :, 13:17]
            A[r:, :nu] = rows.reshape(k * n_active, nu)
            A[r:, nu: nu + n_slack] = np.eye(n_slack)
            lo[r:] = -G.reshape(-1)
        # Simple bounds: thrust increments and non-negative slacks.
        bl = np.concatenate([np.maximum(self._umin - U, -trust_n).reshape(-1), np.zeros(n_slack + 1)])
        bu = np.concatenate([np.minimum(self._umax - U, trust_n).reshape(-1), np.full(n_slack + 1, 1e20)])
        return H, f, A, np.concatenate([bu, up]), np.concatenate([bl, lo])

    def _solve_qp(self, H: Array, f: Array, A: Array, bu: Array, bl: Array) -> tuple[Array, float] | None:
        """Solve with DAQP; returns the solution and the objective value, or ``None`` (logged) on failure."""
        sense = np.zeros(len(bu), dtype=np.int32)
        x, fval, exitflag, _info = daqp.solve(H, f, A, bu, bl, sense, iter_limit=400)
        if exitflag < 1 or not np.all(np.isfinite(x)):
            log.warning("QP solver failed (DAQP exit flag %d)", exitflag)
            return None
        return np.asarray(x), float(fval)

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
            max_slack=math.nan,
        )


def _source_digest() -> str:
    """Hash of the modules whose expressions end up in the generated C function (with FORMULATION_VERSION)."""
    here = Path(__file__).resolve().parent
    files = [here / "ecbf.py", here.parent / "model" / "quadrotor.py"]
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]
