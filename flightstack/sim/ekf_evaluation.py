"""The estimator's velocity claim, measured: :func:`evaluate_velocity_rmse` flies a synthetic lab (mocap with
jittered capture times and delivery latency, a noisy biased IMU; :class:`LabSensorModel`) through
:class:`flightstack.estimation.ekf.Estimator` and scores its velocity against the truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack import frames
from flightstack.emulator.telemetry import ImuNoise, specific_force_frd
from flightstack.estimation.config import EstimatorConfig
from flightstack.estimation.ekf import Estimator
from flightstack.model.flatness import flat_attitude

__all__ = ["LabSensorModel", "VelocityEvaluation", "evaluate_velocity_rmse", "truth_trajectory"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LabSensorModel:
    """Sensors of the synthetic lab that :func:`evaluate_velocity_rmse` flies through.

    Mocap (Vicon/OptiTrack class): frames nominally every ``1 / mocap_rate_hz``, each true capture instant jittered
    uniformly by up to ``capture_jitter_s`` either side; the reported capture stamp differs from the true instant by
    Gaussian ``stamp_std_s`` (clock synchronization); Gaussian position noise ``pos_std_m`` per axis; attitude
    noise a Gaussian small rotation of ``att_std_rad`` per axis; delivery ``latency_s`` plus uniform
    ``[0, latency_jitter_s]`` after the true capture, in capture order; each frame lost with probability
    ``drop_probability``.

    IMU (``HIGHRES_IMU``-like): samples at ``imu_rate_hz`` of the true specific force (FRD) and body rates (FRD) with
    the white noise of ``imu_noise`` (default :class:`flightstack.emulator.telemetry.ImuNoise`) plus constant
    biases, stamped with their arrival time ``imu_latency_s`` after the sample.
    """

    mocap_rate_hz: float = 100.0
    pos_std_m: float = 0.0005
    att_std_rad: float = 0.002
    capture_jitter_s: float = 0.0005
    stamp_std_s: float = 0.0002
    latency_s: float = 0.005
    latency_jitter_s: float = 0.005
    drop_probability: float = 0.01
    imu_rate_hz: float = 200.0
    imu_latency_s: float = 0.001
    imu_noise: ImuNoise | None = None
    accel_bias_frd_m_s2: tuple[float, float, float] = (0.04, -0.03, 0.05)
    gyro_bias_frd_rad_s: tuple[float, float, float] = (0.003, -0.002, 0.004)


@dataclass(frozen=True)
class VelocityEvaluation:
    """Errors at the control ticks of :func:`evaluate_velocity_rmse` (ticks after the warm-up).

    Attributes
    ----------
    ekf_vel_rmse_m_s : float
        RMSE of the estimator's velocity (3-D norm of the error).
    diff_vel_rmse_m_s : float
        RMSE of the finite difference of the last two mocap positions received (capture stamps).
    ekf_pos_rmse_m : float
        RMSE of the estimator's position.
    ekf_att_rms_rad : float
        RMS attitude error angle.
    ekf_rate_rmse_rad_s : float
        RMSE of the estimator's body rates.
    ticks : int
        Control ticks compared.
    counters : dict
        The estimator's counters at the end.
    """

    ekf_vel_rmse_m_s: float
    diff_vel_rmse_m_s: float
    ekf_pos_rmse_m: float
    ekf_att_rms_rad: float
    ekf_rate_rmse_rad_s: float
    ticks: int
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def ratio(self) -> float:
        """How many times smaller the estimator's velocity RMSE is than the differentiated mocap's."""
        return self.diff_vel_rmse_m_s / self.ekf_vel_rmse_m_s


def truth_trajectory(t_s: ArrayLike) -> tuple[Array, Array, Array, Array, Array]:
    """The evaluation's flight: a smooth 3-D Lissajous figure with a slowly swinging heading.

    Accelerations are about 2 m/s^2 (RMS 1.9, peak 2.7) and speeds up to 2.1 m/s; the attitude is the one that
    produces the acceleration with that heading (:func:`flightstack.model.flatness.flat_attitude`), the body rates
    its derivative.

    Parameters
    ----------
    t_s : array_like, shape (K,)
        Times, s.

    Returns
    -------
    pos_enu_m, vel_enu_m_s, acc_enu_m_s2 : ndarray, shape (K, 3)
    q_enu_flu_wxyz : ndarray, shape (K, 4)
    omega_flu_rad_s : ndarray, shape (K, 3)
    """
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    amp = np.array([1.4, 0.8, 0.3])
    w = np.array([1.2, 1.5, 1.0])
    phase = np.array([0.0, 0.7, 1.3])
    centre = np.array([0.0, 0.0, 1.5])
    arg = w * t[:, None] + phase
    pos = centre + amp * np.sin(arg)
    vel = amp * w * np.cos(arg)
    acc = -amp * w * w * np.sin(arg)

    def attitude(tt: Array) -> Array:
        a = -amp * w * w * np.sin(w * tt[:, None] + phase)
        half_yaw = 0.5 * 0.4 * np.sin(0.5 * tt)
        q, _ = flat_attitude(np, a[:, 0], a[:, 1], a[:, 2], np.cos(half_yaw), np.sin(half_yaw), 1.0)
        return np.stack(q, axis=1)

    q = attitude(t)
    h = 1e-5
    qdot = (attitude(t + h) - attitude(t - h)) / (2.0 * h)
    omega = 2.0 * frames.quat_multiply(frames.quat_conjugate(q), qdot)[:, 1:]
    return pos, vel, acc, q, omega


def evaluate_velocity_rmse(*, duration_s: float = 15.0, seed: int = 0, use_imu: bool = True,
                           sensors: LabSensorModel | None = None, config: EstimatorConfig | None = None,
                           control_rate_hz: float = 100.0, warmup_s: float = 1.0) -> VelocityEvaluation:
    """Fly :func:`truth_trajectory` through the lab sensors and compare velocity estimates at every control tick.

    At each tick ``t`` every sample that has arrived by ``t`` has been fed to an :class:`Estimator` (in arrival
    order), and ``estimate(t)`` is compared with the truth at ``t``; the baseline is the finite difference of the
    last two mocap positions received by ``t``, over their capture stamps.

    Parameters
    ----------
    duration_s : float
        Flight length, s.
    seed : int
        Seed of every random draw (deterministic).
    use_imu : bool
        Feed the IMU samples (``False``: the estimator runs its mocap-only model).
    sensors : LabSensorModel, optional
        Sensor model; default :class:`LabSensorModel`.
    config : EstimatorConfig, optional
        Estimator settings; default :class:`EstimatorConfig`.
    control_rate_hz : float
        Control ticks per second.
    warmup_s : float
        Ticks before this time are not scored.

    Returns
    -------
    VelocityEvaluation
    """
    lab = sensors or LabSensorModel()
    imu_noise = lab.imu_noise or ImuNoise()
    rng = np.random.default_rng(seed)
    events: list[tuple[float, int, tuple[Any, ...]]] = []  # (arrival time, order, payload)

    if use_imu:
        t_imu = np.arange(0.0, duration_s, 1.0 / lab.imu_rate_hz)
        _, _, acc, q, omega = truth_trajectory(t_imu)
        accel_bias = np.asarray(lab.accel_bias_frd_m_s2, dtype=float)
        gyro_bias = np.asarray(lab.gyro_bias_frd_rad_s, dtype=float)
        state = np.zeros(13)
        for k, t in enumerate(t_imu):
            state[6:10] = q[k]
            accel = specific_force_frd(state, acc[k]) + accel_bias + rng.normal(0.0, imu_noise.accel_m_s2, 3)
            gyro = frames.flu_to_frd(omega[k]) + gyro_bias + rng.normal(0.0, imu_noise.gyro_rad_s, 3)
            events.append((t + lab.imu_latency_s, 0, ("imu", accel, gyro)))

    n_frames = int(duration_s * lab.mocap_rate_hz)
    t_true = np.arange(n_frames) / lab.mocap_rate_hz + rng.uniform(-lab.capture_jitter_s, lab.capture_jitter_s,
                                                                   n_frames)
    pos, _, _, q, _ = truth_trajectory(t_true)
    stamps = t_true + rng.normal(0.0, lab.stamp_std_s, n_frames)
    arrivals = t_true + lab.latency_s + rng.uniform(0.0, lab.latency_jitter_s, n_frames)
    arrivals = np.maximum.accumulate(arrivals)
    kept = rng.random(n_frames) >= lab.drop_probability
    for k in np.flatnonzero(kept):
        noisy_pos = pos[k] + rng.normal(0.0, lab.pos_std_m, 3)
        noisy_q = frames.quat_multiply(q[k], frames.quat_from_rotvec(rng.normal(0.0, lab.att_std_rad, 3)))
        events.append((arrivals[k], 1, ("mocap", stamps[k], noisy_pos, noisy_q)))
    events.sort(key=lambda e: (e[0], e[1]))

    ticks = np.arange(0.0, duration_s, 1.0 / control_rate_hz) + 0.5 / control_rate_hz
    tick_pos, tick_vel, _, tick_q, tick_omega = truth_trajectory(ticks)
    est = Estimator(config)
    received: list[tuple[float, Array]] = []
    j = 0
    errors = []
    for k, t in enumerate(ticks):
        while j < len(events) and events[j][0] <= t:
            arrival, _, payload = events[j]
            if payload[0] == "imu":
                est.on_imu(arrival, payload[1], payload[2])
            else:
                est.on_mocap(payload[1], payload[2], payload[3])
                received.append((payload[1], payload[2]))
            j += 1
        if t < warmup_s or len(received) < 2:
            continue
        e = est.estimate(t)
        (s0, p0), (s1, p1) = received[-2], received[-1]
        diff_vel = (p1 - p0) / (s1 - s0)
        att_err = frames.quat_to_rotvec(frames.quat_multiply(frames.quat_conjugate(tick_q[k]), e.state[6:10]))
        errors.append([np.sum((e.state[3:6] - tick_vel[k]) ** 2), np.sum((diff_vel - tick_vel[k]) ** 2),
                       np.sum((e.state[0:3] - tick_pos[k]) ** 2), np.sum(att_err ** 2),
                       np.sum((e.state[10:13] - tick_omega[k]) ** 2)])
    rms = np.sqrt(np.mean(np.asarray(errors), axis=0))
    return VelocityEvaluation(float(rms[0]), float(rms[1]), float(rms[2]), float(rms[3]), float(rms[4]),
                              len(errors), dict(est.counters))
