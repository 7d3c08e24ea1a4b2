"""The onboard estimator: the velocity claim, gating, dropouts, latency and out-of-order samples, bad inputs."""

from __future__ import annotations

import logging
import math
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from flightstack import frames
from flightstack.config import ConfigError
from flightstack.emulator.telemetry import specific_force_frd
from flightstack.estimation.config import EstimatorConfig
from flightstack.estimation.ekf import MODE_IMU, MODE_MOCAP_ONLY, Estimator, MocapVerdict
from flightstack.model.quadrotor import hover_state
from flightstack.sim.ekf_evaluation import evaluate_velocity_rmse, truth_trajectory

#: Unix-time origin of the synthetic scenarios (the estimator runs on time.time() seconds).
T0 = 1.7e9


def hover_events(t_start: float, t_end: float, pos: np.ndarray, yaw_rad: float = 0.3, *, imu: bool = True,
                 mocap: bool = True, latency_s: float = 0.012, seed: int = 0) -> list[tuple[float, str, tuple]]:
    """IMU (200 Hz) and mocap (100 Hz, ``latency_s`` late) samples of a vehicle hovering at ``pos``, by arrival."""
    rng = np.random.default_rng(seed)
    state = hover_state(pos, yaw_rad)
    events = []
    if imu:
        force = specific_force_frd(state, np.zeros(3))
        for t in np.arange(t_start, t_end, 0.005):
            events.append((t + 0.001, "imu", (t + 0.001, force + rng.normal(0, 0.05, 3), rng.normal(0, 0.005, 3))))
    if mocap:
        for t in np.arange(t_start, t_end, 0.01):
            events.append((t + latency_s, "mocap", (t, pos + rng.normal(0, 5e-4, 3), state[6:10])))
    return sorted(events, key=lambda e: e[0])


def feed(est: Estimator, events: list[tuple[float, str, tuple]]) -> list[MocapVerdict]:
    verdicts = []
    for _, kind, args in events:
        if kind == "imu":
            est.on_imu(*args)
        else:
            verdicts.append(est.on_mocap(*args))
    return verdicts


POS = np.array([1.0, -2.0, 1.5])


@pytest.fixture()
def hovering() -> Estimator:
    est = Estimator(EstimatorConfig())
    feed(est, hover_events(T0, T0 + 1.0, POS))
    return est


# --------------------------------------------------------------------------------------------------------------------
# The measured claim


def test_velocity_rmse_is_three_times_smaller_than_differentiated_mocap() -> None:
    result = evaluate_velocity_rmse(duration_s=15.0, seed=0)
    print(f"\nEKF velocity RMSE {result.ekf_vel_rmse_m_s:.4f} m/s, differentiated mocap {result.diff_vel_rmse_m_s:.4f}"
          f" m/s (ratio {result.ratio:.1f}); EKF position RMSE {1000 * result.ekf_pos_rmse_m:.2f} mm, attitude RMS "
          f"{result.ekf_att_rms_rad:.4f} rad, body-rate RMSE {result.ekf_rate_rmse_rad_s:.4f} rad/s; {result.counters}")
    assert result.ticks > 1000
    assert result.ratio >= 3.0
    assert result.ekf_pos_rmse_m < 0.005
    assert result.ekf_att_rms_rad < 0.005
    assert result.ekf_rate_rmse_rad_s < 0.05
    # Every sample of the lab model is plausible: none may be gated or lost to the history.
    assert result.counters.get("gated", 0) == 0 and result.counters.get("stale", 0) == 0
    assert result.counters["accepted"] > 1400


def test_no_imu_mode_still_tracks() -> None:
    result = evaluate_velocity_rmse(duration_s=8.0, seed=1, use_imu=False)
    assert result.ekf_pos_rmse_m < 0.005
    assert result.ekf_att_rms_rad < 0.01
    assert result.ekf_vel_rmse_m_s < result.diff_vel_rmse_m_s
    assert result.counters.get("gated", 0) == 0


