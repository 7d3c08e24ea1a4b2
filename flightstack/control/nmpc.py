"""The paper's decentralized ECBF-NMPC, solved by safeguarded SQP on a condensed problem.

Optimal control problem (one vehicle, horizon ``N`` intervals of ``dt``; paper section IV-B):

- decision variables: the motor thrusts ``U = [u_0 ... u_{N-1}]`` (4 N), piecewise constant; the states follow by
  integrating the full rigid-body model (:mod:`flightstack.model.quadrotor`) with RK4 from the measured state
  (single shooting, so the QP has only 4 N primal variables plus slacks);
- cost: ``sum_k |x_k - x*_k|_Q^2 + |u_k - u*_k|_R^2`` with a terminal weight, ``x*`` from the minimum-jerk reference
  (position, velocity, the flat attitude of the reference acceleration) and ``u*`` its flat thrust;
- constraints: motor-thrust bounds (hard); speed ``|v_k| <= v_max``, tilt, body-rate and arena bounds, and one ECBF
  ``G_jk >= 0`` per detected neighbour ``j`` and node ``k = 1 .. N-1`` with the conservative relative velocity and
  constant-velocity neighbours (:mod:`flightstack.control.ecbf`). These are *soft* in DAQP's sense: the QP
  satisfies every one of them whenever that is possible (so its solution equals the hard-constrained one), and
  only when they conflict does it relax them, by the least squared violation.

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
from flightstack.model.flatness import attitude_and_thrust

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from flightstack.config import ControllerConfig, VehicleConfig

Array = NDArray[np.float64]

#: RK4 steps per shooting interval (one step over 0.1 s keeps rotations at 6 rad/s accurate to ~1e-3).
RK4_SUBSTEPS = 1
#: Bump when the formulation changes so cached compiled code is rebuilt.
FORMULATION_VERSION = "condensed-ss-v5"
#: Slot parameters: other entity's position (3), velocity (3), required distance D (1).
SLOT_PARAMS = 7
#: Exact L1 penalty weights of the merit function: per m^2 of ECBF violation (G / alpha1) and per unit of the
#: largest state-constraint violation.
ECBF_L1_PENALTY = 1e5
STATE_L1_PENALTY = 1e4
#: DAQP soft-constraint relaxation weight (smaller = stiffer). When soft constraints conflict DAQP minimizes the sum
#: of squared (scaled) violations, so row scales rank them: the model's validity limits (tilt, body rate) above the
#: barriers, the barriers above the speed limit. The arena (floor, walls) is hard; only if the QP is then infeasible
#: is it solved once more with the arena soft (scaled above everything else).
QP_RHO_SOFT = 1e-6
ARENA_ROW_SCALE = 100.0
LIMIT_ROW_SCALE = 30.0
ECBF_ROW_SCALE = 10.0
#: Merit weight of an arena violation (m).
ARENA_L1_PENALTY = 1e6
#: A nonlinear ECBF violation below this (m^2, G / alpha1) counts as satisfied.
ECBF_TOLERANCE = 1e-4
#: Arena walls are kept this far beyond the vehicle radius (m).
ARENA_MARGIN_M = 0.1
#: What DAQP takes as an infinite bound.
INF = 1e30
#: DAQP constraint-sense flags (warm start, soft constraints), exit flags and iteration cap.
DAQP_ACTIVE = 1
DAQP_LOWER = 2
DAQP_SOFT = 8
DAQP_EXIT_SOFT_OPTIMAL = 2
DAQP_EXIT_INFEASIBLE = -1
QP_ITERATION_LIMIT = 1000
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
    arena_min_m, arena_max_m : array_like, shape (3,), optional
        Walls, floor and ceiling of the flight volume (ENU); the plan keeps the vehicle's radius plus
        ``ARENA_MARGIN_M`` inside. Without them the volume is unbounded.
    compile_code : bool
        Compile the linearization to C (default); ``False`` uses CasADi's virtual machine.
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
        self.ecbf_nodes = np.arange(1, self.n)  # nodes that carry the ECBF (they have an input)
        self.n_ecbf_nodes = len(self.ecbf_nodes)
        self.nu_total = 4 * self.n
        self._hover_n = quadrotor.hover_thrust_n(vehicle)
        self._umin = vehicle.motor_thrust_min_n
        self._umax = vehicle.motor_thrust_max_n
        self._arena: tuple[Array, Array] | None = None
        if arena_min_m is not None and arena_max_m is not None:
            keep = vehicle.radius_m + ARENA_MARGIN_M
            self._arena = (np.asarray(arena_min_m, dtype=float) + keep, np.asarray(arena_max_m, dtype=float) - keep)
        self._compile = compile_code
        self._build()
        self._weights()
        self._fallback = BrakingController(vehicle, controller)
        self._u_plan: Array | None = None
        self._t_plan: float | None = None
        self._t_last_good: float = -math.inf
        self._trust_n = TRUST_INIT_N
        self._qp_multipliers: Array | None = None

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
            self._make_dynamics, key, "fs_nmpc_dyn", [(13, 1), (4, n)], [(13, n), (13 * n, 4 * n)],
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
        """``(x0, U) -> (X, S)``: RK4 rollout of nodes 1..N and the condensed sensitivities ``S = dX/dU``.

        ``S[13 k + i, 4 j + l] = d x_{k+1, i} / d u_{j, l}``, built by the recursion
        ``S_{k+1} = A_k S_k + B_k E_k`` from each interval's Jacobians (dense products in the generated C).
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
        # MX keeps the interval function as one called routine: small C code, fast to compile.
        x0 = ca.MX.sym("x0", 13)
        U = ca.MX.sym("U", 4, self.n)
        xs, blocks = [], []
        x = x0
        sens = None
        for k in range(self.n):
            x, a, b = step(x, U[:, k])
            xs.append(x)
            right = ca.MX(13, 4 * (self.n - k - 1))
            if sens is None:
                sens = ca.horzcat(ca.densify(b), right)
            else:
                sens = ca.horzcat(ca.mtimes(ca.densify(a), sens[:, : 4 * k]), ca.densify(b), right)
            blocks.append(sens)
        return ca.Function("fs_nmpc_dyn", [x0, U], [ca.horzcat(*xs), ca.densify(ca.vertcat(*blocks))])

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
        """Cost weights and the row/column index arrays the QP assembly reuses every step."""
        w = self.config.weights
        q_diag = np.concatenate([w.position, w.velocity, w.attitude, w.body_rate]).astype(float)
        q_nodes = np.tile(q_diag, (self.n, 1))
        q_nodes[-1] *= w.terminal_factor
        self._sqrt_q = np.sqrt(q_nodes)  # (N, 13)
        self._sqrt_q_col = self._sqrt_q.reshape(-1, 1)
        self._r = float(w.thrust)
        self._diag = np.diag_indices(self.nu_total)
        self._cos_tilt = math.cos(self.vehicle.max_tilt_rad)
        self._rate_max = self.vehicle.max_body_rate_rad_s
        nodes = 13 * np.arange(self.n)[:, None]
        self._rate_rows = (nodes + np.arange(10, 13)).reshape(-1)
        self._pos_rows = (nodes + np.arange(0, 3)).reshape(-1)
        self._n_state_rows = 5 * self.n + (3 * self.n if self._arena is not None else 0)
        n = self.n
        self._row_scale = np.concatenate([
            np.ones(n),  # speed
            np.full(4 * n, LIMIT_ROW_SCALE),  # tilt, body rates
            np.full(self._n_state_rows - 5 * n, ARENA_ROW_SCALE),
            np.full(self.n_ecbf_nodes * self.m_slots, ECBF_ROW_SCALE),
        ])
        self._no_rows = np.zeros((self.n_ecbf_nodes, 0))
        self._no_grad = np.zeros((self.n_ecbf_nodes, 0, 17))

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
        u_plan, x_plan, iterations, min_g, max_violation, relaxed = result
        self._u_plan, self._t_plan, self._t_last_good = u_plan, t_s, t_s
        min_h = math.inf
        if chosen:
            p_rel = slots[0:3, : len(chosen)].T - x0[0:3]
            min_h = float(np.min(np.sum(p_rel * p_rel, axis=1) - slots[6, : len(chosen)] ** 2))
        status = "relaxed" if (relaxed or max_violation > ECBF_TOLERANCE) else "ok"
        return ControlOutput(
            thrusts_n=np.clip(u_plan[0], self._umin, self._umax),
            predicted_states=np.vstack([x0, x_plan]),
            status=status,
            solve_ms=(time.perf_counter() - start) * 1e3,
            sqp_iterations=iterations,
            n_constraints=len(chosen),
            min_h_m2=min_h,
            min_g=min_g,
            max_violation=max_violation,
            neighbours=tuple(o.ident for o in chosen),
        )

    def _solve(self, t_s: float, x0: Array, x_ref: Array, u_ref: Array, slots: Array,
               n_active: int) -> tuple[Array, Array, int, float, float, bool] | None:
        """Trust-region SQP on the exact-penalty merit; ``None`` when the very first QP fails.

        Returns the plan ``U`` (N, 4), its states (N, 13), the iterations used, the smallest ``G / alpha1``, the
        largest exact ECBF violation and whether the last accepted QP had to relax constraints.
        """
        n = self.n
        U = self._warm_start(t_s)
        lin = self._evaluate(x0, U, slots, n_active)
        if n_active == 0:
            sol = self._solve_qp(*self._qp(U, lin, x_ref, u_ref, n_active, math.inf))
            if sol is None:
                return None
            # Real-time iteration: one full step, states predicted by the linearization.
            dU = sol[0].reshape(n, 4)
            U = np.clip(U + dU, self._umin, self._umax)
            X = lin[0] + (lin[1] @ dU.reshape(-1)).reshape(n, 13)
            return U, X, 1, math.inf, 0.0, sol[1]
        merit = self._merit(U, lin, x_ref, u_ref)
        iterations = 0
        relaxed = False
        for it in range(1, self.config.max_sqp_iterations + 1):
            qp = self._qp(U, lin, x_ref, u_ref, n_active, self._trust_n)
            sol = self._solve_qp(*qp)
            if sol is None:
                if it == 1:
                    return None
                break
            iterations = it
            d = sol[0]
            dU = d.reshape(n, 4)
            predicted = merit - self._model_merit(U, lin, x_ref, u_ref, qp, d)
            U_try = np.clip(U + dU, self._umin, self._umax)
            lin_try = self._evaluate(x0, U_try, slots, n_active)
            merit_try = self._merit(U_try, lin_try, x_ref, u_ref)
            if predicted > 1e-9:
                ratio = (merit - merit_try) / predicted
            else:
                ratio = 1.0 if merit_try <= merit else -1.0
            step_inf = float(np.max(np.abs(dU)))
            if ratio < TRUST_ACCEPT:
                self._trust_n = max(TRUST_MIN_N, 0.25 * min(self._trust_n, step_inf))
                continue
            if ratio > 0.75 and step_inf >= 0.9 * self._trust_n:
                self._trust_n = min(TRUST_MAX_N, 2.0 * self._trust_n)
            U, lin, merit, relaxed = U_try, lin_try, merit_try, sol[1]
            if float(np.max(-lin[2])) <= ECBF_TOLERANCE and step_inf < 0.9 * self._trust_n:
                break  # inside the trust region and the exact nonlinear ECBF holds along the plan
        return U, lin[0], iterations, float(np.min(lin[2])), max(0.0, float(np.max(-lin[2]))), relaxed

    def _evaluate(self, x0: Array, U: Array, slots: Array, n_active: int) -> tuple[Array, Array, Array, Array]:
        """Nonlinear rollout, condensed sensitivities and the ECBF rows of the occupied slots at ``U``.

        Returns ``X`` (N, 13) nodes 1..N, ``S`` (13 N, 4 N) with ``S[13 k + i, 4 j + l] = d x_{k+1, i} / d u_{j, l}``,
        ``G`` (K, n_active) and ``dG`` (K, n_active, 17) for the K = N - 1 ECBF nodes.
        """
        X, S = self._dyn(x0, U.T)
        X = X.T.copy()
        S = np.ascontiguousarray(S)
        if n_active == 0:
            return X, S, self._no_rows, self._no_grad
        G, dG = self._bar(X.T, U.T, slots)
        k, m = self.n_ecbf_nodes, self.m_slots
        return X, S, G.reshape(k, m)[:, :n_active].copy(), dG.reshape(k, m, 17)[:, :n_active, :].copy()

    def _cost(self, U: Array, X: Array, x_ref: Array, u_ref: Array) -> float:
        """Tracking cost ``0.5 (sum |x_k - x*_k|_Q^2 + R |u_k - u*_k|^2)`` of a plan."""
        r_x = self._sqrt_q * (X - x_ref)
        r_u = U - u_ref
        return 0.5 * float(np.sum(r_x * r_x) + self._r * np.sum(r_u * r_u))

    def _state_violation(self, X: Array) -> tuple[float, float]:
        """Largest violation along a plan of the speed/tilt/body-rate limits and of the arena (0 when none)."""
        limits = max(
            float(np.max(np.sum(X[:, 3:6] ** 2, axis=1) - self.config.v_max_m_s ** 2)),
            float(np.max(self._cos_tilt - (1.0 - 2.0 * (X[:, 7] ** 2 + X[:, 8] ** 2)))),
            float(np.max(np.abs(X[:, 10:13]) - self._rate_max)),
            0.0,
        )
        arena = 0.0
        if self._arena is not None:
            arena = max(0.0, float(np.max(self._arena[0] - X[:, 0:3])), float(np.max(X[:, 0:3] - self._arena[1])))
        return limits, arena

    def _merit(self, U: Array, lin: tuple[Array, Array, Array, Array], x_ref: Array, u_ref: Array) -> float:
        """Exact-penalty merit: nonlinear cost + L1 penalty of the ECBF violations + penalty of the state ones."""
        X, _, G, _ = lin
        if not np.all(np.isfinite(X)):
            return math.inf
        ecbf_viol = float(np.sum(np.maximum(0.0, -G)))
        limits, arena = self._state_violation(X)
        return self._cost(U, X, x_ref, u_ref) + ECBF_L1_PENALTY * ecbf_viol + STATE_L1_PENALTY * limits \
            + ARENA_L1_PENALTY * arena

    def _model_merit(self, U: Array, lin: tuple[Array, Array, Array, Array], x_ref: Array, u_ref: Array,
                     qp: tuple[Array, Array, Array, Array, Array, Array], d: Array) -> float:
        """The merit predicted by the QP's linear-quadratic model for the step ``d`` (4 N,)."""
        H, f, A, bu, bl, row_weight = qp
        nb = len(d)
        rows = A @ d
        violation = (np.maximum(bl[nb:] - rows, 0.0) + np.maximum(rows - bu[nb:], 0.0)) * row_weight
        n_limits, n_state = 5 * self.n, self._n_state_rows
        cost = self._cost(U, lin[0], x_ref, u_ref) + float(f @ d + 0.5 * d @ H @ d)
        return cost + ECBF_L1_PENALTY * float(np.sum(violation[n_state:])) \
            + STATE_L1_PENALTY * float(np.max(violation[:n_limits], initial=0.0)) \
            + ARENA_L1_PENALTY * float(np.max(violation[n_limits:n_state], initial=0.0))

    def _qp(self, U: Array, lin: tuple[Array, Array, Array, Array], x_ref: Array, u_ref: Array,
            n_active: int, trust_n: float) -> tuple[Array, Array, Array, Array, Array, int]:
        """The condensed QP in the thrust step ``d`` (4 N): ``min 0.5 d'Hd + f'd``, ``bl <= [d; A d] <= bu``.

        Rows: speed (N), tilt (N), body rates (3 N), arena (3 N, if any), then the ECBF rows (K x n_active, scaled by
        ``ECBF_ROW_SCALE``). Rows are scaled by their rank (see ``ARENA_ROW_SCALE``); returns
        ``(H, f, A, bu, bl, 1 / row scale)`` so that violations can be read back in their own units.
        """
        n, nu = self.n, self.nu_total
        X, S, G, dG = lin
        J = S * self._sqrt_q_col
        H = J.T @ J
        H[self._diag] += self._r
        f = J.T @ (self._sqrt_q * (X - x_ref)).reshape(-1) + self._r * (U - u_ref).reshape(-1)
        S3 = S.reshape(n, 13, nu)
        n_state = self._n_state_rows
        n_rows = n_state + self.n_ecbf_nodes * n_active
        A = np.empty((n_rows, nu))
        lo = np.empty(n_rows)
        up = np.empty(n_rows)
        v = X[:, 3:6]
        qx, qy = X[:, 7], X[:, 8]
        # Speed: |v|^2 + 2 v' S_v d <= v_max^2.
        np.einsum("ki,kij->kj", 2.0 * v, S3[:, 3:6, :], out=A[0:n])
        up[0:n] = self.config.v_max_m_s ** 2 - np.sum(v * v, axis=1)
        lo[0:n] = -INF
        # Tilt: cos(tilt) = 1 - 2 (qx^2 + qy^2) >= cos(max_tilt).
        A[n:2 * n] = -4.0 * (qx[:, None] * S3[:, 7, :] + qy[:, None] * S3[:, 8, :])
        lo[n:2 * n] = self._cos_tilt - (1.0 - 2.0 * (qx * qx + qy * qy))
        up[n:2 * n] = INF
        # Body rates, two-sided.
        r = 2 * n
        A[r: r + 3 * n] = S[self._rate_rows]
        omega = X[:, 10:13].reshape(-1)
        lo[r: r + 3 * n] = -self._rate_max - omega
        up[r: r + 3 * n] = self._rate_max - omega
        r += 3 * n
        if self._arena is not None:
            A[r: r + 3 * n] = S[self._pos_rows]
            pos = X[:, 0:3]
            lo[r: r + 3 * n] = (self._arena[0] - pos).reshape(-1)
            up[r: r + 3 * n] = (self._arena[1] - pos).reshape(-1)
            r += 3 * n
        scale = self._row_scale[:n_rows]
        A[:n_state] *= scale[:n_state, None]
        lo[:n_state] *= scale[:n_state]
        up[:n_state] *= scale[:n_state]
        if n_active:
            rows = np.matmul(dG[:, :, :13], S3[self.ecbf_nodes - 1])  # (K, n_active, 4N)
            for kk, node in enumerate(self.ecbf_nodes):
                rows[kk, :, 4 * node: 4 * node + 4] += dG[kk, :, 13:17]
            A[r:] = ECBF_ROW_SCALE * rows.reshape(-1, nu)
            lo[r:] = -ECBF_ROW_SCALE * G.reshape(-1)
            up[r:] = INF
        bl = np.maximum(self._umin - U, -trust_n).reshape(-1)
        bu = np.minimum(self._umax - U, trust_n).reshape(-1)
        return H, f, A, np.concatenate([bu, up]), np.concatenate([bl, lo]), 1.0 / scale

    def _solve_qp(self, H: Array, f: Array, A: Array, bu: Array, bl: Array,
                  _row_weight: Array) -> tuple[Array, bool] | None:
        """Solve with DAQP; returns the step and whether soft constraints were relaxed, or ``None`` on failure."""
        nb = H.shape[0]
        sense = np.zeros(len(bu), dtype=np.int32)
        sense[nb:] = DAQP_SOFT
        arena = slice(nb + 5 * self.n, nb + self._n_state_rows)
        sense[arena] = 0
        lam = self._qp_multipliers
        if lam is not None and len(lam) == len(bu):
            # Warm start from the previous active set (same layout): usually a handful of iterations.
            active = lam != 0.0
            sense[active] |= DAQP_ACTIVE
            sense[active & (lam < 0.0)] |= DAQP_LOWER
        x, _, exitflag, info = daqp.solve(H, f, A, bu, bl, sense, iter_limit=QP_ITERATION_LIMIT,
                                          rho_soft=QP_RHO_SOFT)
        if exitflag == DAQP_EXIT_INFEASIBLE and self._arena is not None:
            sense[arena] |= DAQP_SOFT
            log.info("arena bounds unreachable within the trust region: solving with soft arena rows")
            x, _, exitflag, info = daqp.solve(H, f, A, bu, bl, sense, iter_limit=QP_ITERATION_LIMIT,
                                              rho_soft=QP_RHO_SOFT)
        if exitflag < 1 or not np.all(np.isfinite(x)):
            self._qp_multipliers = None
            log.warning("QP solver failed (DAQP exit flag %d)", exitflag)
            return None
        self._qp_multipliers = np.asarray(info["lam"])
        return np.asarray(x), exitflag == DAQP_EXIT_SOFT_OPTIMAL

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
