"""The ECBF expressions and the NMPC: derivatives, detection filter, tracking, and never-raise fallbacks."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flightstack.config import ControllerConfig, load_vehicle
from flightstack.control import ecbf
from flightstack.control.nmpc import PLAN_REUSE_S, EcbfNmpc, Other
from flightstack.control.reference import MinimumJerkReference
from flightstack.model import quadrotor
from flightstack.model.quadrotor import QuadrotorPlant, hover_state, numpy_xdot

VEHICLE = load_vehicle(Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml")
CONTROLLER = ControllerConfig(detection_range_quad_m=4.0, detection_range_obstacle_m=2.5)


@pytest.fixture(scope="module")
def nmpc() -> EcbfNmpc:
    return EcbfNmpc(VEHICLE, CONTROLLER, arena_min_m=[-10, -10, 0], arena_max_m=[10, 10, 5])


def _barrier_along_trajectory(p_i0, v_i0, thrusts, p_j0, v_j, t_s, dt=1e-4):
    """Integrate the ego under constant thrusts (exact model) and return h(t) of the true relative position."""
    state = hover_state(p_i0)
    state[3:6] = v_i0
    plant = QuadrotorPlant(replace(VEHICLE, motor_time_constant_s=0.0), state[None, :])
    hs = []
    for k in range(round(t_s / dt) + 1):
        p_rel = (p_j0 + v_j * k * dt) - plant.state[0, 0:3]
        hs.append(p_rel @ p_rel)
        plant.step(thrusts[None, :], dt)
    return np.array(hs)


def test_barrier_derivatives_match_finite_differences_head_on() -> None:
    # Head-on: the relative velocity points along -p_rel, where the paper's conservative v~ is exact.
    p_i, v_i = np.array([0.0, 0.0, 1.5]), np.array([0.8, 0.0, 0.0])
    p_j, v_j = np.array([3.0, 0.0, 1.5]), np.array([-0.6, 0.0, 0.0])
    hover = quadrotor.hover_thrust_n(VEHICLE)
    thrusts = np.full(4, hover + 0.3)  # climbing: acceleration orthogonal to p_rel plus a vertical part
    dt = 1e-4
    hs = _barrier_along_trajectory(p_i, v_i, thrusts, p_j, v_j, 2 * dt, dt)
    state = hover_state(p_i)
    state[3:6] = v_i
    acc = numpy_xdot(VEHICLE, state, thrusts)[3:6]
    d = 0.8
    t = ecbf.barrier_terms(np, p_j - p_i, v_j - v_i, acc, d, eps=0.0)
    hdot_fd = (hs[2] - hs[0]) / (2 * dt)
    hddot_fd = (hs[2] - 2 * hs[1] + hs[0]) / dt**2
    assert float(t.h) == pytest.approx(float(np.sum((p_j - p_i) ** 2)) - d * d)
    assert float(t.hdot) == pytest.approx((hs[2] - hs[0]) / (2 * dt), rel=1e-3, abs=1e-3)
    assert float(t.hddot) == pytest.approx(hddot_fd, rel=1e-2, abs=1e-2)
    g = ecbf.ecbf_constraint(np, p_j - p_i, v_j - v_i, acc, d, 36.0, 22.0, eps=0.0)
    assert float(g) == pytest.approx(float(t.hddot + 22.0 * t.hdot + 36.0 * t.h))
    assert hdot_fd < 0.0


def test_conservative_velocity_never_underestimates_the_approach() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        p_rel, v_rel = rng.normal(size=3) * 3, rng.normal(size=3)
        t = ecbf.barrier_terms(np, p_rel, v_rel, np.zeros(3), 0.8, eps=0.0)
        true_hdot = 2.0 * p_rel @ v_rel
        assert float(t.hdot) <= true_hdot + 1e-12


@pytest.mark.parametrize("acceleration_limit", [False, True])
def test_the_linearization_matches_finite_differences_of_the_rollout(acceleration_limit: bool) -> None:
    rng = np.random.default_rng(0)
    nmpc = EcbfNmpc(VEHICLE, replace(CONTROLLER, acceleration_limit=acceleration_limit), arena_min_m=[-10, -10, 0],
                    arena_max_m=[10, 10, 5])
    ocp = nmpc.ocp
    x0 = hover_state([0.0, 0.0, 1.5])
    x0[3:6] = [0.7, 0.1, 0.0]
    x0[10:13] = [0.2, -0.1, 0.05]
    others = [Other(np.array([1.8, 0.3, 1.5]), np.array([-0.5, 0.0, 0.0]), 0.2, True, "q"),
              Other(np.array([1.0, -0.9, 1.4]), np.zeros(3), 0.3, False, "o")]
    slots, chosen = nmpc.slot_parameters(x0, others)
    assert len(chosen) == 2
    reference = MinimumJerkReference([0, 0, 1.5], [4, 0, 1.5], peak_speed_m_s=1.5, a_max_m_s2=2.0)
    times = 0.3 + ocp.dt * np.arange(1, ocp.n + 1)
    ref = np.concatenate(reference.sample(times), axis=1).T
    arena = np.array([-9.0, -9.0, 0.3, 9.0, 9.0, 4.7])
    yaw_half = np.array([1.0, 0.0])
    U = quadrotor.hover_thrust_n(VEHICLE) + 0.2 * rng.normal(size=(ocp.n, 4))
    plan, lin, x_ref, u_ref = ocp.linearize(x0, U, ref, yaw_half, arena, slots, len(chosen))
    assert lin.finite and lin.ecbf_rows.shape == (ocp.n_ecbf_nodes * 2, ocp.nu)
    # The rollout of the same plan gives the same values as the linearization's own rollout.
    again = ocp.rollout(x0, U, x_ref, u_ref, arena, slots, len(chosen))
    np.testing.assert_allclose(again.X, plan.X)
    np.testing.assert_allclose(again.G, plan.G)
    assert again.merit == pytest.approx(plan.merit)
    # Gauss-Newton Hessian of the cost.
    weights = np.sqrt(ocp.q_nodes).reshape(-1, 1)
    np.testing.assert_allclose(lin.H, (lin.S * weights).T @ (lin.S * weights) + ocp.r * np.eye(ocp.nu))
    # The state rows' bounds are the limits minus the rows' quantities along the plan.
    values = ocp.state_values(plan, lin)
    n, rows = ocp.n, ocp.layout
    np.testing.assert_allclose((values + lin.upper)[rows.soft], 2.0)  # speed: 2 e.v / v_max <= 2, acceleration too
    np.testing.assert_allclose((values + lin.lower)[rows.tilt], math.cos(VEHICLE.max_tilt_rad))
    np.testing.assert_allclose((values + lin.upper)[rows.rates], VEHICLE.max_body_rate_rad_s)
    np.testing.assert_allclose((values + lin.lower)[rows.arena], np.repeat(arena[None, 0:3], n, axis=0).reshape(-1))
    assert rows.acceleration.stop - rows.acceleration.start == (n if acceleration_limit else 0)
    # The intervals' accelerations are the model's dv/dt at their first node under their thrusts.
    starts = np.vstack([x0, plan.X[:-1]])
    np.testing.assert_allclose(plan.accel, [numpy_xdot(VEHICLE, x, u)[3:6] for x, u in zip(starts, U, strict=True)],
                               rtol=1e-9, atol=1e-9)
    eps = 1e-6
    for j in rng.choice(ocp.nu, 8, replace=False):
        Up = U.copy().reshape(-1)
        Up[j] += eps
        trial = ocp.rollout(x0, Up.reshape(ocp.n, 4), x_ref, u_ref, arena, slots, len(chosen))
        np.testing.assert_allclose((trial.G - plan.G).reshape(-1) / eps, lin.ecbf_rows[:, j], rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(((trial.X - plan.X) / eps).reshape(-1), lin.S[:, j], rtol=1e-3, atol=1e-4)
        assert (trial.cost - plan.cost) / eps == pytest.approx(lin.grad[j], rel=1e-3, abs=1e-3)
        np.testing.assert_allclose((ocp.state_values(trial, lin) - values) / eps, lin.rows[:, j],
                                   rtol=1e-3, atol=1e-4)


def test_the_barrier_does_not_depend_on_the_generated_slot_count(nmpc: EcbfNmpc) -> None:
    """A step's neighbours go to the smallest generated slot count that holds them, the rest of its slots parked
    far away: five neighbours in 12 slots (of 30) give what five slots of a controller with exactly five give."""
    small = EcbfNmpc(VEHICLE, replace(CONTROLLER, max_constraints=5), arena_min_m=[-10, -10, 0],
                     arena_max_m=[10, 10, 5])
    assert nmpc.ocp.bucket(5) == 12 and small.ocp.bucket(5) == 5
    x0 = hover_state([0.0, 0.0, 1.5])
    others = [Other(np.array([1.2 + 0.3 * i, 0.2 * i - 0.4, 1.5]), np.array([-0.3, 0.0, 0.0]), 0.2, True, f"q{i}")
              for i in range(5)]
    U = np.full((nmpc.n, 4), quadrotor.hover_thrust_n(VEHICLE))
    ref = np.zeros((9, nmpc.n))
    ref[0:3] = x0[0:3, None]
    arena = np.array([-9.0, -9.0, 0.3, 9.0, 9.0, 4.7])
    results = []
    for controller in (nmpc, small):
        slots, chosen = controller.slot_parameters(x0, others)
        results.append(controller.ocp.linearize(x0, U, ref, np.array([1.0, 0.0]), arena, slots, len(chosen)))
    (plan_a, lin_a, _, _), (plan_b, lin_b, _, _) = results
    np.testing.assert_allclose(plan_a.G, plan_b.G)
    np.testing.assert_allclose(lin_a.ecbf_rows, lin_b.ecbf_rows, atol=1e-12)
    assert plan_a.ecbf_violation == pytest.approx(plan_b.ecbf_violation)
    assert plan_a.merit == pytest.approx(plan_b.merit)


def test_detection_ranges_and_slot_order(nmpc: EcbfNmpc) -> None:
    x0 = hover_state([0.0, 0.0, 1.5])
    others = [Other(np.array([3.9, 0.0, 1.5]), np.zeros(3), 0.2, True, "quad-in"),
              Other(np.array([4.1, 0.0, 1.5]), np.zeros(3), 0.2, True, "quad-out"),
              Other(np.array([0.0, 2.4, 1.5]), np.zeros(3), 0.3, False, "obstacle-in"),
              Other(np.array([0.0, -2.6, 1.5]), np.zeros(3), 0.3, False, "obstacle-out")]
    slots, chosen = nmpc.slot_parameters(x0, others)
    assert [o.ident for o in chosen] == ["obstacle-in", "quad-in"]  # closest margin first
    margin = CONTROLLER.barrier_margin_m  # the default profile's 5 cm
    assert margin == pytest.approx(0.05)
    assert slots[6, 0] == pytest.approx(CONTROLLER.safety_distance_obstacle_m + 0.2 + 0.3 + margin)
    assert slots[6, 1] == pytest.approx(CONTROLLER.safety_distance_quad_m + 0.4 + margin)


def test_ecbf_switch_removes_the_constraints() -> None:
    off = EcbfNmpc(VEHICLE, replace(CONTROLLER, ecbf=False))
    x0 = hover_state([0.0, 0.0, 1.5])
    _, chosen = off.slot_parameters(x0, [Other(np.array([1.0, 0, 1.5]), np.zeros(3), 0.2, True, "q")])
    assert chosen == []


def test_hover_reference_gives_hover_thrust(nmpc: EcbfNmpc) -> None:
    ref = MinimumJerkReference([1, 2, 1.5], [1, 2, 1.5], peak_speed_m_s=1.5, a_max_m_s2=2.0)
    fresh = EcbfNmpc(VEHICLE, CONTROLLER)
    out = fresh.step(0.0, hover_state([1, 2, 1.5]), ref)
    assert out.status == "ok"
    np.testing.assert_allclose(out.thrusts_n, quadrotor.hover_thrust_n(VEHICLE), atol=1e-3)
    np.testing.assert_allclose(out.predicted_states[:, 0:3], [[1, 2, 1.5]] * (fresh.n + 1), atol=1e-3)


def test_tracks_a_minimum_jerk_leg() -> None:
    ref = MinimumJerkReference([0, 0, 1.5], [3, 1, 2.0], peak_speed_m_s=1.5, a_max_m_s2=2.0)
    ctrl = EcbfNmpc(VEHICLE, CONTROLLER)
    plant = QuadrotorPlant(VEHICLE, hover_state([0, 0, 1.5])[None, :])
    worst = 0.0
    for k in range(int((ref.end_time_s + 1.0) * 100)):
        t = k * 0.01
        out = ctrl.step(t, plant.state[0], ref)
        for _ in range(10):
            plant.step(out.thrusts_n[None, :], 1e-3)
        worst = max(worst, float(np.linalg.norm(plant.state[0, 0:3] - ref.sample(t + 0.01)[0][0])))
    assert worst < 0.1
    np.testing.assert_allclose(plant.state[0, 0:3], [3, 1, 2.0], atol=0.02)


def _peak_acceleration(controller: ControllerConfig, braking: bool) -> float:
    """Largest acceleration (m/s^2) over 2 s of the plant, from hover 2 m behind a reference parked at the goal, or
    (``braking``) from 1.5 m/s towards a goal 0.4 m ahead."""
    goal = np.array([2.0, 0.0, 1.5])
    start = hover_state([0.0, 0.0, 1.5])
    if braking:
        start[3] = 1.5
        goal = np.array([0.4, 0.0, 1.5])
    ref = MinimumJerkReference(goal, goal, peak_speed_m_s=1.5, a_max_m_s2=2.0)
    ctrl = EcbfNmpc(VEHICLE, controller)
    plant = QuadrotorPlant(VEHICLE, start[None, :])
    peak = 0.0
    for k in range(200):
        v_before = plant.state[0, 3:6].copy()
        out = ctrl.step(k * 0.01, plant.state[0], ref)
        for _ in range(10):
            plant.step(out.thrusts_n[None, :], 1e-3)
        peak = max(peak, float(np.linalg.norm(plant.state[0, 3:6] - v_before)) / 0.01)
    return peak


@pytest.mark.parametrize("braking", [False, True])
def test_the_acceleration_limit_keeps_the_vehicle_near_a_max(braking: bool) -> None:
    """Without the limit the controller accelerates (and brakes) as hard as its tilt limit lets it; with it, the
    plant stays near ``a_max`` (a softened limit, so a little above)."""
    a_max = CONTROLLER.a_max_m_s2
    free = _peak_acceleration(replace(CONTROLLER, acceleration_limit=False), braking)
    limited = _peak_acceleration(replace(CONTROLLER, acceleration_limit=True), braking)
    assert free > 2.0 * a_max
    assert limited < 1.3 * a_max


def test_non_finite_state_brakes_without_raising(nmpc: EcbfNmpc) -> None:
    ref = MinimumJerkReference([0, 0, 1.5], [0, 0, 1.5], peak_speed_m_s=1.5, a_max_m_s2=2.0)
    state = hover_state([0, 0, 1.5])
    state[4] = np.nan
    out = nmpc.step(0.0, state, ref)
    assert out.status == "braking"
    assert np.all(np.isfinite(out.thrusts_n))
    assert np.all((out.thrusts_n >= VEHICLE.motor_thrust_min_n) & (out.thrusts_n <= VEHICLE.motor_thrust_max_n))


def test_qp_failure_replays_the_plan_then_brakes(monkeypatch: pytest.MonkeyPatch) -> None:
    ctrl = EcbfNmpc(VEHICLE, CONTROLLER)
    ref = MinimumJerkReference([0, 0, 1.5], [2, 0, 1.5], peak_speed_m_s=1.5, a_max_m_s2=2.0)
    state = hover_state([0, 0, 1.5])
    first = ctrl.step(0.0, state, ref)
    assert first.status == "ok"
    monkeypatch.setattr(ctrl.sqp, "qp_solver", lambda H, f, *args, **kwargs: (np.zeros(len(f)), 0.0, -4, {}))
    assert ctrl.step(0.01, state, ref).status == "reused"
    assert ctrl.step(0.02 + PLAN_REUSE_S, state, ref).status == "braking"


def test_an_exception_inside_the_solver_never_reaches_the_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    ctrl = EcbfNmpc(VEHICLE, CONTROLLER)
    ref = MinimumJerkReference([0, 0, 1.5], [2, 0, 1.5], peak_speed_m_s=1.5, a_max_m_s2=2.0)

    def boom(*args: object, **kwargs: object) -> None:
        raise FloatingPointError("injected")

    monkeypatch.setattr(ctrl.sqp, "solve", boom)
    out = ctrl.step(0.0, hover_state([0, 0, 1.5]), ref)
    assert out.status == "braking"
    assert out.infeasible


def test_exact_relative_velocity_matches_the_true_derivative_and_the_paper_head_on() -> None:
    # Off-axis, the exact form's hdot is the true derivative of h (the conservative one is not).
    p_i, v_i = np.array([0.0, 0.0, 1.5]), np.array([0.8, 0.5, 0.0])
    p_j, v_j = np.array([2.0, 1.0, 1.5]), np.array([0.0, -0.7, 0.0])
    hover = quadrotor.hover_thrust_n(VEHICLE)
    thrusts = np.full(4, hover + 0.3)
    dt = 1e-4
    hs = _barrier_along_trajectory(p_i, v_i, thrusts, p_j, v_j, 2 * dt, dt)
    state = hover_state(p_i)
    state[3:6] = v_i
    acc = numpy_xdot(VEHICLE, state, thrusts)[3:6]
    exact = ecbf.barrier_terms(np, p_j - p_i, v_j - v_i, acc, 0.8, eps=0.0, conservative=False)
    paper = ecbf.barrier_terms(np, p_j - p_i, v_j - v_i, acc, 0.8, eps=0.0)
    assert float(exact.hdot) == pytest.approx((hs[2] - hs[0]) / (2 * dt), rel=1e-3)
    assert float(exact.hddot) == pytest.approx((hs[2] - 2 * hs[1] + hs[0]) / dt**2, rel=1e-2)
    assert float(paper.hdot) < float(exact.hdot) - 0.5
    # Head-on both forms are the same constraint, so the detection-range bounds hold for either.
    p_rel, v_rel = np.array([3.0, 0.0, 0.0]), np.array([-1.4, 0.0, 0.0])
    args = (np, p_rel, v_rel, np.array([0.3, 0.0, 0.1]), 0.8, 36.0, 22.0)
    assert float(ecbf.ecbf_constraint(*args, eps=0.0, conservative=False)) == pytest.approx(
        float(ecbf.ecbf_constraint(*args, eps=0.0)))


def test_exact_barrier_lets_a_vehicle_fly_beside_a_teammate() -> None:
    """With ``relative_velocity = exact`` a teammate moving alongside no longer makes the constraint infeasible (the
    paper's form counts it as approaching); stopping before an obstacle is tested for both forms below."""
    exact = replace(CONTROLLER, relative_velocity="exact")
    paper = replace(CONTROLLER, relative_velocity="conservative")
    # A teammate 1.2 m to the side, moving parallel at the ego's speed: no approach at all.
    state = hover_state([0.0, 0.0, 1.5])
    state[3] = 1.2
    mate = Other(np.array([0.0, 1.2, 1.5]), np.array([1.2, 0.0, 0.0]), 0.2, True, "mate")
    cruise = MinimumJerkReference([0, 0, 1.5], [20, 0, 1.5], peak_speed_m_s=1.2, a_max_m_s2=2.0)
    statuses = {}
    for name, config in (("paper", paper), ("exact", exact)):
        ctrl = EcbfNmpc(VEHICLE, config, arena_min_m=[-5, -5, 0], arena_max_m=[30, 5, 4])
        out = ctrl.step(8.0, state, cruise, [mate])
        statuses[name] = (out.status, out.min_g)
    assert statuses["exact"][0] == "ok" and statuses["exact"][1] > 0.0
    assert statuses["paper"][1] < statuses["exact"][1]


@pytest.mark.parametrize(("relative_velocity", "margin_m"), [("conservative", 0.0), ("exact", 0.0), ("exact", 0.2)])
def test_barrier_stops_the_vehicle_before_a_static_obstacle(relative_velocity: str, margin_m: float) -> None:
    """Flying straight at an obstacle, the ECBF keeps the safety distance (the reference goes through it), and with
    ``barrier_margin_m`` that distance plus the margin."""
    ref = MinimumJerkReference([0, 0, 1.5], [6, 0, 1.5], peak_speed_m_s=1.5, a_max_m_s2=2.0)
    obstacle = Other(np.array([3.0, 0.0, 1.5]), np.zeros(3), 0.3, False, "pillar")
    ctrl = EcbfNmpc(VEHICLE, replace(CONTROLLER, relative_velocity=relative_velocity, barrier_margin_m=margin_m),
                    arena_min_m=[-5, -5, 0], arena_max_m=[10, 5, 4])
    plant = QuadrotorPlant(VEHICLE, hover_state([0, 0, 1.5])[None, :])
    required = CONTROLLER.safety_distance_obstacle_m + VEHICLE.radius_m + obstacle.radius_m + margin_m
    assert ctrl.slot_parameters(hover_state([1.5, 0, 1.5]), [obstacle])[0][6, 0] == pytest.approx(required)
    closest = math.inf
    for k in range(800):
        out = ctrl.step(k * 0.01, plant.state[0], ref, [obstacle])
        for _ in range(10):
            plant.step(out.thrusts_n[None, :], 1e-3)
            closest = min(closest, float(np.linalg.norm(plant.state[0, 0:3] - obstacle.pos_enu_m)))
    assert closest >= required


@pytest.mark.parametrize("relative_velocity", ["conservative", "exact"])
def test_the_applied_input_keeps_the_barrier_at_the_first_node(relative_velocity: str) -> None:
    """Node 0 carries the ECBF (``ecbf_first_node``): every command the NMPC applies without a slack satisfies
    ``G >= 0`` at the measured state, where ``G`` is linear in the input, so the QP's row is exact there."""
    ref = MinimumJerkReference([0, 0, 1.5], [6, 0.3, 1.5], peak_speed_m_s=1.5, a_max_m_s2=2.0)
    obstacle = Other(np.array([3.0, 0.0, 1.5]), np.zeros(3), 0.3, False, "pillar")
    config = replace(CONTROLLER, relative_velocity=relative_velocity, ecbf_first_node=True)
    ctrl = EcbfNmpc(VEHICLE, config, arena_min_m=[-5, -5, 0], arena_max_m=[10, 5, 4])
    assert ctrl.ecbf_nodes[0] == 0
    plant = QuadrotorPlant(VEHICLE, hover_state([0, 0, 1.5])[None, :])
    checked = 0
    for k in range(400):
        x0 = plant.state[0].copy()
        out = ctrl.step(k * 0.01, x0, ref, [obstacle])
        if out.status == "ok" and out.n_constraints:
            acc = numpy_xdot(VEHICLE, x0, out.thrusts_n)[3:6]
            required = ctrl.slot_parameters(x0, [obstacle])[0][6, 0]
            g = ecbf.ecbf_constraint(np, obstacle.pos_enu_m - x0[0:3], -x0[3:6], acc, required, config.alpha1,
                                     config.alpha2, conservative=relative_velocity == "conservative")
            assert float(g) / config.alpha1 >= -1e-3, (k, float(g))
            checked += 1
        for _ in range(10):
            plant.step(out.thrusts_n[None, :], 1e-3)
    assert checked >= 50


def test_braking_controller_stops_a_fast_vehicle_and_holds_height() -> None:
    from flightstack.control.fallback import BrakingController

    brake = BrakingController(VEHICLE, CONTROLLER)
    state = hover_state([0.0, 0.0, 3.0])
    state[3:6] = [3.0, -1.0, -2.0]
    plant = QuadrotorPlant(VEHICLE, state[None, :])
    for _ in range(300):  # 3 s at 100 Hz
        u = brake.thrusts(plant.state[0])
        for _ in range(10):
            plant.step(u[None, :], 1e-3)
    assert np.linalg.norm(plant.state[0, 3:6]) < 0.1
    assert plant.state[0, 2] > 1.5  # the fall was stopped within 1.5 m


def test_braking_filter_keeps_the_barrier_where_it_can_and_minimizes_its_decrease_where_not() -> None:
    from flightstack.control.fallback import BrakingController, Hazards

    exact = replace(CONTROLLER, relative_velocity="exact")
    brake = BrakingController(VEHICLE, exact)
    state = hover_state([0.0, 0.0, 1.5])
    # A teammate coming in fast from the left side: plain braking (a = -k v = 0 at rest) lets G go negative.
    mate = Hazards(np.array([[0.0, 1.2, 1.5]]), np.array([[0.0, -1.5, 0.0]]), np.array([0.8]))
    p_rel, v_rel = mate.pos_enu_m - state[0:3], mate.vel_enu_m_s - state[3:6]

    def worst_g(acc):
        return float(np.min(ecbf.ecbf_constraint(np, p_rel, v_rel, np.tile(acc, (1, 1)), mate.required_m, 36.0, 22.0,
                                                 conservative=False)))

    assert worst_g(brake.acceleration(state)) < 0.0
    acc = brake.acceleration(state, hazards=mate)
    assert acc[1] < -1.0  # moves away from the teammate (-y)
    assert np.all(np.abs(acc) <= brake.a_max + 1e-9)
    assert worst_g(acc) >= worst_g(brake.acceleration(state)) + 1.0
    # Hemmed in from both sides the barrier cannot be kept: the worst G is maximized (balanced, no sideways push).
    both = Hazards(np.array([[0.0, 1.0, 1.5], [0.0, -1.0, 1.5]]), np.array([[0.0, -1.5, 0.0], [0.0, 1.5, 0.0]]),
                   np.array([0.8, 0.8]))
    acc = brake.acceleration(state, hazards=both)
    assert abs(acc[1]) < 1e-6
    # Nothing nearby: the plain braking command.
    far = Hazards(np.array([[9.0, 0.0, 1.5]]), np.zeros((1, 3)), np.array([0.8]))
    moving = state.copy()
    moving[3] = 1.0
    assert np.allclose(brake.acceleration(moving, hazards=far), brake.acceleration(moving))


def test_stuck_detector_needs_slow_lagging_and_blocked_for_the_dwell_then_holds() -> None:
    from flightstack.control.deadlock import StuckDetector

    det = StuckDetector(speed_m_s=0.15, lag_m=0.5, gap_m=0.5, dwell_s=1.0, hold_s=3.0)
    # Blocked (slow, 2 m behind, 0.1 m from a barrier): nothing before the dwell, the detour from 1.0 s on.
    on = [det.update(0.1 * k, 0.05, 2.0, 0.1) for k in range(10)]
    assert not any(on) and det.detections == 0
    assert det.update(1.0, 0.05, 2.0, 0.1) and det.detections == 1
    # Still blocked one dwell later: a second detection (a stuck vehicle side-steps again from where it is).
    assert all(det.update(1.0 + 0.1 * k, 0.05, 2.0, 0.1) for k in range(1, 10)) and det.detections == 1
    assert det.update(2.0, 0.05, 2.0, 0.1) and det.detections == 2
    # It moves off: the detour holds for hold_s after the last detection, then ends.
    assert det.update(4.9, 1.0, 1.5, 0.3)
    assert not det.update(5.1, 1.0, 1.5, 0.3)
    # Each condition alone is not stuck: fast, on its reference, or nothing close.
    for speed, lag, gap in ((0.3, 2.0, 0.1), (0.05, 0.2, 0.1), (0.05, 2.0, 2.0)):
        other = StuckDetector(speed_m_s=0.15, lag_m=0.5, gap_m=0.5, dwell_s=1.0, hold_s=3.0)
        assert not any(other.update(0.1 * k, speed, lag, gap) for k in range(30)) and other.detections == 0
    # A break in the blockage restarts the dwell.
    det2 = StuckDetector(speed_m_s=0.15, lag_m=0.5, gap_m=0.5, dwell_s=1.0, hold_s=3.0)
    states = [det2.update(0.1 * k, 0.05 if k != 8 else 0.5, 2.0, 0.1) for k in range(19)]
    assert not any(states) and det2.update(2.0, 0.05, 2.0, 0.1)


def test_detect_mode_finds_a_vehicle_held_behind_an_obstacle_and_sets_its_side_step() -> None:
    from flightstack.control.deadlock import SIDE_STEP_M, STUCK_DWELL_S

    # Hovering still 0.3 m beyond the required distance of an obstacle straight ahead, its reference 5 m on.
    state = hover_state([0.0, 0.0, 1.5], 0.0)
    ref = MinimumJerkReference([0.0, 0.0, 1.5], [5.0, 0.0, 1.5], peak_speed_m_s=1.5, a_max_m_s2=2.0, start_time_s=-20)
    wall = [Other(np.array([1.0, 0.0, 1.5]), np.zeros(3), 0.3, False, "o1")]
    for mode in ("off", "detect"):
        nmpc = EcbfNmpc(VEHICLE, replace(CONTROLLER, deadlock=mode, relative_velocity="exact"),
                        arena_min_m=[-10, -10, 0], arena_max_m=[10, 10, 5])
        outs = [nmpc.step(0.01 * k, state, ref, wall) for k in range(120)]
        detour = [o.detour for o in outs]
        planned_y_m = [o.predicted_states[-1, 1] for o in outs[-10:]]
        if mode == "off":
            assert not any(detour)
            assert max(abs(y) for y in planned_y_m) < 0.1, planned_y_m
        else:
            first = detour.index(True)
            assert first * 0.01 == pytest.approx(STUCK_DWELL_S) and all(detour[first:])
            # The side-step goal: SIDE_STEP_M to the right (-y) of the heading (+x), at the same height.
            np.testing.assert_allclose(nmpc._side_step_goal, [0.0, -SIDE_STEP_M, 1.5], atol=1e-9)
            # And the plan heads there: from hover, its end point is well to the right.
            assert float(np.mean(planned_y_m)) < -0.3, planned_y_m


def test_right_hand_detour_keeps_right_and_passes_behind_crossers() -> None:
    from flightstack.control.deadlock import DETOUR_M, right_hand_offset

    # Head-on along +x: shift to the right of the heading, i.e. -y in ENU, full strength when close.
    shift = right_hand_offset(np.zeros(3), np.array([1.0, 0, 0]), np.array([[0.8, 0.0, 0.0]]), np.array([0.8]))
    np.testing.assert_allclose(shift, [0.0, -DETOUR_M, 0.0], atol=1e-12)
    # The other vehicle, flying -x, shifts to +y: they pass each other.
    other = right_hand_offset(np.array([1.0, 0, 0]), np.array([-1.0, 0, 0]), np.zeros((1, 3)), np.array([0.8]))
    assert other[1] > 0.0
    # Behind the ego or far away: nothing.
    assert np.allclose(right_hand_offset(np.zeros(3), np.array([1.0, 0, 0]), np.array([[-1.0, 0, 0]]),
                                         np.array([0.8])), 0.0)
    assert np.allclose(right_hand_offset(np.zeros(3), np.array([1.0, 0, 0]), np.array([[5.0, 0, 0]]),
                                         np.array([0.8])), 0.0)
    # A crosser coming from the right (ahead, -y): the detour points backwards, behind its path.
    cross = right_hand_offset(np.zeros(3), np.array([1.0, 0, 0]), np.array([[1.0, -1.0, 0.0]]), np.array([0.8]))
    assert cross[0] < 0.0 and cross[1] < 0.0


def test_a_step_that_meets_the_speed_limit_is_corrected_not_rejected_forever() -> None:
    """Campaign scene N3-No0-bounds-s9 with the feature: a step that meets 1.5 m/s in the QP reaches 1.501 m/s along
    the rollout. Without the second-order correction every such step was rejected, the old plan was flown open loop
    and one vehicle fell to the floor (2 of 3 goals, 243 infeasible steps); with it all three get home."""
    from flightstack.sim.campaign_runs import GRIDS, execute_run

    overrides = {"relative_velocity": "exact", "deadlock": "detect", "barrier_margin_m": 0.05}
    spec = next(s for s in GRIDS["paper"].runs(overrides)
                if (s.n_vehicles, s.n_obstacles, s.detection, s.seed) == (3, 0, "bounds", 9))
    row = execute_run(spec)
    assert row["status"] == "ok", row.get("error")
    facts = {key: row[key] for key in ("goals_reached", "infeasible_steps", "violations", "status_counts")}
    assert row["goals_reached"] == 3 and row["infeasible_steps"] == 0 and row["violations"] == 0, facts