def test_truth_trajectory_is_consistent() -> None:
    t = np.linspace(0.0, 10.0, 2001)
    pos, vel, acc, q, omega = truth_trajectory(t)
    np.testing.assert_allclose(np.gradient(pos, t, axis=0)[1:-1], vel[1:-1], atol=1e-3)
    np.testing.assert_allclose(np.gradient(vel, t, axis=0)[1:-1], acc[1:-1], atol=1e-3)
    acc_norm = np.linalg.norm(acc, axis=1)
    assert 1.5 < np.sqrt(np.mean(acc_norm ** 2)) < 2.5 and np.max(acc_norm) < 3.0
    # The thrust axis (body z) is along acceleration + gravity.
    body_z = frames.quat_to_rotmat(q)[:, :, 2]
    thrust = acc + np.array([0.0, 0.0, 9.81])
    np.testing.assert_allclose(body_z, thrust / np.linalg.norm(thrust, axis=1, keepdims=True), atol=1e-9)
    # Body rates integrate to the attitude.
    dq = frames.quat_multiply(frames.quat_conjugate(q[:-1]), q[1:])
    np.testing.assert_allclose(2.0 * dq[:, 1:] / np.diff(t)[:, None], 0.5 * (omega[:-1] + omega[1:]), atol=1e-3)


# --------------------------------------------------------------------------------------------------------------------
# Gating, re-initialization


def test_a_2m_outlier_is_gated(hovering: Estimator) -> None:
    est = hovering
    assert est.estimate(T0 + 1.0).health == "ok"
    before = est.estimate(T0 + 1.0).state
    q = frames.quat_from_euler(0.0, 0.0, 0.3)
    assert est.on_mocap(T0 + 0.995, POS + np.array([2.0, 0.0, 0.0]), q) == MocapVerdict.GATED
    # An attitude outlier alone is gated too.
    assert est.on_mocap(T0 + 0.996, POS, frames.quat_from_euler(0.0, 0.0, 1.3)) == MocapVerdict.GATED
    after = est.estimate(T0 + 1.0)
    assert est.counters["gated"] == 2
    np.testing.assert_allclose(after.state[0:3], before[0:3], atol=1e-6)
    np.testing.assert_allclose(after.state[0:3], POS, atol=0.002)
    feed(est, hover_events(T0 + 1.0, T0 + 1.2, POS, seed=3))
    assert est.estimate(T0 + 1.2).health == "ok"
    assert est.counters["gated"] == 2


def test_a_jump_the_imu_did_not_feel_is_refused_and_the_estimate_ages_until_the_true_pose_is_back(
        hovering: Estimator, caplog: pytest.LogCaptureFixture) -> None:
    """A consistent pose 2 m away right after fused samples, while the IMU says the vehicle hovers (a mislabelled
    rigid body): never fused, no re-initialization, 'lost' after 0.5 s; the true pose is fused again after it."""
    est = hovering
    moved = POS + np.array([2.0, 0.0, 0.0])
    with caplog.at_level(logging.ERROR, logger="flightstack.estimation.ekf"):
        verdicts = feed(est, hover_events(T0 + 1.0, T0 + 1.6, moved, seed=4))
    assert set(verdicts) == {MocapVerdict.GATED}
    assert est.counters["reinit_refused"] == 1 and est.counters["reinitialized"] == 0
    assert any("NOT re-initializing" in r.getMessage() for r in caplog.records)
    e = est.estimate(T0 + 1.6)
    assert e.health == "lost"
    np.testing.assert_allclose(e.state[0:3], POS, atol=0.05)  # on the IMU, where the vehicle really is
    back = feed(est, hover_events(T0 + 1.6, T0 + 1.8, POS, seed=5))
    assert back.count(MocapVerdict.ACCEPTED) >= 15
    assert est.estimate(T0 + 1.8).health == "ok"


