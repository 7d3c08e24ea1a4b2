"""The settings of the onboard state estimator (:class:`~flightstack.estimation.ekf.Estimator`): noise
densities, the mocap gate, the dropout and loss times, the start-up; validated when built."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from flightstack.config import ConfigError

__all__ = ["EstimatorConfig"]


@dataclass(frozen=True)
class EstimatorConfig:
    """Estimator settings (validated; :class:`~flightstack.config.ConfigError` on bad values).

    Attributes
    ----------
    history_s : float
        Length of the event history a late mocap sample can be fused into, s.
    dropout_after_s, lost_after_s : float
        Time without a fused mocap sample arriving past which the health is ``"dropout"`` / ``"lost"``, s; a fused
        capture older than ``dropout_after_s`` when it arrives makes it ``"late"``.
    imu_timeout_s : float
        No IMU sample for this long switches to the mocap-only process model, s.
    imu_latency_s : float
        Arrival-to-sample delay subtracted from the IMU time stamps, s.
    mocap_pos_std_m, mocap_att_std_rad : float
        Measurement noise (1-sigma per axis) of mocap position (m) and attitude (rad).
    gate_probability : float
        Chi-square gate probability of each 3-DOF innovation, in (0, 1).
    gate_floor_m, gate_floor_rad : float
        Position (m) and attitude (rad) innovations no larger than these pass the gate whatever its chi-square
        value: a mocap error that small cannot be told from the filter's own model error (a 50 Hz IMU sample spreads
        a touchdown's velocity change over its neighbours, leaving centimetres the covariance does not admit), and
        gating it would leave the filter disagreeing with mocap until it re-initializes.
    reinit_after_s : float
        Re-initialize from mocap when every sample is gated for this long, s (refused when the jump follows fused
        samples and the IMU did not feel it: see the module notes).
    wrong_pose_jump_m : float
        Smallest jump of mocap's own position, from the last fused sample to the first gated one, that makes mocap
        wrong, m: a mislabelled body is another vehicle, at least a safety distance away; a gated track that runs on
        from the last fused sample is the filter's own drift (a touchdown, a hard manoeuvre) and re-initializes.
    init_samples : int
        Fused samples after a (re-)initialization before the health is ``"ok"``.
    max_prediction_s : float
        :meth:`Estimator.estimate` predicts at most this far beyond the newest filter time, s.
    quat_norm_tolerance : float
        Mocap quaternions whose norm differs from 1 by more are rejected (``non_unit``).
    init_vel_std_m_s, init_att_std_rad : float
        Initial 1-sigma of velocity and attitude.
    accel_noise_m_s2_rt_hz, gyro_noise_rad_s_rt_hz : float
        IMU white-noise densities (per-sample std times ``sqrt(1 / rate)``).
    accel_bias_walk_m_s3_rt_hz, gyro_bias_walk_rad_s2_rt_hz : float
        Bias random-walk densities.
    accel_bias_std_m_s2, gyro_bias_std_rad_s : float
        Initial 1-sigma of the biases.
    jerk_m_s3_rt_hz, angular_accel_rad_s2_rt_hz : float
        Mocap-only model: densities of the white jerk and the white angular acceleration.
    accel_time_constant_s, rate_time_constant_s : float
        Mocap-only model: decay time constants of the acceleration and the body rates, s.
    init_accel_std_m_s2, init_rate_std_rad_s : float
        Mocap-only model: initial 1-sigma of the acceleration and the body rates.
    """

    history_s: float = 0.5
    dropout_after_s: float = 0.1
    lost_after_s: float = 0.5
    imu_timeout_s: float = 0.1
    imu_latency_s: float = 0.001
    mocap_pos_std_m: float = 0.002
    mocap_att_std_rad: float = 0.006
    gate_probability: float = 0.999999
    gate_floor_m: float = 0.05
    gate_floor_rad: float = 0.05
    reinit_after_s: float = 0.3
    wrong_pose_jump_m: float = 0.3
    init_samples: int = 5
    max_prediction_s: float = 1.0
    quat_norm_tolerance: float = 0.01
    init_vel_std_m_s: float = 1.0
    init_att_std_rad: float = 0.05
    accel_noise_m_s2_rt_hz: float = 0.005
    gyro_noise_rad_s_rt_hz: float = 0.0005
    accel_bias_walk_m_s3_rt_hz: float = 0.002
    gyro_bias_walk_rad_s2_rt_hz: float = 0.0002
    accel_bias_std_m_s2: float = 0.3
    gyro_bias_std_rad_s: float = 0.05
    jerk_m_s3_rt_hz: float = 2.0
    angular_accel_rad_s2_rt_hz: float = 2.0
    accel_time_constant_s: float = 0.5
    rate_time_constant_s: float = 1.0
    init_accel_std_m_s2: float = 3.0
    init_rate_std_rad_s: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "init_samples":
                if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                    raise ConfigError("must be an integer >= 1", key_path=f"estimator.{f.name}", value=value)
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError("must be a finite number", key_path=f"estimator.{f.name}", value=value)
            if value < 0.0 or (value == 0.0 and f.name not in ("imu_latency_s",)):
                raise ConfigError("out of range", key_path=f"estimator.{f.name}", value=value,
                                  allowed="> 0 (imu_latency_s >= 0)")
        if not self.gate_probability < 1.0:
            raise ConfigError("out of range", key_path="estimator.gate_probability", value=self.gate_probability,
                              allowed="0 < gate_probability < 1")
        if not self.lost_after_s > self.dropout_after_s:
            raise ConfigError("must exceed dropout_after_s", key_path="estimator.lost_after_s",
                              value=self.lost_after_s, allowed=f"> {self.dropout_after_s}")
