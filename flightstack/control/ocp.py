"""The condensed optimal control problem of the ECBF-NMPC, evaluated by generated C functions.

One vehicle, horizon ``N`` intervals of ``dt``:

- decision variables: the motor thrusts ``U = [u_0 ... u_{N-1}]`` (4 N), piecewise constant; the states follow by
  integrating the full rigid-body model (:mod:`flightstack.model.quadrotor`) with RK4 from the measured state
  (single shooting, so the QP has only 4 N primal variables plus slacks);
- cost: ``0.5 (sum_k |x_k - x*_k|_Q^2 + R |u_k - u*_k|^2)`` with a terminal weight, ``x*`` from the reference
  (position, velocity, the flat attitude of the reference acceleration) and ``u*`` its flat thrust;
- state rows, in this order (:class:`RowLayout`): the speed limit (N), linearized along a direction per node
  (see :meth:`CondensedOcp.linearize`); with ``controller.acceleration_limit`` the acceleration limit (N), the
  same way; the tilt (N); the body rates (3 N, node-major); the arena walls, floor and ceiling (3 N, node-major,
  when the flight volume is bounded). The speed and acceleration rows are soft and share one slack;
- barrier rows: one ECBF ``G_jk / alpha1 >= 0`` per neighbour slot ``j`` and ECBF node ``k``, node-major.

Neighbours enter through slots of 7 parameters (position, velocity, required distance). The functions are
generated for a few slot counts (:func:`slot_buckets`) and a step evaluates the smallest one that holds its
neighbours: unused slots are parked far away, where their barrier values are large and positive and their rows
never reach the QP.

Each evaluation is one call into C that returns everything the SQP iteration needs at a plan: the rollout, its
cost and exact-penalty terms, the barrier values and, for a linearization, the condensed sensitivities, the
gradient of the cost and every constraint row with its bounds (the Gauss-Newton Hessian follows from the
sensitivities by one BLAS product).
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from flightstack.control import ecbf
from flightstack.control.codegen import build_function, source_digest
from flightstack.model import quadrotor
from flightstack.model.flatness import flat_attitude

if TYPE_CHECKING:
    from flightstack.config import ControllerConfig, VehicleConfig

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: RK4 steps per shooting interval (one step over 0.1 s keeps rotations at 6 rad/s accurate to ~1e-3).
RK4_SUBSTEPS = 1
#: Bump when the generated functions change so cached compiled code is rebuilt.
FORMULATION_VERSION = "condensed-ss-v15"
#: Slot parameters: other entity's position (3), velocity (3), required distance D (1).
SLOT_PARAMS = 7
#: Exact (L1) penalties of the merit, shared by the QP's slacks (an Sl1QP method): per m^2 of ECBF violation
#: (G / alpha1), per unit of relative speed violation, and per unit of an exact violation of the hard constraints
#: (tilt in cosine, body rate in rad/s, arena in m) along a nonlinear rollout.
ECBF_PENALTY = 1e5
LIMIT_PENALTY = 1e4
HARD_PENALTY = 1e6
#: What DAQP takes as an infinite bound.
INF = 1e30
#: Below this fraction of the speed limit a node's speed row points towards its reference, not along its velocity.
SPEED_DIRECTION_MIN = 0.2
#: Compiler optimization of the generated functions (-O3 measures about 10 % faster than -O2 here).
OPT_FLAGS = "-O3"
#: Slot counts the functions are generated for (besides none and ``max_constraints``).
SLOT_BUCKETS = (4, 12)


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


def slot_buckets(max_constraints: int) -> tuple[int, ...]:
    """The slot counts the functions are generated for: 0, the members of ``SLOT_BUCKETS`` below
    ``max_constraints``, and ``max_constraints``."""
    return (0, *[b for b in SLOT_BUCKETS if b < max_constraints], max_constraints)


@dataclass(frozen=True)
class RowLayout:
    """Where each group of state rows sits (see the module's docstring).

    Attributes
    ----------
    soft : slice
        The speed and acceleration rows, which share the QP's limit slack.
    speed, acceleration, tilt, rates, arena : slice
        Each group (``acceleration`` and ``arena`` may be empty).
    total : int
        Number of state rows.
    """

    soft: slice
    speed: slice
    acceleration: slice
    tilt: slice
    rates: slice
    arena: slice
    total: int

    @classmethod
    def of(cls, n: int, *, acceleration: bool, bounded: bool) -> RowLayout:
        """The layout for ``n`` nodes."""
        soft = n * (2 if acceleration else 1)
        arena_end = soft + 4 * n + (3 * n if bounded else 0)
        return cls(soft=slice(0, soft), speed=slice(0, n), acceleration=slice(n, soft),
                   tilt=slice(soft, soft + n), rates=slice(soft + n, soft + 4 * n),
                   arena=slice(soft + 4 * n, arena_end), total=arena_end)


@dataclass(frozen=True)
class Plan:
    """A plan ``U`` (N, 4) rolled out.

    Attributes
    ----------
    U : ndarray, shape (N, 4)
        Motor thrusts of each interval, N.
    X : ndarray, shape (N, 13)
        States at nodes 1..N.
    accel : ndarray, shape (N, 3)
        Acceleration of each interval (ENU, m/s^2): at its first node, under its thrusts.
    cost : float
        Tracking cost.
    state_penalty : float
        The merit's penalty of the state constraints along the rollout.
    G : ndarray, shape (K, n_active)
        Exact ``G / alpha1`` (m^2) of the occupied slots at the K ECBF nodes.
    ecbf_violation : float
        Sum over neighbours of the largest node-weighted exact ECBF violation (m^2): node ``k`` of ``K`` weighs
        ``K / k`` (see :func:`ecbf_node_weights`), so a violation in the near future costs more than the same one
        at the end of the horizon.
    """

    U: Array
    X: Array
    accel: Array
    cost: float
    state_penalty: float
    G: Array
    ecbf_violation: float

    @property
    def merit(self) -> float:
        """Exact-penalty merit: cost + L1 penalties of the constraint violations (inf for a diverged rollout)."""
        merit = self.cost + self.state_penalty + ECBF_PENALTY * self.ecbf_violation
        return merit if math.isfinite(merit) else math.inf


@dataclass(frozen=True)
class Linearization:
    """The QP data around a plan.

    Attributes
    ----------
    S : ndarray, shape (13 N, 4 N)
        Condensed sensitivities, ``S[13 k + i, 4 j + l] = d x_{k+1, i} / d u_{j, l}``.
    H : ndarray, shape (4 N, 4 N)
        Gauss-Newton Hessian of the cost, ``S' Q S + R I``.
    grad : ndarray, shape (4 N,)
        Gradient of the cost.
    rows : ndarray, shape (n_state_rows, 4 N)
        State rows in the module's order, the speed rows relative to the limit (see :meth:`CondensedOcp.linearize`).
    lower, upper : ndarray, shape (n_state_rows,)
        Their bounds on the thrust step ``d``: ``lower <= rows d <= upper``.
    ecbf_rows : ndarray, shape (K n_active, 4 N)
        ``d (G / alpha1) / dU`` of the occupied slots, node-major (row ``kk * n_active + j``).
    speed_dir, accel_dir : ndarray, shape (N, 3)
        The unit directions of the speed and acceleration rows (zero where a row is left out, and every
        ``accel_dir`` without the acceleration limit).
    finite : bool
        False when a diverging rollout left non-finite sensitivities, gradients or rows.
    """

    S: Array
    H: Array
    grad: Array
    rows: Array
    lower: Array
    upper: Array
    ecbf_rows: Array
    speed_dir: Array
    accel_dir: Array
    finite: bool


class CondensedOcp:
    """The generated functions of one vehicle's problem and their evaluation.

    Parameters
    ----------
    vehicle : VehicleConfig
        The ego vehicle.
    controller : ControllerConfig
        Horizon, weights, limits, gains and slots.
    ecbf_nodes : ndarray of int, shape (K,)
        The nodes that carry the ECBF (0 is the measured state under the applied input).
    bounded : bool
        Whether the flight volume is bounded (arena rows).
    compile_code : bool
        Compile to C (default); ``False`` uses CasADi's virtual machine.
    """

    def __init__(self, vehicle: VehicleConfig, controller: ControllerConfig, ecbf_nodes: Array, *, bounded: bool,
                 compile_code: bool = True) -> None:
        self.vehicle = vehicle
        self.config = controller
        self.n = controller.n_intervals
        self.dt = controller.dt_s
        self.ecbf_nodes = np.asarray(ecbf_nodes, dtype=int)
        self.n_ecbf_nodes = len(self.ecbf_nodes)
        self.nu = 4 * self.n
        self.bounded = bounded
        self.acceleration_limit = bool(controller.acceleration_limit)
        self.layout = RowLayout.of(self.n, acceleration=self.acceleration_limit, bounded=bounded)
        self.n_state_rows = self.layout.total
        self.buckets = slot_buckets(controller.max_constraints)
        w = controller.weights
        q_diag = np.concatenate([w.position, w.velocity, w.attitude, w.body_rate]).astype(float)
        self.q_nodes = np.tile(q_diag, (self.n, 1))  # (N, 13)
        self.q_nodes[-1] *= w.terminal_factor
        self.r = float(w.thrust)
        self._sqrt_q_col = np.sqrt(self.q_nodes).reshape(-1, 1)
        self._diag = np.diag_indices(self.nu)
        self._cos_tilt = math.cos(vehicle.max_tilt_rad)
        self._rate_max = vehicle.max_body_rate_rad_s
        self._umin, self._umax = vehicle.motor_thrust_min_n, vehicle.motor_thrust_max_n
        self._no_rows = np.zeros((self.n_ecbf_nodes, 0))
        self._no_ecbf_rows = np.zeros((0, self.nu))
        self._build(compile_code)

    # ------------------------------------------------------------------ evaluation
    def bucket(self, n_active: int) -> int:
        """The smallest generated slot count that holds ``n_active`` neighbours."""
        return next(b for b in self.buckets if b >= n_active)

    def rollout(self, x0: Array, U: Array, x_ref: Array, u_ref: Array, arena: Array, slots: Array,
                n_active: int) -> Plan:
        """Roll ``U`` (N, 4) out from ``x0`` (13,) through the nonlinear model.

        ``x_ref`` (N, 13) and ``u_ref`` (N, 4) are the node references, ``arena`` (6,) the limits of the vehicle's
        centre (min xyz, max xyz; ignored when unbounded), ``slots`` (7, max_constraints) the neighbour slots of
        which the first ``n_active`` are occupied.
        """
        b = self.bucket(n_active)
        args = [x0, U.T, x_ref.T, u_ref.T, arena] + ([slots[:, :b]] if b else [])
        return self._plan(U, dict(zip(self._roll_names[b], self._roll[b](*args), strict=True)), b, n_active)

    def linearize(self, x0: Array, U: Array, ref: Array, yaw_half: Array, arena: Array, slots: Array,
                  n_active: int) -> tuple[Plan, Linearization, Array, Array]:
        """Roll ``U`` (N, 4) out and linearize the problem around it.

        ``ref`` (9, N) is the reference position, velocity and acceleration at nodes 1..N, ``yaw_half`` (2,) the
        cosine and sine of half the heading; ``arena``, ``slots`` and ``n_active`` as in :meth:`rollout`.

        The speed limit ``|v_k| <= v_max`` is linearized along a unit direction ``e_k`` per node: ``e_k . v_k <=
        v_max``. ``|v|^2`` has no gradient at rest, so its tangent lets a QP step from hover accelerate to any
        speed; any unit ``e_k`` gives a necessary condition of the limit instead, and the tangent of ``|v|`` when
        ``e_k = v_k / |v_k|``. Below ``SPEED_DIRECTION_MIN`` of the limit the node's direction towards its
        reference position is taken (where the step will go), or the row is left out (zero) when the plan sits on
        it. The rows stand for ``(|v_k|^2 - v_max^2) / v_max^2`` by its tangent at the limit, ``2 e_k . v_k /
        v_max - 2``, so that the QP's speed slack keeps the merit's relative measure to first order.

        Returns
        -------
        plan : Plan
        lin : Linearization
        x_ref : ndarray, shape (N, 13)
        u_ref : ndarray, shape (N, 4)
            The node references (attitude and thrust from the reference acceleration by differential flatness).
        """
        b = self.bucket(n_active)
        args = [x0, U.T, ref, yaw_half, arena] + ([slots[:, :b]] if b else [])
        out = dict(zip(self._lin_names[b], self._lin[b](*args), strict=True))
        plan = self._plan(U, out, b, n_active)
        ecbf_rows = self._no_ecbf_rows
        if n_active:
            k = self.n_ecbf_nodes
            ecbf_rows = out["ecbf_rows"].reshape(k, b, self.nu)[:, :n_active, :].reshape(-1, self.nu)
        S = out["S"].copy()
        with np.errstate(over="ignore", invalid="ignore"):  # a diverged rollout: see ``finite``
            J = S * self._sqrt_q_col
            H = J.T @ J  # BLAS: several times faster than the generated sparse products
        H[self._diag] += self.r
        lin = Linearization(S=S, H=H, grad=out["grad"][:, 0].copy(),
                            rows=out["rows"].copy(), lower=out["lower"][:, 0].copy(),
                            upper=out["upper"][:, 0].copy(), ecbf_rows=ecbf_rows, speed_dir=out["speed_dir"].T.copy(),
                            accel_dir=out["accel_dir"].T.copy(),
                            finite=math.isfinite(float(out["check"][0, 0])))
        return plan, lin, out["x_ref"].T.copy(), out["u_ref"].T.copy()

    def state_values(self, plan: Plan, lin: Linearization) -> Array:
        """The quantities of the state rows along ``plan`` in the rows' order and scale, shape (n_state_rows,):
        ``2 e_k . v_k / v_max`` along the speed rows' directions of ``lin``, ``2 e_k . a_k / a_max`` along its
        acceleration rows' (with the acceleration limit), cos(tilt), body rates, position."""
        X = plan.X
        parts = [2.0 / self.config.v_max_m_s * np.sum(lin.speed_dir * X[:, 3:6], axis=1)]
        if self.acceleration_limit:
            parts.append(2.0 / self.config.a_max_m_s2 * np.sum(lin.accel_dir * plan.accel, axis=1))
        parts += [1.0 - 2.0 * (X[:, 7] ** 2 + X[:, 8] ** 2), X[:, 10:13].reshape(-1)]
        if self.bounded:
            parts.append(X[:, 0:3].reshape(-1))
        return np.concatenate(parts)

    def _plan(self, U: Array, out: dict[str, Array], b: int, n_active: int) -> Plan:
        """A :class:`Plan` from one evaluation's named outputs (copied out of the function's buffers)."""
        G_active = self._no_rows
        if n_active:
            G_active = out["G"].reshape(self.n_ecbf_nodes, b)[:, :n_active].copy()
        return Plan(U=U, X=out["X"].T.copy(), accel=out["A"].T.copy(), cost=float(out["cost"][0, 0]),
                    state_penalty=float(out["penalty"][0, 0]), G=G_active,
                    ecbf_violation=float(out["violation"][0, 0]) if b else 0.0)

    # ------------------------------------------------------------------ generation
    def _build(self, compile_code: bool) -> None:
        """Generate, compile (cached) and load the rollout and linearization of every slot bucket."""
        n, k = self.n, self.n_ecbf_nodes
        vehicle_key = {name: getattr(self.vehicle, name) for name in (
            "mass_kg", "inertia_kg_m2", "arm_length_m", "yaw_torque_coefficient_m", "motor_thrust_min_n",
            "motor_thrust_max_n", "max_body_rate_rad_s", "max_tilt_rad")}
        cfg = self.config
        key = "|".join([
            FORMULATION_VERSION, repr(vehicle_key),
            repr((n, self.dt, self.ecbf_nodes.tolist(), cfg.alpha1, cfg.alpha2, cfg.v_max_m_s, RK4_SUBSTEPS,
                  ecbf.NORM_EPS, self.bounded, cfg.relative_velocity, self.acceleration_limit, cfg.a_max_m_s2)),
            repr(self.q_nodes.tolist()), repr(self.r), _source_digest(),
        ])
        ns, nu = self.n_state_rows, self.nu
        self._roll: dict[int, object] = {}
        self._roll_names: dict[int, list[str]] = {}
        self._lin: dict[int, object] = {}
        self._lin_names: dict[int, list[str]] = {}
        infos = []
        for b in self.buckets:
            slot_in = [(SLOT_PARAMS, b)] if b else []
            barrier_out = [(k * b, 1), (1, 1)] if b else []
            roll_in = [(13, 1), (4, n), (13, n), (4, n), (6, 1), *slot_in]
            roll_out = [(13, n), (1, 1), (1, 1), (3, n), *barrier_out]
            fn, info = build_function(functools.partial(self._make, b, False), key, f"fs_nmpc_roll{b}", roll_in,
                                      roll_out, compile_code=compile_code, opt_flags=OPT_FLAGS)
            self._roll[b] = fn
            self._roll_names[b] = ["X", "cost", "penalty", "A", *(["G", "violation"] if b else [])]
            infos.append(info)
            names = [*self._roll_names[b], "S", "grad", "rows", "lower", "upper", "speed_dir", "accel_dir", "x_ref",
                     "u_ref", "check", *(["ecbf_rows"] if b else [])]
            lin_out = [*roll_out, (13 * n, nu), (nu, 1), (ns, nu), (ns, 1), (ns, 1), (3, n), (3, n), (13, n), (4, n),
                       (1, 1), *([(k * b, nu)] if b else [])]
            lin_in = [(13, 1), (4, n), (9, n), (2, 1), (6, 1), *slot_in]
            fn, info = build_function(functools.partial(self._make, b, True), key, f"fs_nmpc_lin{b}", lin_in,
                                      lin_out, compile_code=compile_code, opt_flags=OPT_FLAGS)
            self._lin[b], self._lin_names[b] = fn, names
            infos.append(info)
        self.build_info = {
            "build_s": sum(float(i["build_s"]) for i in infos),
            "cached": all(bool(i["cached"]) for i in infos),
            "backend": str(infos[0]["backend"]),
        }
        log.info("NMPC functions ready in %.2f s (cached=%s, %s)", self.build_info["build_s"],
                 self.build_info["cached"], self.build_info["backend"])

    def _interval(self, linearize: bool):
        """One RK4 interval ``(x, u) -> x+`` (and its Jacobians ``A = dx+/dx``, ``B = dx+/du``)."""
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
        outs = [x, ca.jacobian(x, xk), ca.jacobian(x, uk)] if linearize else [x]
        return ca.Function("rk4", [xk, uk], outs)

    def _cost_and_penalty(self, X, U, accel, x_ref, u_ref, arena):
        """The tracking cost and the merit's penalty of the state constraints along ``X`` (13, N), with the
        intervals' accelerations ``accel`` (3, N) (MX).

        The penalty weighs the largest relative speed (and, with the limit, acceleration) violation by
        ``LIMIT_PENALTY`` and the largest tilt (cosine), body-rate (rad/s) and arena (m) violation by
        ``HARD_PENALTY``.
        """
        import casadi as ca

        err, du = X - x_ref, U - u_ref
        cost = 0.5 * (ca.sum1(ca.sum2(ca.DM(self.q_nodes.T) * err * err)) + self.r * ca.sum1(ca.sum2(du * du)))
        v2 = self.config.v_max_m_s ** 2
        speed2 = ca.sum1(X[3:6, :] * X[3:6, :])
        cos_tilt = 1.0 - 2.0 * (X[7, :] * X[7, :] + X[8, :] * X[8, :])
        soft = [ca.vec((speed2 - v2) / v2)]
        if self.acceleration_limit:
            a2 = self.config.a_max_m_s2 ** 2
            soft.append(ca.vec((ca.sum1(accel * accel) - a2) / a2))
        hard = [ca.vec(self._cos_tilt - cos_tilt), ca.vec(ca.fabs(X[10:13, :]) - self._rate_max)]
        if self.bounded:
            hard += [ca.vec(ca.repmat(arena[0:3], 1, self.n) - X[0:3, :]),
                     ca.vec(X[0:3, :] - ca.repmat(arena[3:6], 1, self.n))]
        return cost, LIMIT_PENALTY * ca.mmax(ca.vertcat(0, *soft)) + HARD_PENALTY * ca.mmax(ca.vertcat(0, *hard))

    def _barrier(self, x0, X, U, slots, b: int, with_gradient: bool):
        """``G / alpha1`` of ``b`` slots at the ECBF nodes, node-major (1, K b), and its gradient in ``(x_k, u_k)``
        (K b, 17) (MX)."""
        import casadi as ca

        cfg = self.config
        f = quadrotor.casadi_dynamics(self.vehicle)
        xk = ca.SX.sym("xk", 13)
        uk = ca.SX.sym("uk", 4)
        prm = ca.SX.sym("prm", SLOT_PARAMS)
        tk = ca.SX.sym("tk")
        acc = f(xk, uk)[3:6]
        p_other = prm[0:3] + prm[3:6] * tk
        g_expr = ecbf.ecbf_constraint(ca, p_other - xk[0:3], prm[3:6] - xk[3:6], acc, prm[6], cfg.alpha1,
                                      cfg.alpha2, conservative=cfg.relative_velocity == "conservative") / cfg.alpha1
        outs = [g_expr, ca.jacobian(g_expr, ca.vertcat(xk, uk))] if with_gradient else [g_expr]
        g_fun = ca.Function("g_slot", [xk, uk, prm, tk], outs)
        nodes = self.ecbf_nodes
        # Column kk * b + j is slot j at node nodes[kk].
        xk_all = ca.horzcat(*[ca.repmat(x0 if node == 0 else X[:, node - 1], 1, b) for node in nodes])
        uk_all = ca.horzcat(*[ca.repmat(U[:, node], 1, b) for node in nodes])
        t_all = ca.DM(np.repeat(nodes * self.dt, b)).T
        res = g_fun.map(b * len(nodes))(xk_all, uk_all, ca.repmat(slots, 1, len(nodes)), t_all)
        if not with_gradient:
            return res, None
        return res[0], ca.reshape(res[1], 17, b * len(nodes)).T

    def _violation(self, G, b: int):
        """The plan's node-weighted ECBF violation from ``G`` (1, K b) (see :class:`Plan`) (MX)."""
        import casadi as ca

        weights = ecbf_node_weights(self.n_ecbf_nodes)
        worst = None
        for kk in range(self.n_ecbf_nodes):
            node = ca.fmax(0, -G[0, kk * b:(kk + 1) * b]) / float(weights[kk])
            worst = node if worst is None else ca.fmax(worst, node)
        return ca.sum2(worst)

    def _make(self, b: int, linearize: bool):
        """The rollout (``linearize`` False) or linearization function with ``b`` slots (see the module's
        docstring and :meth:`rollout` / :meth:`linearize` for the inputs and outputs)."""
        import casadi as ca

        n = self.n
        interval = self._interval(linearize)
        x0 = ca.MX.sym("x0", 13)
        U = ca.MX.sym("U", 4, n)
        arena = ca.MX.sym("arena", 6)
        xs, jac_x, jac_u = [], [], []
        x = x0
        for k in range(n):
            out = interval.call([x, U[:, k]])
            x = out[0]
            xs.append(x)
            if linearize:
                jac_x.append(ca.densify(out[1]))
                jac_u.append(ca.densify(out[2]))
        X = ca.horzcat(*xs)
        starts = ca.horzcat(x0, X[:, : n - 1])  # the first node of each interval
        accel, accel_x, accel_u = self._accelerations(starts, U, linearize)
        if linearize:
            ref = ca.MX.sym("ref", 9, n)
            yaw_half = ca.MX.sym("yaw_half", 2)
            x_ref, u_ref = self._node_references(ref, yaw_half)
            inputs = [x0, U, ref, yaw_half, arena]
        else:
            x_ref, u_ref = ca.MX.sym("x_ref", 13, n), ca.MX.sym("u_ref", 4, n)
            inputs = [x0, U, x_ref, u_ref, arena]
        outputs = [X, *self._cost_and_penalty(X, U, accel, x_ref, u_ref, arena), accel]
        G = dG = None
        if b:
            slots = ca.MX.sym("slots", SLOT_PARAMS, b)
            inputs.append(slots)
            G, dG = self._barrier(x0, X, U, slots, b, linearize)
            outputs += [G.T, self._violation(G, b)]
        name = f"fs_nmpc_{'lin' if linearize else 'roll'}{b}"
        if linearize:
            outputs += self._linear_terms(X, U, ref, x_ref, u_ref, arena, jac_x, jac_u, dG, b,
                                          (starts, accel, accel_x, accel_u))
        return ca.Function(name, inputs, [ca.densify(o) for o in outputs])

    def _accelerations(self, states, U, with_jacobians: bool):
        """The acceleration ``dv/dt`` (3, N) of each interval at its first node ``states`` (13, N) under ``U`` (4,
        N), and with ``with_jacobians`` the lists of its (3, 13) and (3, 4) Jacobians per interval (MX)."""
        import casadi as ca

        xk = ca.SX.sym("xk", 13)
        uk = ca.SX.sym("uk", 4)
        acc = quadrotor.casadi_dynamics(self.vehicle)(xk, uk)[3:6]
        outs = [acc, ca.jacobian(acc, xk), ca.jacobian(acc, uk)] if with_jacobians else [acc]
        res = ca.Function("accel", [xk, uk], outs).map(self.n).call([states, U])
        if not with_jacobians:
            return res[0], None, None
        jx = [res[1][:, 13 * k: 13 * (k + 1)] for k in range(self.n)]
        ju = [res[2][:, 4 * k: 4 * (k + 1)] for k in range(self.n)]
        return res[0], jx, ju

    def _node_references(self, ref, yaw_half):
        """Node references ``x_ref`` (13, N) and ``u_ref`` (4, N) from the reference ``ref`` (9, N) (MX)."""
        import casadi as ca

        refk = ca.SX.sym("refk", 9)
        yh = ca.SX.sym("yh", 2)
        q_ref, thrust_ref = flat_attitude(ca, refk[6], refk[7], refk[8], yh[0], yh[1], self.vehicle.mass_kg)
        x_node = ca.vertcat(refk[0:6], *q_ref, 0, 0, 0)
        u_node = ca.fmin(ca.fmax(thrust_ref / 4.0, self._umin), self._umax) * ca.DM.ones(4)
        node_ref = ca.Function("node_ref", [refk, yh], [x_node, u_node]).map(self.n)
        return node_ref(ref, ca.repmat(yaw_half, 1, self.n))

    @staticmethod
    def _row_direction(value, towards, slow_below: float):
        """The unit direction of a soft row (MX, 3): along ``value``, or along ``towards`` while ``|value| <
        slow_below``; zero when that has no length."""
        import casadi as ca

        e = ca.if_else(ca.norm_2(value) < slow_below, towards, value)
        size = ca.norm_2(e)
        return e / ca.fmax(size, 1e-9) * (size > 1e-9)

    def _acceleration_rows(self, ref, sens, accel_terms) -> tuple[list, list, list]:
        """The acceleration rows ``|a_k| <= a_max`` of the intervals (none without the limit), linearized along a
        direction like the speed rows: rows (1, 4 N) standing for ``(|a_k|^2 - a_max^2) / a_max^2`` by
        ``2 e_k . a_k / a_max - 2``, their upper bounds, and the directions (3, N; zero without the limit) (MX).
        Interval 0 starts at the measured state, so only its thrusts move its row."""
        import casadi as ca

        n, a_max = self.n, self.config.a_max_m_s2
        starts, accel, jx, ju = accel_terms
        if not self.acceleration_limit:
            return [], [], [ca.DM.zeros(3)] * n
        rows, upper, directions = [], [], []
        for k in range(n):
            a = accel[:, k]
            e = self._row_direction(a, ref[0:3, k] - starts[0:3, k], SPEED_DIRECTION_MIN * a_max)
            directions.append(e)
            row = ca.horzcat(ca.MX(1, 4 * k), ca.mtimes(e.T, ju[k]), ca.MX(1, 4 * (n - k - 1)))
            if k:
                row = row + ca.mtimes(ca.mtimes(e.T, jx[k]), sens[k - 1])
            rows.append(2.0 / a_max * row)
            upper.append(2.0 / a_max * (a_max - ca.dot(e, a)))
        return rows, upper, directions

    def _linear_terms(self, X, U, ref, x_ref, u_ref, arena, jac_x, jac_u, dG, b: int, accel_terms) -> list:
        """``S, grad, rows, lower, upper, speed_dir, accel_dir, x_ref, u_ref, check[, ecbf_rows]`` (MX; see
        :class:`Linearization`; its Hessian is formed from ``S`` in NumPy). ``accel_terms`` are the intervals' first
        nodes (13, N), accelerations (3, N) and their Jacobians (:meth:`_accelerations`).

        Condensing follows ``S_{k+1} = A_k S_k + B_k E_k`` node by node; the blocks keep their structural zeros
        (inputs after the node) so that the products skip them.
        """
        import casadi as ca

        n, v_max = self.n, self.config.v_max_m_s
        sens = []
        for k in range(n):
            right = ca.MX(13, 4 * (n - k - 1))
            if k == 0:
                sens.append(ca.horzcat(jac_u[0], right))
            else:
                sens.append(ca.horzcat(ca.mtimes(jac_x[k], sens[-1][:, : 4 * k]), jac_u[k], right))
        grad = self.r * (ca.vec(U) - ca.vec(u_ref))
        for k in range(n):
            grad = grad + ca.mtimes(sens[k].T, ca.DM(self.q_nodes[k]) * (X[:, k] - x_ref[:, k]))
        speed_rows, speed_upper, directions = [], [], []
        for k in range(n):
            v = X[3:6, k]
            e = self._row_direction(v, ref[0:3, k] - X[0:3, k], SPEED_DIRECTION_MIN * v_max)
            directions.append(e)
            speed_rows.append(2.0 / v_max * ca.mtimes(e.T, sens[k][3:6, :]))
            speed_upper.append(2.0 / v_max * (v_max - ca.dot(e, v)))
        accel_rows, accel_upper, accel_dirs = self._acceleration_rows(ref, sens, accel_terms)
        tilt_rows = [-4.0 * (X[7, k] * sens[k][7, :] + X[8, k] * sens[k][8, :]) for k in range(n)]
        cos_tilt = 1.0 - 2.0 * (X[7, :] * X[7, :] + X[8, :] * X[8, :])
        rows = [*speed_rows, *accel_rows, *tilt_rows, *[sens[k][10:13, :] for k in range(n)]]
        n_soft = n + len(accel_rows)
        lower = [-INF * ca.DM.ones(n_soft), ca.vec(self._cos_tilt - cos_tilt), ca.vec(-self._rate_max - X[10:13, :])]
        upper = [ca.vertcat(*speed_upper, *accel_upper), INF * ca.DM.ones(n), ca.vec(self._rate_max - X[10:13, :])]
        if self.bounded:
            rows += [sens[k][0:3, :] for k in range(n)]
            lower.append(ca.vec(ca.repmat(arena[0:3], 1, n) - X[0:3, :]))
            upper.append(ca.vec(ca.repmat(arena[3:6], 1, n) - X[0:3, :]))
        S, rows = ca.vertcat(*sens), ca.vertcat(*rows)
        check = ca.sum1(ca.sum2(S)) + ca.sum1(grad) + ca.sum1(ca.sum2(rows))
        outputs = [S, grad, rows, ca.vertcat(*lower), ca.vertcat(*upper), ca.horzcat(*directions),
                   ca.horzcat(*accel_dirs), x_ref, u_ref, check]
        if b:
            ecbf_rows = []
            for kk, node in enumerate(self.ecbf_nodes):
                g = dG[kk * b:(kk + 1) * b, :]
                row = ca.horzcat(ca.MX(b, 4 * node), g[:, 13:17], ca.MX(b, 4 * (n - node - 1)))
                if node > 0:
                    row = row + ca.mtimes(g[:, 0:13], sens[node - 1])
                ecbf_rows.append(row)
            outputs.append(ca.vertcat(*ecbf_rows))
        return outputs


def _source_digest() -> str:
    """Hash of the modules whose expressions end up in the generated C functions (with FORMULATION_VERSION)."""
    here = Path(__file__).resolve().parent
    return source_digest([here / "ocp.py", here / "ecbf.py", here.parent / "model" / "quadrotor.py",
                          here.parent / "model" / "flatness.py"])