def test_an_estimate_the_imu_drags_away_from_a_steady_mocap_track_reinitializes(
        hovering: Estimator, caplog: pytest.LogCaptureFixture) -> None:
    """The IMU claims 20 m/s^2 the vehicle does not have (a tumble, a saturated accelerometer): the estimate leaves
    mocap, which stays where the vehicle is. Mocap did not jump, so however far the estimate went (about 1 m here)
    the filter re-initializes on mocap rather than take mocap for a wrong body."""
    est = hovering
    events = [(t, kind, (args[0], args[1] + np.array([20.0, 0.0, 0.0]), args[2]) if kind == "imu" else args)
              for t, kind, args in hover_events(T0 + 1.0, T0 + 1.5, POS, seed=4)]
    with caplog.at_level(logging.WARNING, logger="flightstack.estimation.ekf"):
        verdicts = feed(est, events)
    first_reinit = verdicts.index(MocapVerdict.REINITIALIZED)
    assert MocapVerdict.GATED in verdicts[:first_reinit]
    assert est.counters["reinit_refused"] == 0
    assert not any("mocap is wrong" in r.getMessage() for r in caplog.records)
    gated_for = [r.getMessage() for r in caplog.records if "RE-INITIALIZING" in r.getMessage()]
    assert gated_for and float(gated_for[0].split("last innovation ")[1].split(" m")[0]) >= 0.3


def test_a_small_persistent_disagreement_is_the_filters_drift_and_reinitializes(hovering: Estimator) -> None:
    """20 cm is no other vehicle (those are a safety distance away): the filter drifted, it re-initializes."""
    est = hovering
    verdicts = feed(est, hover_events(T0 + 1.0, T0 + 1.6, POS + np.array([0.2, 0.0, 0.0]), seed=4))
    assert verdicts[0] == MocapVerdict.GATED and MocapVerdict.REINITIALIZED in verdicts
    assert est.counters["reinit_refused"] == 0
    assert est.estimate(T0 + 1.6).health == "ok"


def test_a_disagreement_of_centimetres_is_fused_not_gated(hovering: Estimator) -> None:
    """3 cm is far outside the chi-square gate of a filter this sure of itself, but within the gate's floor: the
    filter's own error, not an outlier. Every sample is fused and the estimate follows mocap, no re-initialization."""
    est = hovering
    shifted = POS + np.array([0.0, 0.03, -0.01])
    verdicts = feed(est, hover_events(T0 + 1.0, T0 + 2.0, shifted, seed=4))
    assert set(verdicts) == {MocapVerdict.ACCEPTED}
    e = est.estimate(T0 + 2.0)
    assert e.health == "ok" and est.counters["reinitialized"] == 0
    np.testing.assert_allclose(e.state[0:3], shifted, atol=0.003)


@pytest.mark.parametrize("imu", [True, False])
def test_a_jump_after_a_dropout_or_without_imu_reinitializes_from_mocap(imu: bool,
                                                                         caplog: pytest.LogCaptureFixture) -> None:
    """The vehicle really is elsewhere (mocap was gone first, or no IMU vouches for the estimate): after
    ``reinit_after_s`` of gated samples the filter re-initializes on mocap and is 'ok' again."""
    est = Estimator()
    feed(est, hover_events(T0, T0 + 1.0, POS, imu=imu))
    moved = POS + np.array([2.0, 0.0, 0.0])
    start = T0 + 1.0
    if imu:  # 0.3 s without mocap first: the streak does not follow fused samples
        feed(est, hover_events(T0 + 1.0, T0 + 1.3, POS, imu=True, mocap=False, seed=3))
        start = T0 + 1.3
    with caplog.at_level(logging.WARNING, logger="flightstack.estimation.ekf"):
        verdicts = feed(est, hover_events(start, start + 0.6, moved, imu=imu, seed=4))
    first_reinit = verdicts.index(MocapVerdict.REINITIALIZED)
    assert set(verdicts[:first_reinit]) == {MocapVerdict.GATED}
    assert 29 <= first_reinit <= 32  # gated for reinit_after_s (0.3 s at 100 Hz) before re-initializing
    assert set(verdicts[first_reinit + 1:]) == {MocapVerdict.ACCEPTED}
    assert any("RE-INITIALIZING" in r.getMessage() for r in caplog.records)
    e = est.estimate(start + 0.6)
    assert e.health == "ok"
    np.testing.assert_allclose(e.state[0:3], moved, atol=0.003)
    np.testing.assert_allclose(e.state[3:6], 0.0, atol=0.05)
    assert est.counters["reinitialized"] == 1 and est.counters["reinit_refused"] == 0


