"""Tests of the minimum-jerk back-and-forth reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.control.reference import MinimumJerkReference

START = np.array([-2.0, 1.0, 1.0])
GOAL = np.array([4.0, -2.0, 1.5])
LENGTH = float(np.linalg.norm(GOAL - START))


def _ref(**kwargs) -> MinimumJerkReference:
    args = {"peak_speed_m_s": 1.5, "a_max_m_s2": 2.0}
    args.update(kwargs)
    return MinimumJerkReference(args.pop("start", START), args.pop("goal", GOAL), **args)


def test_leg_duration_speed_and_accel_limited():
    speed_limited = _ref(peak_speed_m_s=1.0, a_max_m_s2=10.0)
    assert speed_limited.leg_duration_s == pytest.approx(15.0 / 8.0 * LENGTH / 1.0)
    accel_limited = _ref(peak_speed_m_s=10.0, a_max_m_s2=0.5)
    assert accel_limited.leg_duration_s == pytest.approx(math.sqrt(10.0 / math.sqrt(3.0) * LENGTH / 0.5))
    assert _ref(start=START, goal=START).leg_duration_s == 0.0


@pytest.mark.parametrize(("v_peak", "a_max"), [(1.0, 10.0), (10.0, 0.5), (1.5, 2.0)])
def test_peak_speed_and_acceleration(v_peak: float, a_max: float):
    ref = _ref(peak_speed_m_s=v_peak, a_max_m_s2=a_max)
    t = np.linspace(0.0, ref.end_time_s, 20001)
    _, vel, acc = ref.sample(t)
    speed = np.linalg.norm(vel, axis=1).max()
    accel = np.linalg.norm(acc, axis=1).max()
    assert speed <= v_peak * (1 + 1e-12)
    assert accel <= a_max * (1 + 1e-9)
    mid_speed = float(np.linalg.norm(ref.sample(ref.leg_duration_s / 2.0)[1]))
    if 15.0 / 8.0 * LENGTH / v_peak >= math.sqrt(10.0 / math.sqrt(3.0) * LENGTH / a_max):
        assert mid_speed == pytest.approx(v_peak, rel=1e-12)  # speed limit binds
    else:
        tau = (3.0 - math.sqrt(3.0)) / 6.0  # peak acceleration of s(tau)
        peak_acc = float(np.linalg.norm(ref.sample(tau * ref.leg_duration_s)[2]))
        assert peak_acc == pytest.approx(a_max, rel=1e-12)  # acceleration limit binds
        assert mid_speed < v_peak


def test_boundary_conditions_and_back_and_forth():
    ref = _ref(legs=4, hover_s=2.0, start_time_s=3.0)
    windows = ref.leg_windows_s()
    assert len(windows) == 4
    T = ref.leg_duration_s
    for k, (t0, t1) in enumerate(windows):
        assert t0 == pytest.approx(3.0 + k * (T + 2.0))
        assert t1 - t0 == pytest.approx(T)
        pos, vel, acc = ref.sample(np.array([t0, t1]))
        a, b = (START, GOAL) if k % 2 == 0 else (GOAL, START)
        np.testing.assert_allclose(pos[0], a, atol=1e-12)
        np.testing.assert_allclose(pos[1], b, atol=1e-12)
        np.testing.assert_allclose(vel, 0.0, atol=1e-12)
        np.testing.assert_allclose(acc, 0.0, atol=1e-12)
        # Mid-leg: halfway along the line, moving towards b.
        pos_mid, vel_mid, _ = ref.sample(0.5 * (t0 + t1))
        np.testing.assert_allclose(pos_mid[0], 0.5 * (a + b), atol=1e-12)
        assert float(vel_mid[0] @ (b - a)) > 0.0
    assert ref.end_time_s == pytest.approx(windows[-1][1])
    assert ref.end_time_s == pytest.approx(3.0 + 4 * T + 3 * 2.0)


def test_holds_before_between_and_after():
    ref = _ref(legs=3, hover_s=1.5, start_time_s=2.0)
    windows = ref.leg_windows_s()
    before = np.linspace(-5.0, 2.0, 11)
    pos, vel, acc = ref.sample(before)
    np.testing.assert_allclose(pos, np.tile(START, (11, 1)), atol=1e-12)
    np.testing.assert_allclose(vel, 0.0, atol=1e-12)
    np.testing.assert_allclose(acc, 0.0, atol=1e-12)
    for k in range(2):
        hover = np.linspace(windows[k][1], windows[k + 1][0], 7)
        pos, vel, acc = ref.sample(hover)
        np.testing.assert_allclose(pos, np.tile(GOAL if k == 0 else START, (7, 1)), atol=1e-12)
        np.testing.assert_allclose(vel, 0.0, atol=1e-12)
        np.testing.assert_allclose(acc, 0.0, atol=1e-12)
    after = np.linspace(ref.end_time_s, ref.end_time_s + 100.0, 9)
    pos, vel, acc = ref.sample(after)
    np.testing.assert_allclose(pos, np.tile(GOAL, (9, 1)), atol=1e-12)
    np.testing.assert_allclose(vel, 0.0, atol=1e-12)
    np.testing.assert_allclose(acc, 0.0, atol=1e-12)


def test_finite_differences():
    ref = _ref(legs=3, hover_s=0.7, start_time_s=0.4)
    h = 1e-5
    t = np.linspace(-1.0, ref.end_time_s + 1.0, 3001)
    pos_p, vel_p, _ = ref.sample(t + h)
    pos_m, vel_m, _ = ref.sample(t - h)
    _, vel, acc = ref.sample(t)
    np.testing.assert_allclose((pos_p - pos_m) / (2 * h), vel, atol=1e-6)
    np.testing.assert_allclose((vel_p - vel_m) / (2 * h), acc, atol=1e-5)


def test_positions_stay_on_segment():
    ref = _ref(legs=2)
    pos, _, _ = ref.sample(np.linspace(0.0, ref.end_time_s, 501))
    u = (GOAL - START) / LENGTH
    along = (pos - START) @ u
    np.testing.assert_allclose(pos, START + along[:, None] * u, atol=1e-12)
    assert along.min() >= -1e-12 and along.max() <= LENGTH + 1e-12


def test_leg_at():
    ref = _ref(legs=3, hover_s=1.0, start_time_s=5.0)
    (a0, b0), (a1, _b1), (a2, b2) = ref.leg_windows_s()
    assert ref.leg_at(0.0) == -1
    assert ref.leg_at(4.999) == -1
    assert ref.leg_at(5.0) == 0
    assert ref.leg_at(0.5 * (a0 + b0)) == 0
    assert ref.leg_at(b0 + 0.5) == 0  # hovering after leg 0
    assert ref.leg_at(a1 + 1e-6) == 1
    assert ref.leg_at(0.5 * (a2 + b2)) == 2
    assert ref.leg_at(b2) == 2
    assert ref.leg_at(b2 + 1e3) == 2


def test_final_goal():
    np.testing.assert_array_equal(_ref(legs=1).final_goal_m, GOAL)
    np.testing.assert_array_equal(_ref(legs=2).final_goal_m, START)
    np.testing.assert_array_equal(_ref(legs=5).final_goal_m, GOAL)
    ref = _ref(legs=4, hover_s=1.0)
    pos, _, _ = ref.sample(ref.end_time_s + 1.0)
    np.testing.assert_allclose(pos[0], ref.final_goal_m)
    ref.final_goal_m[0] = 99.0  # a copy: does not change the reference
    np.testing.assert_array_equal(ref.final_goal_m, START)


@pytest.mark.parametrize("hover", [0.0, 2.0])
def test_zero_length_legs(hover: float):
    ref = _ref(start=START, goal=START, legs=3, hover_s=hover, start_time_s=1.0)
    assert ref.leg_duration_s == 0.0
    assert ref.end_time_s == pytest.approx(1.0 + 2 * hover)
    t = np.linspace(-1.0, 10.0, 101)
    pos, vel, acc = ref.sample(t)
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and np.all(np.isfinite(acc))
    np.testing.assert_allclose(pos, np.tile(START, (101, 1)))
    np.testing.assert_array_equal(vel, 0.0)
    np.testing.assert_array_equal(acc, 0.0)
    assert ref.leg_at(0.0) == -1
    assert ref.leg_at(100.0) == 2
    if hover > 0.0:
        assert ref.leg_at(1.0 + hover + 0.1) == 1
    assert [w[1] - w[0] for w in ref.leg_windows_s()] == [0.0, 0.0, 0.0]


def test_sample_shapes_and_vectorization():
    ref = _ref(legs=2, hover_s=0.5)
    pos, vel, acc = ref.sample(1.0)
    assert pos.shape == vel.shape == acc.shape == (1, 3)
    pos, vel, acc = ref.sample([0.3, 2.0])
    assert pos.shape == (2, 3)
    t = np.random.default_rng(0).uniform(-1.0, ref.end_time_s + 1.0, 50)
    pos, vel, acc = ref.sample(t)
    for i, ti in enumerate(t):
        p, v, a = ref.sample(float(ti))
        np.testing.assert_array_equal(pos[i], p[0])
        np.testing.assert_array_equal(vel[i], v[0])
        np.testing.assert_array_equal(acc[i], a[0])
    assert ref.sample(np.array([]))[0].shape == (0, 3)
    with pytest.raises(ValueError):
        ref.sample(np.zeros((2, 2)))
    with pytest.raises(ValueError):
        ref.sample([0.0, float("nan")])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"peak_speed_m_s": 0.0},
        {"a_max_m_s2": -1.0},
        {"legs": 0},
        {"legs": 1.5},
        {"hover_s": -0.1},
        {"start_time_s": float("nan")},
        {"start": [0.0, 0.0]},
        {"goal": [0.0, float("inf"), 0.0]},
    ],
)
def test_invalid_arguments(kwargs: dict):
    with pytest.raises(ValueError):
        _ref(**kwargs)


def test_one_time_and_a_vector_of_times_give_the_same_samples():
    ref = MinimumJerkReference(np.array([0.0, 0.0, 1.0]), np.array([2.0, 1.0, 1.5]), peak_speed_m_s=0.6,
                               a_max_m_s2=2.0, legs=4, hover_s=2.0, start_time_s=3.0)
    times = np.linspace(-1.0, 60.0, 611)
    pos, vel, acc = ref.sample(times)
    for k, t in enumerate(times):
        one = ref.sample(float(t))
        for got, want in zip(one, (pos, vel, acc), strict=True):
            assert got.shape == (1, 3)
            np.testing.assert_allclose(got[0], want[k], atol=1e-12)
    with pytest.raises(ValueError):
        ref.sample(math.nan)
