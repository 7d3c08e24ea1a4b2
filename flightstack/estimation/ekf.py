"""The onboard state estimator: an error-state EKF on IMU and motion capture, fused at the capture time.

Design
------
*Nominal state* (16): position ``p`` and velocity ``v`` (ENU, m, m/s), attitude ``q`` (FLU -> ENU, ``[w, x, y, z]``)
and two auxiliary 3-vectors whose meaning depends on the process model (below). *Error state* (15), the Kalman
filter's: ``[dp, dv, dtheta, daux1, daux2]`` with the attitude error a small rotation in the body frame,
``q_true = q ⊗ exp(dtheta)``. The Kalman filter's predict ``P' = F P F^T + Q`` and its Joseph-form update, and the
error injected into the nominal state after each update (then reset to zero), run for the IMU model and the mocap
update as generated C (:mod:`flightstack.estimation.ekf_steps`, held against filterpy's
:func:`filterpy.kalman.predict` and :func:`filterpy.kalman.update` in the tests); the mocap-only model predicts with
filterpy.

Two process models, switched automatically (and logged):

``"imu"`` (``HIGHRES_IMU`` present)
    ``aux1, aux2`` = gyro bias and accelerometer bias (FLU). The IMU drives the prediction: specific force FRD ->
    FLU, minus the accelerometer bias, rotated to ENU, plus gravity; gyro FRD -> FLU minus its bias integrates the
    attitude. Between two samples the input is their average (the IMU signal is taken as piecewise linear), after
    the newest sample it is held. Process noise: IMU white noise and bias random walks (noise densities).
    The output body rates are the newest bias-corrected gyro sample.
``"mocap_only"`` (no IMU sample for ``imu_timeout_s``)
    ``aux1, aux2`` = body rates (FLU) and acceleration (ENU). Constant acceleration and constant rate, each decaying
    with a time constant (a Singer model, so that a prediction through a mocap dropout settles instead of
    extrapolating an acceleration forever), driven by white jerk and white angular acceleration. The body rates are
    estimated from the attitude measurements. When the IMU comes back, the biases last estimated are restored.

Measurements: mocap position (``H`` = identity on ``dp``) and attitude, whose residual is the rotation vector
``log(q^* ⊗ q_mocap)`` (identity on ``dtheta``). Each of the two innovations must pass a chi-square gate
(``gate_probability``, 3 degrees of freedom each, on ``H P H^T + R``), unless it is within ``gate_floor_m`` /
``gate_floor_rad`` (centimetres are the filter's own model error, not an outlier); a rejected sample is counted
``gated``. If every sample is gated for ``reinit_after_s``, two cases differ. When mocap was being fused up to the
first gated sample (within ``dropout_after_s``), the IMU drives the filter and mocap itself jumped: the first gated
sample lies ``wrong_pose_jump_m`` or more from the last fused one (a body does not move that far in a frame or two),
mocap is wrong (a mislabelled or swapped rigid body), the re-initialization is refused (counted ``reinit_refused``,
logged as an error) and the estimate ages into ``"dropout"`` and ``"lost"`` while the samples stay gated; the true
pose, when it comes back, passes the gate again. Otherwise (after a dropout, without IMU, or a mocap track that runs
on from the last fused sample while the estimate left it: the filter's own drift at a touchdown or in a hard
manoeuvre, however far it went) the filter re-initializes from mocap (velocity from the last two gated samples) and
logs a warning.

Latency: the filter keeps ``history_s`` of events (IMU samples and fused mocap samples), each with the filter state
after it. A mocap sample is fused at its capture time: the state of the last event before the capture is restored,
predicted to the capture time, updated, and every later event is re-applied. Mocap samples fused after the newest
IMU sample were predicted with its input held; the next IMU sample re-applies them on the piecewise-linear input
(otherwise a short pulse, such as a touchdown's, would be integrated only in part). A sample older than the history is
``stale``; one older than an already fused one is fused the same way and counted ``out_of_order``.
:meth:`Estimator.estimate` predicts the newest state to the control tick without changing the filter, at most
``max_prediction_s`` ahead. Over an interval of up to ``_COVARIANCE_FREE_PREDICTION_S`` (the few milliseconds
since the newest IMU or mocap sample) only the state is predicted and the standard deviations reported are those
at the newest filter time; over a longer one (a dropout without IMU) the covariance is propagated too.

Health tells late, wrong and gone mocap apart: ``"initializing"`` until ``init_samples`` mocap samples are fused
after a (re-)initialization; ``"ok"`` while fused samples arrive and the newest capture is at most
``dropout_after_s`` old; ``"late"`` while fused samples keep arriving but describe the past (delivery latency on a
loaded machine: each is fused at its capture time, so the estimate stays good); ``"dropout"`` once no sample has
been fused for ``dropout_after_s`` of arrival time (frames gone, or every one gated as wrong: the ``gated``
counter tells which), and ``"lost"`` past ``lost_after_s``. Fused mocap brings it back.

The velocity claim is measured by :func:`flightstack.sim.ekf_evaluation.evaluate_velocity_rmse` on a synthetic lab.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import predict as kf_predict
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from flightstack import frames
from flightstack.enums import TextEnum
from flightstack.estimation import ekf_steps
from flightstack.estimation.config import EstimatorConfig
from flightstack.estimation.ekf_steps import imu_step, mocap_update
from flightstack.model.quadrotor import GRAVITY_M_S2

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

MODE_IMU = "imu"
MODE_MOCAP_ONLY = "mocap_only"

_N = 15  # error-state size
#: Longest prediction of :meth:`Estimator.estimate` that leaves the covariance as it is, s.
_COVARIANCE_FREE_PREDICTION_S = 0.025
_P, _V, _TH, _AUX1, _AUX2 = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
_I3 = np.eye(3)
#: Error-state indices of the (position, velocity, acceleration) chain and the (attitude, rate) chain, in the order
#: of filterpy's ``Q_continuous_white_noise(..., block_size=3, order_by_dim=False)``.
_TRANSLATION_CHAIN = np.r_[0:6, 12:15]
_ROTATION_CHAIN = np.r_[6:12]


class MocapVerdict(TextEnum):
    """What :meth:`Estimator.on_mocap` did with a sample (the value is also its counter's key)."""

    ACCEPTED = "accepted"
    INITIALIZED = "initialized"
    REINITIALIZED = "reinitialized"
    GATED = "gated"
    STALE = "stale"
    DUPLICATE = "duplicate"
    NON_FINITE = "non_finite"
    NON_UNIT = "non_unit"
    INVALID = "invalid"

    @property
    def accepted(self) -> bool:
        """Whether the sample entered the filter."""
        return self in (MocapVerdict.ACCEPTED, MocapVerdict.INITIALIZED, MocapVerdict.REINITIALIZED)


@dataclass(frozen=True)
class Estimate:
    """The estimator's output at one time.

    Attributes
    ----------
    t_s : float
        Time the estimate is predicted to, s (the caller's clock).
    state : ndarray, shape (13,)
        ``[p_enu_m, v_enu_m_s, q_enu_flu_wxyz, omega_flu_rad_s]``.
    pos_std_m, vel_std_m_s, att_std_rad : ndarray, shape (3,)
        1-sigma from the covariance (attitude: body-frame small rotation).
    health : str
        ``"initializing"``, ``"ok"``, ``"late"``, ``"dropout"`` or ``"lost"``.
    mocap_age_s : float
        ``t_s`` minus the capture time of the newest fused mocap sample (``inf`` before the first).
    mode : str
        Process model: ``"imu"``, ``"mocap_only"``, or ``"none"`` before initialization.
    """

    t_s: float
    state: Array
    pos_std_m: Array
    vel_std_m_s: Array
    att_std_rad: Array
    health: str
    mocap_age_s: float
    mode: str


class _Node:
    """Filter state after one event: nominal state, error covariance, process model, IMU input held."""

    __slots__ = ("bias", "bias_cov", "cov", "mode", "t_imu_s", "t_s", "u", "x")

    def __init__(self, t_s: float, x: Array, cov: Array, mode: str, u: Array | None, t_imu_s: float,
                 bias: Array | None, bias_cov: Array | None) -> None:
        self.t_s = t_s
        self.x = x  # [p (3), v (3), q (4), aux1 (3), aux2 (3)]
        self.cov = cov  # (15, 15)
        self.mode = mode
        self.u = u  # IMU input at t_s, FLU [specific force (3), rates (3)]; None in mocap-only mode
        self.t_imu_s = t_imu_s  # time of the newest IMU sample applied
        self.bias = bias  # biases remembered while in mocap-only mode, (6,)
        self.bias_cov = bias_cov  # (6, 6)

    def replace(self, **changes: Any) -> _Node:
        """A copy with the attributes named in ``changes`` set to their new values (the arrays are shared)."""
        node = _Node(self.t_s, self.x, self.cov, self.mode, self.u, self.t_imu_s, self.bias, self.bias_cov)
        for name, value in changes.items():
            setattr(node, name, value)
        return node


class _Event:
    """An IMU sample (``u``) or a fused mocap sample (``pos``, ``q``) and the filter state after it."""

    __slots__ = ("kind", "node", "pos", "q", "t_s", "u")

    def __init__(self, t_s: float, kind: str, node: _Node, *, u: Array | None = None, pos: Array | None = None,
                 q: Array | None = None) -> None:
        self.t_s = t_s
        self.kind = kind
        self.node = node
        self.u = u
        self.pos = pos
        self.q = q


def _unit(q_wxyz: Array) -> Array:
    return q_wxyz / np.linalg.norm(q_wxyz)


class Estimator:
    """Error-state EKF of one vehicle (see the module docstring for the design).

    Parameters
    ----------
    config : EstimatorConfig

    Attributes
    ----------
    counters : collections.Counter
        Mocap verdicts (``accepted``, ``gated``, ``stale``, ``out_of_order``, ``duplicate``, ``non_finite``,
        ``non_unit``, ``invalid``, ``initialized``, ``reinitialized``, ``reinit_refused``), IMU samples (``imu``,
        ``imu_non_finite``, ``imu_invalid``, ``imu_out_of_order``, ``imu_stale``) and process-model switches
        (``switch_to_imu``, ``switch_to_mocap_only``).
    """

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config or EstimatorConfig()
        cfg = self.config
        ekf_steps.load()  # compiled here, not in the first step of a control loop
        self.counters: Counter[str] = Counter()
        self._gate = float(chi2.ppf(cfg.gate_probability, 3))
        self._r_diag = np.array([cfg.mocap_pos_std_m ** 2] * 3 + [cfg.mocap_att_std_rad ** 2] * 3)
        self._imu_q_rate = np.concatenate([np.zeros(3), np.full(3, cfg.accel_noise_m_s2_rt_hz ** 2),
                                           np.full(3, cfg.gyro_noise_rad_s_rt_hz ** 2),
                                           np.full(3, cfg.gyro_bias_walk_rad_s2_rt_hz ** 2),
                                           np.full(3, cfg.accel_bias_walk_m_s3_rt_hz ** 2)])
        self._bias_prior_cov = np.diag([cfg.gyro_bias_std_rad_s ** 2] * 3 + [cfg.accel_bias_std_m_s2 ** 2] * 3)
        self._motion_prior_cov = np.diag([cfg.init_rate_std_rad_s ** 2] * 3 + [cfg.init_accel_std_m_s2 ** 2] * 3)
        self._events: list[_Event] = []
        self._times: list[float] = []
        self._imu_t_s = -math.inf  # newest IMU sample (also before initialization)
        self._imu_u: Array | None = None
        self._last_capture_s = -math.inf  # newest fused capture time
        self._last_fused_pos = np.full(3, math.nan)  # the position mocap reported then
        self._last_arrival_s = -math.inf  # when the newest fused sample arrived
        self._fused_since_init = 0
        self._gated: list[tuple[float, Array]] = []  # the current streak of gated samples (capture time, position)
        self._refused_streak = False  # the streak was refused a re-initialization (mocap is wrong)
        self._reported_mode = "none"

    # ------------------------------------------------------------------------------------------------------------
    # Inputs

    def on_imu(self, t_s: float, accel_frd_m_s2: ArrayLike, gyro_frd_rad_s: ArrayLike) -> bool:
        """Feed one ``HIGHRES_IMU`` sample.

        Parameters
        ----------
        t_s : float
            Arrival time, s (``imu_latency_s`` is subtracted).
        accel_frd_m_s2 : array_like, shape (3,)
            Specific force, FRD, m/s^2.
        gyro_frd_rad_s : array_like, shape (3,)
            Body rates, FRD, rad/s.

        Returns
        -------
        bool
            Whether the sample was used (rejections are counted in :attr:`counters`, never raised).
        """
        try:
            t = float(t_s) - self.config.imu_latency_s
            accel = np.asarray(accel_frd_m_s2, dtype=float).reshape(3)
            gyro = np.asarray(gyro_frd_rad_s, dtype=float).reshape(3)
        except (TypeError, ValueError):
            self.counters["imu_invalid"] += 1
            return False
        if not (math.isfinite(t) and np.isfinite(accel).all() and np.isfinite(gyro).all()):
            self.counters["imu_non_finite"] += 1
            return False
        if t <= self._imu_t_s:
            self.counters["imu_out_of_order"] += 1
            return False
        # FRD -> FLU: flu_to_frd is its own inverse (a sign flip of y and z).
        u = np.concatenate([frames.flu_to_frd(accel), frames.flu_to_frd(gyro)])
        self._imu_t_s, self._imu_u = t, u
        self.counters["imu"] += 1
        if not self._events:
            return True
        i = bisect.bisect_right(self._times, t)
        if i == 0:
            self.counters["imu_stale"] += 1
            return False
        # The mocap samples fused since the previous IMU sample were predicted with its input held; now that the
        # input at ``t`` is known, they are predicted again on the piecewise-linear input.
        j = i
        while j > 1 and self._events[j - 1].kind == "mocap":
            j -= 1
        # The event's node is computed by the re-application, which starts at or before it.
        self._insert(i, _Event(t, "imu", self._events[i - 1].node, u=u), reapply_from=j)
        return True

    def on_mocap(self, t_capture_s: float, pos_enu_m: ArrayLike, q_enu_flu_wxyz: ArrayLike,
                 t_arrival_s: float | None = None) -> MocapVerdict:
        """Fuse one mocap sample at its capture time.

        Parameters
        ----------
        t_capture_s : float
            Capture time on the caller's clock, s.
        pos_enu_m : array_like, shape (3,)
            Position, ENU, m.
        q_enu_flu_wxyz : array_like, shape (4,)
            Attitude FLU -> ENU (normalized here if within ``quat_norm_tolerance`` of unit length).
        t_arrival_s : float, optional
            When it arrived, same clock (default: its capture time, i.e. no delivery latency).

        Returns
        -------
        MocapVerdict
            Accepted (``verdict.accepted``) or why not; also counted in :attr:`counters`.
        """
        verdict = self._on_mocap(t_capture_s, pos_enu_m, q_enu_flu_wxyz)
        self.counters[verdict.value] += 1
        if verdict.accepted:
            arrival = t_capture_s if t_arrival_s is None or not math.isfinite(t_arrival_s) else t_arrival_s
            self._last_arrival_s = max(self._last_arrival_s, float(arrival))
        self._report_mode()
        return verdict

    def _on_mocap(self, t_capture_s: float, pos_enu_m: ArrayLike, q_enu_flu_wxyz: ArrayLike) -> MocapVerdict:
        try:
            t = float(t_capture_s)
            pos = np.asarray(pos_enu_m, dtype=float).reshape(3)
            q = np.asarray(q_enu_flu_wxyz, dtype=float).reshape(4)
        except (TypeError, ValueError):
            return MocapVerdict.INVALID
        if not (math.isfinite(t) and np.isfinite(pos).all() and np.isfinite(q).all()):
            return MocapVerdict.NON_FINITE
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > self.config.quat_norm_tolerance:
            return MocapVerdict.NON_UNIT
        q = q / norm
        if not self._events:
            self._initialize(t, pos, q, np.zeros(3), self.config.init_vel_std_m_s)
            log.info("estimator initialized from mocap at %.3f (mode %s)", t, self._events[0].node.mode)
            return MocapVerdict.INITIALIZED
        i = bisect.bisect_right(self._times, t)
        if i == 0:
            return MocapVerdict.STALE
        before = self._events[i - 1]
        if before.t_s == t and before.kind != "imu":
            return MocapVerdict.DUPLICATE
        predicted = self._predict(before.node, t, self._next_imu(i))
        corrected, residual, gate_passes = self._update(predicted, pos, q)
        if not gate_passes:
            return self._on_gated(t, pos, q, residual)
        self._gated.clear()
        self._refused_streak = False
        if t < self._last_capture_s:
            self.counters["out_of_order"] += 1
        self._insert(i, _Event(t, "mocap", corrected, pos=pos, q=q))
        if t >= self._last_capture_s:
            self._last_capture_s, self._last_fused_pos = t, pos
        self._fused_since_init += 1
        return MocapVerdict.ACCEPTED

    # ------------------------------------------------------------------------------------------------------------
    # Output

    def estimate(self, t_s: float) -> Estimate:
        """The state predicted to ``t_s`` (the filter is not changed); never raises.

        Parameters
        ----------
        t_s : float
            Time to predict to, s; predictions stop ``max_prediction_s`` after the newest filter time, and a time
            before it (or a non-finite one) gets the newest filter state.

        Returns
        -------
        Estimate
        """
        try:
            return self._estimate(float(t_s))
        except Exception:  # the control loop must always get an answer
            log.exception("estimator failed to predict to %r; reporting the last state as lost", t_s)
            return self._lost_estimate(t_s)

    def _estimate(self, t_s: float) -> Estimate:
        if not self._events:
            return self._lost_estimate(t_s, health="initializing", mode="none")
        node = self._events[-1].node
        t = t_s if math.isfinite(t_s) else node.t_s
        dt = min(max(t - node.t_s, 0.0), self.config.max_prediction_s)
        if dt > 0.0:
            node = self._predict(node, node.t_s + dt, None, covariance=dt > _COVARIANCE_FREE_PREDICTION_S)
        if node.mode == MODE_IMU:
            omega = node.u[3:6] - node.x[10:13]
        else:
            omega = node.x[10:13]
        std = np.sqrt(np.maximum(np.diag(node.cov), 0.0))
        age = t - self._last_capture_s
        state = np.concatenate([node.x[0:10], omega])
        if state[6] < 0.0:
            state[6:10] *= -1.0  # the representative with w >= 0, as frames.quat_normalize gives
        return Estimate(t, state, std[_P], std[_V], std[_TH], self._health(t, age), age, node.mode)

    def _health(self, t_s: float, mocap_age_s: float) -> str:
        since_arrival = t_s - self._last_arrival_s
        if since_arrival > self.config.lost_after_s:
            return "lost"
        if since_arrival > self.config.dropout_after_s:
            return "dropout"
        if self._fused_since_init < self.config.init_samples:
            return "initializing"
        if mocap_age_s > self.config.dropout_after_s:
            return "late"
        return "ok"

    def _lost_estimate(self, t_s: Any, health: str = "lost", mode: str | None = None) -> Estimate:
        state = np.zeros(13)
        state[6] = 1.0
        if self._events:
            node = self._events[-1].node
            state[0:10] = node.x[0:10]
            mode = mode or node.mode
        inf3 = np.full(3, math.inf)
        try:
            t = float(t_s)
        except (TypeError, ValueError):
            t = math.nan
        return Estimate(t, state, inf3, inf3.copy(), inf3.copy(), health, t - self._last_capture_s, mode or "none")

    # ------------------------------------------------------------------------------------------------------------
    # History

    def _insert(self, i: int, event: _Event, *, reapply_from: int | None = None) -> None:
        """Insert ``event`` at index ``i`` and re-apply every event from index ``reapply_from`` (default: the ones
        after it, ``event``'s node being already computed) to the newest, then trim the history."""
        self._events.insert(i, event)
        self._times.insert(i, event.t_s)
        for k in range(i + 1 if reapply_from is None else max(reapply_from, 1), len(self._events)):
            ev = self._events[k]
            prev = self._events[k - 1].node
            if ev.kind == "imu":
                ev.node = self._imu_node(prev, ev.t_s, ev.u)
            else:
                predicted = self._predict(prev, ev.t_s, self._next_imu(k + 1))
                ev.node = self._update(predicted, ev.pos, ev.q)[0]
        cut = min(bisect.bisect_left(self._times, self._times[-1] - self.config.history_s), len(self._times) - 1)
        if cut > 0:
            del self._events[:cut]
            del self._times[:cut]
        self._report_mode()

    def _next_imu(self, i: int) -> _Event | None:
        for k in range(i, len(self._events)):
            if self._events[k].kind == "imu":
                return self._events[k]
        return None

    def _report_mode(self) -> None:
        mode = self._events[-1].node.mode if self._events else "none"
        if mode != self._reported_mode:
            if self._reported_mode != "none":
                self.counters[f"switch_to_{mode}"] += 1
                if mode == MODE_MOCAP_ONLY:
                    log.warning("no HIGHRES_IMU for %.2f s: switching to the mocap-only process model",
                                self.config.imu_timeout_s)
                else:
                    log.info("HIGHRES_IMU samples again: switching to the IMU-driven process model")
            self._reported_mode = mode

    # ------------------------------------------------------------------------------------------------------------
    # Initialization and gating

    def _initialize(self, t_s: float, pos: Array, q: Array, vel: Array, vel_std_m_s: float) -> None:
        cfg = self.config
        imu_fresh = self._imu_u is not None and abs(t_s - self._imu_t_s) <= cfg.imu_timeout_s
        x = np.concatenate([pos, vel, q, np.zeros(6)])
        cov = np.zeros((_N, _N))
        cov[_P, _P] = _I3 * cfg.mocap_pos_std_m ** 2
        cov[_V, _V] = _I3 * vel_std_m_s ** 2
        cov[_TH, _TH] = _I3 * max(cfg.mocap_att_std_rad, cfg.init_att_std_rad) ** 2
        cov[9:15, 9:15] = self._bias_prior_cov if imu_fresh else self._motion_prior_cov
        node = _Node(t_s, x, cov, MODE_IMU if imu_fresh else MODE_MOCAP_ONLY, self._imu_u if imu_fresh else None,
                     self._imu_t_s, None, None)
        self._events = [_Event(t_s, "init", node)]
        self._times = [t_s]
        self._last_capture_s, self._last_fused_pos = t_s, pos
        self._fused_since_init = 1
        self._gated.clear()
        self._refused_streak = False
        self._reported_mode = node.mode

    def _on_gated(self, t_s: float, pos: Array, q: Array, residual: Array) -> MocapVerdict:
        self._gated.append((t_s, pos))
        first = min(t for t, _ in self._gated)
        log.debug("mocap sample at %.3f gated (innovation %.3f m, %.3f rad)", t_s,
                  float(np.linalg.norm(residual[0:3])), float(np.linalg.norm(residual[3:6])))
        if t_s - first < self.config.reinit_after_s or len(self._gated) < 2 or self._refused_streak:
            return MocapVerdict.GATED
        cfg = self.config
        imu_driven = self._events[-1].node.mode == MODE_IMU and self._imu_u is not None \
            and abs(t_s - self._imu_t_s) <= cfg.imu_timeout_s
        first_pos = next(p for t, p in self._gated if t == first)
        mocap_jump_m = float(np.linalg.norm(first_pos - self._last_fused_pos))
        if imu_driven and first - self._last_capture_s <= cfg.dropout_after_s and mocap_jump_m >= cfg.wrong_pose_jump_m:
            self._refused_streak = True
            self.counters["reinit_refused"] += 1
            log.error("every mocap sample gated for %.2f s, and mocap itself jumped %.3f m from its last fused sample "
                      "%.3f s before (last innovation %.3f m, %.3f rad): mocap is wrong (a mislabelled or swapped "
                      "rigid body?); NOT re-initializing, the estimate ages until the true pose is back", t_s - first,
                      mocap_jump_m, first - self._last_capture_s, float(np.linalg.norm(residual[0:3])),
                      float(np.linalg.norm(residual[3:6])))
            return MocapVerdict.GATED
        (t0, p0), (t1, p1) = sorted(self._gated[-2:], key=lambda s: s[0])
        vel = (p1 - p0) / (t1 - t0) if 0.0 < t1 - t0 <= self.config.dropout_after_s else np.zeros(3)
        log.warning("every mocap sample gated for %.2f s (%d samples, last innovation %.3f m, %.3f rad): the "
                    "estimate disagrees with mocap; RE-INITIALIZING from mocap", t_s - first, len(self._gated),
                    float(np.linalg.norm(residual[0:3])), float(np.linalg.norm(residual[3:6])))
        later_imu = [ev for ev in self._events if ev.kind == "imu" and ev.t_s > t_s]
        self._initialize(t_s, pos, q, vel, self.config.init_vel_std_m_s)
        for ev in later_imu:
            self._insert(len(self._events), _Event(ev.t_s, "imu", self._imu_node(self._events[-1].node, ev.t_s, ev.u),
                                                   u=ev.u))
        return MocapVerdict.REINITIALIZED

    # ------------------------------------------------------------------------------------------------------------
    # Process models and the measurement update

    def _predict(self, node: _Node, t_s: float, next_imu: _Event | None, *, covariance: bool = True) -> _Node:
        """Predict ``node`` to ``t_s``; ``next_imu`` (the first IMU sample after ``t_s``, if known) interpolates.
        Without ``covariance`` only the nominal state moves (the covariance is kept as it is)."""
        if node.mode == MODE_IMU and t_s - node.t_imu_s > self.config.imu_timeout_s:
            node = self._to_mocap_only(node)
        if node.mode == MODE_MOCAP_ONLY:
            return self._mocap_only_step(node, t_s, covariance=covariance)
        u_end = node.u
        if next_imu is not None and next_imu.t_s > node.t_s:
            w = (t_s - node.t_s) / (next_imu.t_s - node.t_s)
            u_end = node.u + w * (next_imu.u - node.u)
        return self._imu_step(node, t_s, u_end, covariance=covariance)

    def _imu_node(self, prev: _Node, t_s: float, u: Array) -> _Node:
        """The node after the IMU sample ``u`` at ``t_s``."""
        if prev.mode == MODE_MOCAP_ONLY:
            node = self._to_imu(self._mocap_only_step(prev, t_s), u)
        else:
            node = self._imu_step(prev, t_s, u)
        node.t_imu_s = t_s
        return node

    def _imu_step(self, node: _Node, t_s: float, u_end: Array, *, covariance: bool = True) -> _Node:
        """The IMU model over ``[node.t_s, t_s]`` (input: the average of ``node.u`` and ``u_end``), in generated C
        (:func:`flightstack.estimation.ekf_steps.imu_step`); without ``covariance`` the covariance is kept."""
        dt = t_s - node.t_s
        if dt <= 0.0:
            return node.replace(u=u_end)
        x_new, cov = imu_step(node.x, node.cov, node.u, u_end, dt, self._imu_q_rate)
        return node.replace(t_s=t_s, x=x_new, cov=cov if covariance else node.cov, u=u_end)

    def _mocap_only_step(self, node: _Node, t_s: float, *, covariance: bool = True) -> _Node:
        dt = t_s - node.t_s
        if dt <= 0.0:
            return node
        cfg = self.config
        x = node.x
        decay_a = math.exp(-dt / cfg.accel_time_constant_s)
        decay_w = math.exp(-dt / cfg.rate_time_constant_s)
        int_a = cfg.accel_time_constant_s * (1.0 - decay_a)  # integral of the decaying acceleration over dt
        int2_a = cfg.accel_time_constant_s * (dt - int_a)  # its double integral
        int_w = cfg.rate_time_constant_s * (1.0 - decay_w)
        dq = frames.quat_from_rotvec(x[10:13] * int_w)
        x_new = x.copy()
        x_new[0:3] = x[0:3] + x[3:6] * dt + x[13:16] * int2_a
        x_new[3:6] = x[3:6] + x[13:16] * int_a
        x_new[6:10] = _unit(frames.quat_multiply(x[6:10], dq))
        x_new[10:13] = x[10:13] * decay_w
        x_new[13:16] = x[13:16] * decay_a
        if not covariance:
            return node.replace(t_s=t_s, x=x_new)
        fmat = np.eye(_N)
        fmat[_P, _V] = _I3 * dt
        fmat[_P, _AUX2] = _I3 * int2_a
        fmat[_V, _AUX2] = _I3 * int_a
        fmat[_AUX2, _AUX2] = _I3 * decay_a
        fmat[_TH, _TH] = frames.quat_to_rotmat(dq).T
        fmat[_TH, _AUX1] = _I3 * int_w
        fmat[_AUX1, _AUX1] = _I3 * decay_w
        qmat = np.zeros((_N, _N))
        qmat[np.ix_(_TRANSLATION_CHAIN, _TRANSLATION_CHAIN)] = Q_continuous_white_noise(
            3, dt, cfg.jerk_m_s3_rt_hz ** 2, block_size=3, order_by_dim=False)
        qmat[np.ix_(_ROTATION_CHAIN, _ROTATION_CHAIN)] = Q_continuous_white_noise(
            2, dt, cfg.angular_accel_rad_s2_rt_hz ** 2, block_size=3, order_by_dim=False)
        _, cov = kf_predict(np.zeros(_N), node.cov, fmat, qmat)
        return node.replace(t_s=t_s, x=x_new, cov=cov)

    def _to_mocap_only(self, node: _Node) -> _Node:
        """Switch an IMU-mode node to the mocap-only model: rates and acceleration from the held IMU input."""
        x = node.x.copy()
        rot = frames.quat_to_rotmat(x[6:10])
        x[10:13] = node.u[3:6] - node.x[10:13]
        x[13:16] = rot @ (node.u[0:3] - node.x[13:16]) - np.array([0.0, 0.0, GRAVITY_M_S2])
        cov = node.cov.copy()
        bias_cov = cov[9:15, 9:15].copy()
        cov[9:15, :] = 0.0
        cov[:, 9:15] = 0.0
        cov[9:15, 9:15] = self._motion_prior_cov
        return node.replace(x=x, cov=cov, mode=MODE_MOCAP_ONLY, u=None, bias=node.x[10:16].copy(),
                            bias_cov=bias_cov)

    def _to_imu(self, node: _Node, u: Array) -> _Node:
        """Switch a mocap-only node to the IMU model, restoring the biases last estimated (or their prior)."""
        x = node.x.copy()
        cov = node.cov.copy()
        cov[9:15, :] = 0.0
        cov[:, 9:15] = 0.0
        if node.bias is None:
            x[10:16] = 0.0
            cov[9:15, 9:15] = self._bias_prior_cov
        else:
            x[10:16] = node.bias
            cov[9:15, 9:15] = node.bias_cov
        return node.replace(x=x, cov=cov, mode=MODE_IMU, u=u, bias=None, bias_cov=None)

    def _update(self, node: _Node, pos: Array, q: Array) -> tuple[_Node, Array, bool]:
        """The mocap update of ``node`` (generated C, :func:`flightstack.estimation.ekf_steps.mocap_update`): the
        corrected node, the innovation (6,) and whether it passes the chi-square gate on position and attitude."""
        x, cov, residual, d2_pos, d2_att = mocap_update(node.x, node.cov, pos, q, self._r_diag)
        cfg = self.config
        pos_passes = d2_pos <= self._gate or float(np.linalg.norm(residual[0:3])) <= cfg.gate_floor_m
        att_passes = d2_att <= self._gate or float(np.linalg.norm(residual[3:6])) <= cfg.gate_floor_rad
        return node.replace(x=x, cov=cov), residual, pos_passes and att_passes