# --------------------------------------------------------------------------------------------------------------------
# Dropouts



@pytest.mark.parametrize("imu", [True, False])
def test_mocap_that_arrives_late_is_late_not_lost_and_mocap_that_stops_is_lost(imu: bool) -> None:
    """Frames 150 ms late (a loaded machine) keep the estimate: fused at their capture times, health 'late'; the
    same vehicle with no frames at all is 'dropout' after 0.1 s and 'lost' after 0.5 s."""
    est = Estimator()
    feed(est, hover_events(T0, T0 + 1.0, POS, imu=imu))
    late = hover_events(T0 + 1.0, T0 + 2.0, POS, imu=imu, latency_s=0.15, seed=3)
    health = []
    for t in np.arange(T0 + 1.2, T0 + 2.0, 0.01):
        for arrival, kind, args in [ev for ev in late if t - 0.01 < ev[0] <= t]:
            if kind == "imu":
                est.on_imu(*args)
            else:
                assert est.on_mocap(*args, t_arrival_s=arrival).accepted
        e = est.estimate(t)
        health.append(e.health)
        assert 0.14 < e.mocap_age_s < 0.17
        assert np.all(np.abs(e.state[0:3] - POS) < 0.03)  # predicted over the 150 ms on the IMU
    assert set(health) == {"late"}
    gone = hover_events(T0 + 2.0, T0 + 3.0, POS, imu=imu, mocap=False, seed=4)
    feed(est, gone)
    assert est.estimate(T0 + 2.0 + 0.05).health == "late"  # the last frame arrived at 2.0 - 0.01 + 0.15 - 0.15
    assert est.estimate(T0 + 2.15).health == "dropout"
    assert est.estimate(T0 + 2.6).health == "lost"


@pytest.mark.parametrize("imu", [True, False])
def test_dropout_then_lost_then_ok(imu: bool) -> None:
    est = Estimator()
    feed(est, hover_events(T0, T0 + 1.0, POS, imu=imu))
    assert est.estimate(T0 + 1.0).health == "ok"
    # Mocap stops; the IMU (if any) goes on. The control loop asks for an estimate every 10 ms.
    imu_events = hover_events(T0 + 1.0, T0 + 1.8, POS, imu=imu, mocap=False, seed=5)
    last_capture = T0 + 0.99
    health, pos_std = [], []
    for t in np.arange(T0 + 1.0, T0 + 1.8, 0.01):
        feed(est, [ev for ev in imu_events if t - 0.01 < ev[0] <= t])
        e = est.estimate(t)
        assert e.mocap_age_s == pytest.approx(t - last_capture, abs=1e-6)
        assert e.mode == (MODE_IMU if imu else MODE_MOCAP_ONLY)
        expected = "lost" if e.mocap_age_s > 0.5 else "dropout" if e.mocap_age_s > 0.1 else "ok"
        assert e.health == expected
        health.append(e.health)
        pos_std.append(e.pos_std_m[0])
    assert health.count("ok") >= 9 and health.count("dropout") >= 39 and health.count("lost") >= 29
    # The covariance grows by itself (held over the first few milliseconds of a prediction, then propagated).
    assert np.all(np.diff(pos_std) >= 0.0) and pos_std[-1] > 2.0 * pos_std[0]
    final = est.estimate(T0 + 1.8)
    assert final.health == "lost"
    error = np.abs(final.state[0:3] - POS)
    assert np.all(error < 3.0 * final.pos_std_m)  # the covariance accounts for the drift
    if imu:
        assert np.all(error < 0.02)
    # Mocap comes back at the same place: accepted at once.
    verdicts = feed(est, hover_events(T0 + 1.8, T0 + 2.0, POS, imu=imu, seed=6))
    assert set(verdicts) == {MocapVerdict.ACCEPTED}
    e = est.estimate(T0 + 2.0)
    assert e.health == "ok"
    assert e.pos_std_m[0] < 0.002


