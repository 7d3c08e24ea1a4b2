"""Trust-region SQP on the condensed ECBF-NMPC problem (:mod:`flightstack.control.ocp`).

Each iteration linearizes the problem at the current plan, assembles the dense QP in ``z = [d, s_ecbf,
s_limit]`` (the thrust step, one slack per neighbour, one for the speed and acceleration limits), screens out the
rows that cannot become active within the step, solves it with DAQP warm-started from the previous active set,
and tests the rolled-out step against the exact-penalty (L1) merit: a step is applied only if the merit falls by
``TRUST_ACCEPT`` of what the QP predicted. A rejected step gets a second-order correction (the QP once more, its
bounds shifted by the overshoot the rollout showed); if that fails too, the plan is kept and the trust region
shrinks, which carries over to the next control step. Because the QP minimizes a model of that same merit (an
Sl1QP method), steps are accepted whenever the linearization is trustworthy. Without neighbours (and without the
acceleration limit) an iteration is a plain real-time iteration: one QP, one full step.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import daqp
import numpy as np
from numpy.typing import NDArray

from flightstack.control.eventlog import EventLog
from flightstack.control.ocp import (
    ECBF_PENALTY,
    INF,
    LIMIT_PENALTY,
    CondensedOcp,
    Linearization,
    Plan,
    ecbf_node_weights,
)

if TYPE_CHECKING:
    from flightstack.config import ControllerConfig, VehicleConfig

Array = NDArray[np.float64]

#: Small quadratic penalty on the slacks (keeps the QP Hessian positive definite).
SLACK_QUADRATIC = 1e2
#: A nonlinear ECBF violation below this (m^2, G / alpha1) counts as satisfied, and so does a QP slack below
#: ``SLACK_TOLERANCE``.
ECBF_TOLERANCE = 1e-4
SLACK_TOLERANCE = 1e-6
#: DAQP exit flag of an infeasible problem, and iteration cap.
DAQP_EXIT_INFEASIBLE = -1
DAQP_EXIT_ITERATION_LIMIT = -4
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


@dataclass
class _Context:
    """What stays fixed during one control step: initial state, the sampled reference (9, N), heading, arena, the
    node references (N, 13) and (N, 4), slots."""

    x0: Array
    ref: Array
    yaw_half: Array
    arena: Array
    x_ref: Array
    u_ref: Array
    slots: Array
    n_active: int


@dataclass(frozen=True)
class _QpBuffers:
    """The arrays of the QP of one neighbour count, whose constant parts (slack columns, penalties, the slacks'
    bounds) are set once: ``H`` (nv, nv), ``f`` (nv,), ``A`` (n_rows, nv), ``bu``/``bl`` (nv + n_rows,) with ``nv =
    4 N + n_active + 1`` and ``n_rows = n_state_rows + K n_active`` (see :meth:`TrustRegionSqp._qp`)."""

    H: Array
    f: Array
    A: Array
    bu: Array
    bl: Array

    @classmethod
    def allocate(cls, nu: int, n_soft: int, n_state_rows: int, n_ecbf_nodes: int, n_active: int) -> _QpBuffers:
        """Buffers for ``nu`` thrust steps, ``n_soft`` speed and acceleration rows, the state rows and ``n_active``
        neighbours."""
        nv = nu + n_active + 1
        H = np.zeros((nv, nv))
        H[np.arange(nu, nv), np.arange(nu, nv)] = SLACK_QUADRATIC
        f = np.empty(nv)
        f[nu: nu + n_active] = ECBF_PENALTY
        f[-1] = LIMIT_PENALTY
        A = np.zeros((n_state_rows + n_ecbf_nodes * n_active, nv))
        A[:n_soft, -1] = -1.0  # speed and acceleration: row - s <= upper
        # ECBF row kk * n_active + j uses slack j with the weight of node kk.
        A[n_state_rows:, nu: nu + n_active] = np.kron(ecbf_node_weights(n_ecbf_nodes)[:, None], np.eye(n_active))
        bu = np.full(nv + A.shape[0], INF)
        bl = np.zeros(nv + A.shape[0])  # the slacks are non-negative
        return cls(H=H, f=f, A=A, bu=bu, bl=bl)


@dataclass(frozen=True)
class SqpStep:
    """What one control step's SQP applies.

    Attributes
    ----------
    U : ndarray, shape (N, 4)
        Motor thrusts of each interval, N.
    X : ndarray, shape (N, 13)
        States at nodes 1..N: the rollout of ``U``, or the linearization's prediction after a plain real-time
        iteration.
    G : ndarray, shape (K, n_active)
        Exact ``G / alpha1`` (m^2) of the occupied slots at the ECBF nodes, along ``X``.
    iterations : int
        SQP iterations used.
    relaxed : bool
        Whether the last accepted QP needed an ECBF slack.
    """

    U: Array
    X: Array
    G: Array
    iterations: int
    relaxed: bool


def _merit_ratio(plan: Plan, trial: Plan, predicted: float) -> float:
    """The merit decrease from ``plan`` to ``trial`` over the QP's predicted decrease (+-1 when none was
    predicted)."""
    actual = plan.merit - trial.merit
    return actual / predicted if predicted > 1e-9 else (1.0 if actual >= 0.0 else -1.0)


class TrustRegionSqp:
    """The SQP of one vehicle's controller, with what carries over between control steps (the trust radius, the
    QP's active sets and arrays).

    Parameters
    ----------
    ocp : CondensedOcp
        The problem's generated functions.
    vehicle : VehicleConfig
        Motor-thrust, tilt and body-rate limits.
    controller : ControllerConfig
        Speed limit, iterations and the trust region's floor.
    events : EventLog
        Where the solver's warnings go.

    Attributes
    ----------
    qp_solver : callable
        The QP solver, ``daqp.solve``'s signature and results ``(z, objective, exit flag, info)``: the seam for
        fault injection and tests (a solver that returns an exit flag below 1 fails every QP of the step).
    """

    def __init__(self, ocp: CondensedOcp, vehicle: VehicleConfig, controller: ControllerConfig,
                 events: EventLog) -> None:
        self.qp_solver: Callable[..., tuple[Any, Any, int, Any]] = daqp.solve
        self.ocp = ocp
        self.vehicle = vehicle
        self.config = controller
        self.n = ocp.n
        self.nu = ocp.nu
        self.n_state_rows = ocp.n_state_rows
        self.layout = ocp.layout
        self.n_ecbf_nodes = ocp.n_ecbf_nodes
        self._umin = vehicle.motor_thrust_min_n
        self._umax = vehicle.motor_thrust_max_n
        self._cos_tilt = math.cos(vehicle.max_tilt_rad)
        self._rate_max = vehicle.max_body_rate_rad_s
        self._log = events
        self._trust_n = TRUST_INIT_N
        self._active_set: dict[int, Array] = {}
        self._qp_buffers: dict[int, _QpBuffers] = {}

    def solve(self, x0: Array, U: Array, ref: Array, yaw_half: Array, arena: Array, slots: Array,
              n_active: int) -> SqpStep | None:
        """One control step's SQP from the warm start ``U``; ``None`` when the very first QP fails.

        Parameters
        ----------
        x0 : ndarray, shape (13,)
            Measured state (ENU/FLU, unit quaternion).
        U : ndarray, shape (N, 4)
            Warm start, N.
        ref : ndarray, shape (9, N)
            Reference position, velocity and acceleration at nodes 1..N.
        yaw_half : ndarray, shape (2,)
            Cosine and sine of half the heading to hold.
        arena : ndarray, shape (6,)
            Limits of the vehicle's centre (min xyz, max xyz), m; ignored by an unbounded problem.
        slots : ndarray, shape (7, max_constraints)
            Neighbour slots, the first ``n_active`` occupied.
        n_active : int

        Returns
        -------
        SqpStep or None
        """
        n, nu = self.n, self.nu
        plan, lin, ctx = self._linearize(x0, U, ref, yaw_half, arena, slots, n_active)
        if not lin.finite:
            return None  # the rollout itself diverged: nothing to linearize around
        # The acceleration rows' linearization is poor for full steps (the attitude that produces the acceleration
        # moves with every thrust change): with the limit, steps are checked like those with neighbours.
        if n_active == 0 and not self.ocp.acceleration_limit:
            z = self._solve_qp(n_active, U, *self._qp(plan, lin, ctx, math.inf))
            if z is None:
                return None
            # Nothing to avoid: a plain real-time iteration, one full step, states predicted by the linearization.
            d = z[:nu]
            U_new = np.clip(U + d.reshape(n, 4), self._umin, self._umax)
            X_new = plan.X + (lin.S @ d).reshape(n, 13)
            return SqpStep(U_new, X_new, plan.G, 1, False)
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
        return SqpStep(plan.U, plan.X, plan.G, iterations, relaxed)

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
        nu, nb = self.nu, H.shape[0]
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging rollout: no correction
            change = self.ocp.state_values(trial, lin) - self.ocp.state_values(plan, lin)
            if ctx.n_active:
                change = np.concatenate([change, (trial.G - plan.G).reshape(-1)])
            shift = change - A[:, :nu] @ z[:nu]
        if not np.isfinite(shift).all():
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
        return self.ocp.rollout(ctx.x0, U, ctx.x_ref, ctx.u_ref, ctx.arena, ctx.slots, ctx.n_active)

    def _linearize(self, x0: Array, U: Array, ref: Array, yaw_half: Array, arena: Array, slots: Array,
                   n_active: int) -> tuple[Plan, Linearization, _Context]:
        """First evaluation of a control step: the rollout, its references and linearization."""
        plan, lin, x_ref, u_ref = self.ocp.linearize(x0, U, ref, yaw_half, arena, slots, n_active)
        ctx = _Context(x0=x0, ref=ref, yaw_half=yaw_half, arena=arena, x_ref=x_ref, u_ref=u_ref, slots=slots,
                       n_active=n_active)
        return plan, lin, ctx

    def _linearize_at(self, plan: Plan, ctx: _Context) -> Linearization:
        """Linearization around an accepted plan (later SQP iterations)."""
        return self.ocp.linearize(ctx.x0, plan.U, ctx.ref, ctx.yaw_half, ctx.arena, ctx.slots, ctx.n_active)[1]

    def _model_merit(self, plan: Plan, lin: Linearization, qp: tuple[Array, Array, Array, Array, Array],
                     z: Array) -> float:
        """The merit the QP's linear-quadratic model predicts for its solution ``z = [d, slacks]``."""
        f = qp[1]
        nu = self.nu
        d = z[:nu]
        cost = plan.cost + float(lin.grad @ d + 0.5 * d @ (lin.H @ d))
        return cost + float(f[nu:] @ z[nu:])

    def _qp(self, plan: Plan, lin: Linearization, ctx: _Context,
            trust_n: float) -> tuple[Array, Array, Array, Array, Array]:
        """The condensed QP in ``z = [d (4 N), s_ecbf (n_active), s_limit]``, ``d`` the thrust step.

        ``min 0.5 z'Hz + f'z`` subject to ``bl <= [z; A z] <= bu``. Rows: speed (N) and acceleration (N, with the
        limit), relative to their limits, softened by ``s_limit``; tilt (N), body rates (3 N) and arena (3 N, if
        any), hard; the ECBF rows (K x n_active),
        each softened by its neighbour's slack. The arrays are the controller's buffers for this ``n_active``,
        overwritten by the next call with the same count.
        """
        nu, n_active, ns = self.nu, ctx.n_active, self.n_state_rows
        qp = self._qp_buffers.get(n_active)
        if qp is None:
            qp = self._qp_buffers[n_active] = _QpBuffers.allocate(nu, self.layout.soft.stop, ns, self.n_ecbf_nodes,
                                                                  n_active)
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
        rows = self._screen_rows(bl[nb:], bu[nb:], A, bl[:self.nu], bu[:self.nu])
        keep = np.concatenate([np.arange(nb), nb + rows])
        A_k, bu_k, bl_k = A[rows], bu[keep], bl[keep]
        sense = np.zeros(len(keep), dtype=np.int32)
        prev = self._active_set.get(n_active)
        if prev is not None:
            lam = prev[keep]
            sense[lam != 0.0] = DAQP_ACTIVE
            sense[lam < 0.0] |= DAQP_LOWER
        z, _, exitflag, info = self.qp_solver(H, f, A_k, bu_k, bl_k, sense, iter_limit=QP_ITERATION_LIMIT)
        if exitflag == DAQP_EXIT_INFEASIBLE:
            nu = self.nu
            bu_d, bl_d = (self._umax - U).reshape(-1), (self._umin - U).reshape(-1)
            rows = self._screen_rows(bl[nb:], bu[nb:], A, bl_d, bu_d)
            keep = np.concatenate([np.arange(nb), nb + rows])
            A_k, bu_k, bl_k = A[rows], bu[keep], bl[keep]
            bu_k[:nu], bl_k[:nu] = bu_d, bl_d
            self._log(logging.INFO, "trust", "hard constraints unreachable within the trust region: solving over the "
                      "whole thrust range")
            z, _, exitflag, info = self.qp_solver(H, f, A_k, bu_k, bl_k, np.zeros(len(keep), dtype=np.int32),
                                                  iter_limit=QP_ITERATION_LIMIT)
        rows_of = self.layout
        for (first, last), label in (((rows_of.tilt.start, rows_of.rates.stop), "tilt and body-rate"),
                                     ((rows_of.tilt.start, rows_of.total), "tilt, body-rate and arena")):
            if exitflag != DAQP_EXIT_INFEASIBLE:
                break
            # The state is already outside these limits and cannot be brought back within one horizon: solve this
            # step without their rows (their exact violation still weighs in the merit).
            kept = np.flatnonzero((rows < first) | (rows >= last))
            sub = np.concatenate([np.arange(nb), nb + kept])
            self._log(logging.WARNING, "hard", "hard state constraints infeasible: solving this step without the %s "
                      "rows", label)
            z, _, exitflag, info = self.qp_solver(H, f, A_k[kept], bu_k[sub], bl_k[sub],
                                                  np.zeros(len(sub), dtype=np.int32), iter_limit=QP_ITERATION_LIMIT)
            keep = np.concatenate([np.arange(nb), nb + rows[kept]])
        if exitflag < 1 or not np.isfinite(z).all():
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
        ns, layout = self.n_state_rows, self.layout
        keep = np.ones(len(lower), dtype=bool)
        if len(lower) > ns:
            # ECBF row r: A_r d + w s >= lower_r. Its smallest value over the step's box, with the slack at zero;
            # a row that holds there holds for every step the QP can take.
            a = A[ns:, : len(step_lower)]
            reach = np.minimum(a * step_lower, a * step_upper).sum(axis=1)
            keep[ns:] = reach < lower[ns:] + ECBF_SCREEN_MARGIN
        # Tilt rows: lower = cos(max_tilt) - cos(tilt); far when the tilt is below half the limit.
        tilt, rate, arena = layout.tilt, layout.rates, layout.arena
        keep[tilt] = lower[tilt] > self._cos_tilt - math.cos(0.5 * self.vehicle.max_tilt_rad)
        # Rate rows: lower = -max - omega, upper = max - omega; far from both when |omega| is small.
        margin = np.minimum(upper[rate], -lower[rate])
        keep[rate] = margin < (1.0 - SCREEN_FRACTION) * self._rate_max
        keep[arena] = np.minimum(upper[arena], -lower[arena]) < SCREEN_DISTANCE_M
        return np.flatnonzero(keep)