def test_imu_loss_switches_to_mocap_only_and_back(caplog: pytest.LogCaptureFixture) -> None:
    est = Estimator()
    feed(est, hover_events(T0, T0 + 1.0, POS))
    assert est.estimate(T0 + 1.0).mode == MODE_IMU
    with caplog.at_level(logging.INFO, logger="flightstack.estimation.ekf"):
        verdicts = feed(est, hover_events(T0 + 1.0, T0 + 1.5, POS, imu=False, seed=7))
        assert est.estimate(T0 + 1.5).mode == MODE_MOCAP_ONLY
        assert est.counters["switch_to_mocap_only"] == 1
        feed(est, hover_events(T0 + 1.5, T0 + 2.0, POS, seed=8))
    assert set(verdicts) == {MocapVerdict.ACCEPTED}
    e = est.estimate(T0 + 2.0)
    assert e.mode == MODE_IMU and e.health == "ok"
    assert est.counters["switch_to_imu"] == 1
    messages = [r.getMessage() for r in caplog.records]
    assert any("mocap-only" in m for m in messages) and any("IMU-driven" in m for m in messages)
    np.testing.assert_allclose(e.state[0:3], POS, atol=0.003)
    np.testing.assert_allclose(e.state[3:6], 0.0, atol=0.02)


def test_starts_without_imu() -> None:
    est = Estimator()
    assert est.estimate(T0).health == "initializing"
    verdicts = feed(est, hover_events(T0, T0 + 0.5, POS, imu=False))
    assert verdicts[0] == MocapVerdict.INITIALIZED
    assert est.estimate(T0 + 0.03).health in ("initializing", "ok")
    e = est.estimate(T0 + 0.5)
    assert e.mode == MODE_MOCAP_ONLY and e.health == "ok"
    np.testing.assert_allclose(e.state[0:3], POS, atol=0.002)
    np.testing.assert_allclose(frames.quat_to_euler(e.state[6:10])[2], 0.3, atol=0.005)


# --------------------------------------------------------------------------------------------------------------------
# Latency and ordering


def test_out_of_order_samples_within_the_history_give_the_in_order_result() -> None:
    events = [e for e in hover_events(T0, T0 + 1.0, POS, latency_s=0.008) if e[0] < T0 + 0.8]
    in_order = Estimator()
    feed(in_order, events)
    # Hold back every 7th mocap sample and deliver it 60 ms later, after newer samples.
    delayed = []
    for k, (arrival, kind, args) in enumerate(events):
        if kind == "mocap" and k % 7 == 0 and k > 20:
            arrival += 0.06
        delayed.append((arrival, kind, args))
    delayed.sort(key=lambda e: e[0])
    late = Estimator()
    verdicts = feed(late, delayed)
    assert late.counters["out_of_order"] > 5
    assert set(verdicts[1:]) == {MocapVerdict.ACCEPTED}
    t = T0 + 0.8
    np.testing.assert_allclose(late.estimate(t).state, in_order.estimate(t).state, atol=1e-9)
    np.testing.assert_allclose(late.estimate(t).pos_std_m, in_order.estimate(t).pos_std_m, rtol=1e-6)


def test_samples_older_than_the_history_are_stale(hovering: Estimator) -> None:
    est = hovering
    q = frames.quat_from_euler(0.0, 0.0, 0.3)
    assert est.on_mocap(T0 + 0.3, POS, q) == MocapVerdict.STALE
    last_capture = [args[0] for _, kind, args in hover_events(T0, T0 + 1.0, POS) if kind == "mocap"][-1]
    assert est.on_mocap(last_capture, POS, q) == MocapVerdict.DUPLICATE  # the same frame received twice
    assert est.counters["stale"] == 1 and est.counters["duplicate"] == 1
    assert not est.on_imu(T0 + 0.5, [0, 0, -9.81], [0, 0, 0])
    assert est.counters["imu_out_of_order"] == 1


def test_latency_is_compensated() -> None:
    """A vehicle moving at constant velocity: the estimate at the tick leads the newest capture by the latency."""
    est = Estimator()
    vel = np.array([1.0, -0.5, 0.2])
    rng = np.random.default_rng(9)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    events = []
    for t in np.arange(0.0, 2.0, 0.005):
        events.append((T0 + t + 0.001, "imu", (T0 + t + 0.001, np.array([0.0, 0.0, -9.81]) + rng.normal(0, 0.05, 3),
                                               rng.normal(0, 0.005, 3))))
    for t in np.arange(0.0, 2.0, 0.01):
        events.append((T0 + t + 0.02, "mocap", (T0 + t, POS + vel * t + rng.normal(0, 5e-4, 3), q)))
    t_tick = T0 + 2.005  # the newest capture that has arrived is that of T0 + 1.98
    feed(est, sorted((ev for ev in events if ev[0] <= t_tick), key=lambda e: e[0]))
    e = est.estimate(t_tick)
    assert e.mocap_age_s == pytest.approx(0.025, abs=1e-5)
    np.testing.assert_allclose(e.state[0:3], POS + vel * 2.005, atol=0.002)
    np.testing.assert_allclose(e.state[3:6], vel, atol=0.01)


def touchdown_events(t_touch_s: float, mocap_phase_s: float, *, descent_m_s: float = 0.6) -> list[
        tuple[float, str, tuple]]:
    """A level vehicle descending at ``descent_m_s`` that stops dead at ``t_touch_s`` (s after T0), by arrival: IMU at
    50 Hz, each sample the mean acceleration over the interval it ends (as the emulator's HIGHRES_IMU), mocap at
    100 Hz ``mocap_phase_s`` after the IMU grid, each sample arriving at its own time."""
    q = np.array([1.0, 0.0, 0.0, 0.0])
    events = []
    dt_imu_s = 0.02
    for k in range(1, 100):
        t = k * dt_imu_s
        accel_up = descent_m_s / dt_imu_s if t - dt_imu_s < t_touch_s <= t else 0.0
        events.append((t, "imu", (T0 + t, np.array([0.0, 0.0, -(9.80665 + accel_up)]), np.zeros(3))))
    for k in range(200):
        t = k * 0.01 + mocap_phase_s
        events.append((t, "mocap", (T0 + t, np.array([0.0, 0.0, 1.5 - descent_m_s * min(t, t_touch_s)]), q)))
    return sorted(events, key=lambda e: (e[0], e[1] == "mocap"))


@pytest.mark.parametrize("mocap_phase_s", [0.001, 0.0089])
@pytest.mark.parametrize("t_touch_s", [1.0055, 1.0111])
def test_a_touchdown_between_imu_samples_leaves_no_velocity_error(mocap_phase_s: float, t_touch_s: float) -> None:
    """The IMU sample that carries a touchdown's velocity change arrives after the mocap samples of its interval,
    which were fused with the input held: they are predicted again on the known input, so the whole change is
    integrated and the estimate stops with the vehicle instead of sinking into the floor (and being gated)."""
    est = Estimator()
    ticks = np.arange(0.005, 2.0, 0.01)
    events = touchdown_events(t_touch_s, mocap_phase_s)
    j = 0
    worst_m_s = 0.0
    for tick in ticks:
        while j < len(events) and events[j][0] <= tick:
            feed(est, [events[j]])
            j += 1
        if tick > t_touch_s + 0.05:
            worst_m_s = max(worst_m_s, abs(float(est.estimate(T0 + tick).state[5])))
    assert est.counters["gated"] == 0 and est.counters["reinitialized"] == 0
    assert worst_m_s < 0.05


# --------------------------------------------------------------------------------------------------------------------
# Bad inputs, estimate() robustness, configuration


def test_non_finite_and_malformed_inputs_are_rejected(hovering: Estimator) -> None:
    est = hovering
    before = est.estimate(T0 + 1.0).state
    q = frames.quat_from_euler(0.0, 0.0, 0.3)
    assert est.on_mocap(T0 + 0.995, [math.nan, 0.0, 0.0], q) == MocapVerdict.NON_FINITE
    assert est.on_mocap(math.inf, POS, q) == MocapVerdict.NON_FINITE
    assert est.on_mocap(T0 + 0.995, POS, [1.0, 0.0, math.nan, 0.0]) == MocapVerdict.NON_FINITE
    assert est.on_mocap(T0 + 0.995, POS, [2.0, 0.0, 0.0, 0.0]) == MocapVerdict.NON_UNIT
    assert est.on_mocap(T0 + 0.995, [1.0, 2.0], q) == MocapVerdict.INVALID
    assert est.on_mocap("soon", POS, q) == MocapVerdict.INVALID
    assert not est.on_imu(T0 + 1.1, [0.0, math.nan, -9.81], [0.0, 0.0, 0.0])
    assert not est.on_imu(T0 + 1.1, [0.0, -9.81], [0.0, 0.0, 0.0])
    assert est.counters["non_finite"] == 3 and est.counters["non_unit"] == 1 and est.counters["invalid"] == 2
    assert est.counters["imu_non_finite"] == 1 and est.counters["imu_invalid"] == 1
    np.testing.assert_array_equal(est.estimate(T0 + 1.0).state, before)
    assert not est.on_mocap(T0 + 0.995, [math.nan, 0.0, 0.0], q).accepted


def test_estimate_never_raises(hovering: Estimator, monkeypatch: pytest.MonkeyPatch) -> None:
    fresh = Estimator().estimate(T0)
    assert fresh.health == "initializing" and fresh.mode == "none" and fresh.mocap_age_s == math.inf
    est = hovering
    for t in (math.nan, math.inf, -math.inf, 0.0, T0 + 1e6, "garbage"):
        e = est.estimate(t)  # type: ignore[arg-type]
        assert np.all(np.isfinite(e.state)), t
        assert e.health in ("ok", "dropout", "lost")
    far = est.estimate(T0 + 1e6)
    assert far.health == "lost" and np.all(np.isfinite(far.pos_std_m))
    # An internal failure is logged and reported as "lost", not raised into the control loop.
    monkeypatch.setattr(est, "_predict", lambda *a: 1 / 0)
    e = est.estimate(T0 + 1.01)
    assert e.health == "lost"
    np.testing.assert_allclose(e.state[0:3], POS, atol=0.002)


@pytest.mark.parametrize(("key", "value"), [("history_s", -1.0), ("dropout_after_s", math.nan), ("lost_after_s", 0.05),
                                            ("gate_probability", 1.0), ("init_samples", 0), ("mocap_pos_std_m", 0.0),
                                            ("imu_timeout_s", "0.1"), ("init_samples", 2.5)])
def test_config_is_validated(key: str, value: object) -> None:
    with pytest.raises(ConfigError, match=re.escape(f"estimator.{key}")):
        EstimatorConfig(**{key: value})


def test_the_generated_imu_step_and_mocap_update_are_the_kalman_filters():
    """The estimator's generated C steps against filterpy's predict and update on the same matrices (the
    error-state transition written out here once more, as the reference)."""
    from filterpy.kalman import predict as kf_predict
    from filterpy.kalman import update as kf_update

    from flightstack.estimation.ekf_steps import imu_step, mocap_update

    rng = np.random.default_rng(11)

    def skew(v):
        return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])

    for _ in range(10):
        x = np.concatenate([rng.normal(0, 1, 6), frames.quat_normalize(rng.normal(0, 1, 4)), rng.normal(0, 0.01, 6)])
        root = rng.normal(0, 0.05, (15, 15))
        cov = root @ root.T + 1e-4 * np.eye(15)
        u0, u1 = rng.normal(0, 2, 6), rng.normal(0, 2, 6)
        dt, q_rate = 0.01, rng.uniform(1e-6, 1e-3, 15)
        x_c, cov_c = imu_step(x, cov, u0, u1, dt, q_rate)
        u = 0.5 * (u0 + u1)
        f, w = u[0:3] - x[13:16], u[3:6] - x[10:13]
        rot = frames.quat_to_rotmat(x[6:10])
        fmat = np.eye(15)
        fmat[0:3, 3:6] = np.eye(3) * dt
        fmat[3:6, 6:9] = -(rot @ skew(f)) * dt
        fmat[3:6, 12:15] = -rot * dt
        fmat[6:9, 6:9] = np.eye(3) - skew(w * dt)
        fmat[6:9, 9:12] = -np.eye(3) * dt
        _, cov_ref = kf_predict(np.zeros(15), cov, fmat, np.diag(q_rate * dt))
        np.testing.assert_allclose(cov_c, cov_ref, rtol=1e-9, atol=1e-12)
        acc = rot @ f - np.array([0.0, 0.0, 9.81])
        np.testing.assert_allclose(x_c[0:6], np.concatenate([x[0:3] + x[3:6] * dt + 0.5 * acc * dt * dt,
                                                              x[3:6] + acc * dt]), atol=1e-12)
        dq = frames.quat_from_axis_angle(w * dt, float(np.linalg.norm(w * dt)))
        q_ref = frames.quat_multiply(x[6:10], dq)
        np.testing.assert_allclose(x_c[6:10], q_ref / np.linalg.norm(q_ref), atol=1e-12)
        # The update: a pose near the state, innovation, gate distances, Joseph-form correction.
        pos = x[0:3] + rng.normal(0, 0.01, 3)
        q_meas = frames.quat_multiply(x[6:10], frames.quat_from_axis_angle(rng.normal(0, 1, 3), 0.01))
        r_diag = np.array([4e-6] * 3 + [3.6e-5] * 3)
        x_u, cov_u, residual, d2_pos, d2_att = mocap_update(x, cov, pos, q_meas, r_diag)
        h = np.zeros((6, 15))
        h[0:3, 0:3] = np.eye(3)
        h[3:6, 6:9] = np.eye(3)
        dx, cov_ref = kf_update(np.zeros(15), cov, residual, np.diag(r_diag), h)
        np.testing.assert_allclose(cov_u, 0.5 * (cov_ref + cov_ref.T), rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(x_u[0:6], x[0:6] + dx[0:6], atol=1e-12)
        np.testing.assert_allclose(x_u[10:16], x[10:16] + dx[9:15], atol=1e-12)
        np.testing.assert_allclose(residual[0:3], pos - x[0:3], atol=1e-15)
        s = h @ cov @ h.T + np.diag(r_diag)
        assert d2_pos == pytest.approx(residual[0:3] @ np.linalg.solve(s[0:3, 0:3], residual[0:3]), rel=1e-9)
        assert d2_att == pytest.approx(residual[3:6] @ np.linalg.solve(s[3:6, 3:6], residual[3:6]), rel=1e-9)


def test_building_an_estimator_compiles_its_steps_before_any_sample(tmp_path) -> None:
    """On a machine with an empty cache the generated C is compiled when the estimator is built, not in the first
    IMU or mocap step of a control loop (there it stalled the loop for seconds)."""
    code = "from flightstack.estimation.ekf import Estimator; Estimator()"
    env = {**os.environ, "FLIGHTSTACK_CACHE_DIR": str(tmp_path)}
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
    built = sorted(path.name.split("-")[0] for path in tmp_path.iterdir())
    assert built == ["fs_ekf_imu_step", "fs_ekf_mocap_update"]
