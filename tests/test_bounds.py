"""Tests of the detection-range bounds against a direct numerical reading of Definitions 2 and 3."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from flightstack.bounds import DetectionRangeBounds, detection_range_bounds, ecbf_roots, format_table

PAPER = {"alpha1": 36.0, "alpha2": 22.0, "a_max_m_s2": 2.0, "dt_s": 0.1}
V_MAX = 1.5
R_Q = 0.2
GRID_STEP_M = 1e-4


def _fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly uniform unit vectors, shape (n, 3)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + np.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _scanned_bounds(
    *,
    alpha1: float,
    alpha2: float,
    a_max_m_s2: float,
    v_rel_max_m_s: float,
    required_distance_m: float,
    r_max_m: float,
) -> tuple[float, float]:
    """Conservative and non-conservative bounds found by checking the Definitions on a 1e-4 m range grid.

    Independent of the closed form: the ECBF roots come from ``np.roots``; the infimum over the relative velocity is
    taken over sampled vectors ``v_rel`` with ``|v_rel| <= v_rel_max`` (through the paper's ``v~ = -|v_rel| e``),
    the infimum/supremum over the ego action over sampled accelerations in the ball of radius ``a_max``; ``h``,
    ``hdot`` and ``hddot`` use the vector formulas. A bound is the smallest grid range from which on every larger
    grid range satisfies the three conditions.
    """
    rng = np.random.default_rng(1234)
    p1 = float(np.min(-np.roots([1.0, alpha2, alpha1]).real))
    d = required_distance_m
    e = rng.normal(size=3)
    e /= np.linalg.norm(e)

    # Ego accelerations in the ball of radius a_max (directions x radii). With p = R e, the action term of hddot is
    # -2 p.a = -2 R (e.a): its inf/sup over the sampled ball are -2 R max(e.a) and -2 R min(e.a).
    acc = (_fibonacci_sphere(100_000)[:, None, :] * np.linspace(0.0, a_max_m_s2, 5)[None, :, None]).reshape(-1, 3)
    e_dot_a = acc @ e
    # Relative velocities with norm <= v_rel_max, random directions.
    dirs = rng.normal(size=(41, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    v_rel = dirs * np.linspace(0.0, v_rel_max_m_s, 41)[:, None]
    speeds = np.linalg.norm(v_rel, axis=1)

    r_grid = np.arange(GRID_STEP_M, r_max_m, GRID_STEP_M)
    p_rel = r_grid[:, None] * e[None, :]  # (n, 3)
    p_norm = np.linalg.norm(p_rel, axis=1)
    e_ij = p_rel / p_norm[:, None]
    h = p_norm**2 - d**2  # (n,)
    inf_v_g = np.full(r_grid.shape, np.inf)
    inf_v_nu1 = np.full(r_grid.shape, np.inf)
    for s in speeds:  # v~ = -|v_rel| e_ij for every sampled v_rel
        v_tilde = -s * e_ij  # (n, 3)
        hdot = 2.0 * np.einsum("nk,nk->n", p_rel, v_tilde)
        hddot_no_u = 2.0 * np.einsum("nk,nk->n", v_tilde, v_tilde)
        inf_v_g = np.minimum(inf_v_g, hddot_no_u + alpha2 * hdot + alpha1 * h)
        inf_v_nu1 = np.minimum(inf_v_nu1, hdot + p1 * h)
    cond_ii = inf_v_nu1 >= 0.0
    cond_iii = h >= 0.0
    ok_cons = (inf_v_g - 2.0 * r_grid * e_dot_a.max() >= 0.0) & cond_ii & cond_iii
    ok_ncons = (inf_v_g - 2.0 * r_grid * e_dot_a.min() >= 0.0) & cond_ii & cond_iii

    def first_of_last_run(ok: np.ndarray) -> float:
        assert ok[-1000:].all(), "grid too short"
        bad = np.flatnonzero(~ok)
        return float(r_grid[bad[-1] + 1]) if bad.size else float(r_grid[0])

    return first_of_last_run(ok_cons), first_of_last_run(ok_ncons)


CASES = [
    pytest.param(36.0, 22.0, 2.0, 3.0, 0.8, id="paper-quadrotors"),
    pytest.param(36.0, 22.0, 2.0, 1.5, 1.4, id="paper-obstacle-1m"),
    pytest.param(36.0, 22.0, 2.0, 1.5, 0.55, id="paper-lab-obstacle"),
    pytest.param(36.0, 22.0, 2.0, 0.0, 0.8, id="no-relative-speed"),
    pytest.param(36.0, 22.0, 0.0, 3.0, 0.8, id="no-acceleration"),
    pytest.param(36.0, 12.0, 4.0, 2.0, 0.6, id="repeated-root"),
    pytest.param(10.0, 12.0, 6.0, 5.0, 0.5, id="far-apart-roots"),
    pytest.param(36.0, 22.0, 8.0, 6.0, 0.8, id="fast"),
    pytest.param(36.0, 22.0, 110.0, 5.0, 0.8, id="ncons-discriminant-negative"),
]


@pytest.mark.parametrize(("alpha1", "alpha2", "a_max", "v_rel", "dist"), CASES)
def test_closed_form_matches_definitions(alpha1: float, alpha2: float, a_max: float, v_rel: float, dist: float):
    result = detection_range_bounds(
        alpha1=alpha1, alpha2=alpha2, a_max_m_s2=a_max, v_rel_max_m_s=v_rel, required_distance_m=dist, dt_s=0.1
    )
    cons, ncons = _scanned_bounds(
        alpha1=alpha1,
        alpha2=alpha2,
        a_max_m_s2=a_max,
        v_rel_max_m_s=v_rel,
        required_distance_m=dist,
        r_max_m=1.5 * result.conservative_m + 1.0,  # only the extent of the scan comes from the closed form
    )
    assert result.conservative_m == pytest.approx(cons, abs=1e-3)
    assert result.non_conservative_m == pytest.approx(ncons, abs=1e-3)
    assert all(np.isfinite(list(result.as_dict().values())))
    assert result.non_conservative_m >= dist
    assert result.conservative_m >= dist


def test_negative_discriminant_contributes_nothing():
    # Condition (i) of the non-conservative bound holds for every R here (its discriminant is negative) ...
    alpha1, alpha2, a_max, v, d = 36.0, 22.0, 110.0, 5.0, 0.8
    disc = (2.0 * (a_max - alpha2 * v)) ** 2 - 4.0 * alpha1 * (2.0 * v**2 - alpha1 * d**2)
    assert disc < 0.0
    result = detection_range_bounds(
        alpha1=alpha1, alpha2=alpha2, a_max_m_s2=a_max, v_rel_max_m_s=v, required_distance_m=d, dt_s=0.1
    )
    # ... so the bound is the one of condition (ii), (v + sqrt(v^2 + p1^2 d^2)) / p1.
    p1 = min(ecbf_roots(alpha1, alpha2))
    assert result.non_conservative_m == pytest.approx((v + np.sqrt(v**2 + (p1 * d) ** 2)) / p1, rel=1e-12)


def test_ecbf_roots():
    p1, p2 = ecbf_roots(36.0, 22.0)
    assert p1 <= p2
    assert p1 + p2 == pytest.approx(22.0)
    assert p1 * p2 == pytest.approx(36.0)
    assert p1 == pytest.approx(11.0 - np.sqrt(85.0))
    assert ecbf_roots(36.0, 12.0) == pytest.approx((6.0, 6.0))
    with pytest.raises(ValueError, match="complex"):
        ecbf_roots(36.0, 11.0)
    for bad in [(0.0, 22.0), (36.0, -22.0), (float("nan"), 22.0), (-1.0, 22.0)]:
        with pytest.raises(ValueError):
            ecbf_roots(*bad)


def _paper(v_rel: float, dist: float) -> DetectionRangeBounds:
    return detection_range_bounds(**PAPER, v_rel_max_m_s=v_rel, required_distance_m=dist)


def test_paper_quadrotor_bound():
    result = _paper(2.0 * V_MAX, 0.4 + 2 * R_Q)
    assert result.non_conservative_m == pytest.approx(3.60, abs=0.006)  # 3.5945 m, printed 3.60 m
    assert round(result.non_conservative_discrete_m, 1) == 3.9
    assert result.non_conservative_discrete_m == pytest.approx(result.non_conservative_m + 2 * 0.1 * V_MAX)
    assert result.conservative_m == pytest.approx(3.8145, abs=1e-4)


def test_paper_obstacle_bounds():
    big = _paper(V_MAX, 0.2 + R_Q + 1.0)
    assert round(big.non_conservative_m, 2) == 2.48
    assert round(big.non_conservative_discrete_m, 2) == 2.63
    # Documented discrepancy: the paper prints 1.7 -> 1.85 m for r_o = 0.15 m.
    lab = _paper(V_MAX, 0.2 + R_Q + 0.15)
    assert lab.non_conservative_m == pytest.approx(1.8486, abs=1e-4)
    assert lab.non_conservative_discrete_m == pytest.approx(1.9986, abs=1e-4)


def test_monotonicity_and_ordering():
    speeds = np.linspace(0.0, 6.0, 61)
    accels = np.linspace(0.0, 30.0, 61)
    by_speed = [_paper(v, 0.8) for v in speeds]
    by_accel = [
        detection_range_bounds(
            alpha1=36.0, alpha2=22.0, a_max_m_s2=a, v_rel_max_m_s=3.0, required_distance_m=0.8, dt_s=0.1
        )
        for a in accels
    ]
    for series in (by_speed, by_accel):
        for b in series:
            assert b.conservative_m >= b.non_conservative_m
            assert b.conservative_discrete_m >= b.non_conservative_discrete_m
    cons_v = np.array([b.conservative_m for b in by_speed])
    ncons_v = np.array([b.non_conservative_m for b in by_speed])
    assert np.all(np.diff(cons_v) > 0.0)
    assert np.all(np.diff(ncons_v) > 0.0)
    cons_a = np.array([b.conservative_m for b in by_accel])
    ncons_a = np.array([b.non_conservative_m for b in by_accel])
    assert np.all(np.diff(cons_a) > 0.0)
    assert np.all(np.diff(ncons_a) <= 0.0)
    assert ncons_a[0] > ncons_a[-1]
    # Larger required distance, larger bounds.
    dists = np.linspace(0.3, 2.0, 18)
    assert np.all(np.diff([_paper(3.0, d).non_conservative_m for d in dists]) > 0.0)


@pytest.mark.parametrize("dt", [0.0, 0.01, 0.1, 0.5])
@pytest.mark.parametrize("v_rel", [0.0, 1.5, 3.0])
def test_discrete_adds_one_step(dt: float, v_rel: float):
    result = detection_range_bounds(**{**PAPER, "dt_s": dt}, v_rel_max_m_s=v_rel, required_distance_m=0.8)
    assert result.conservative_discrete_m == pytest.approx(result.conservative_m + dt * v_rel, abs=1e-12)
    assert result.non_conservative_discrete_m == pytest.approx(result.non_conservative_m + dt * v_rel, abs=1e-12)


def test_zero_speed_bound_is_required_distance():
    result = _paper(0.0, 0.8)
    assert result.non_conservative_m == pytest.approx(0.8)


def test_as_dict():
    result = _paper(3.0, 0.8)
    d = result.as_dict()
    assert list(d) == ["conservative_m", "non_conservative_m", "conservative_discrete_m", "non_conservative_discrete_m"]
    assert d["conservative_m"] == result.conservative_m
    assert all(isinstance(x, float) for x in d.values())


@pytest.mark.parametrize(
    "override",
    [
        {"a_max_m_s2": -1.0},
        {"v_rel_max_m_s": -0.1},
        {"required_distance_m": 0.0},
        {"dt_s": -0.1},
        {"v_rel_max_m_s": float("inf")},
        {"alpha2": 10.0},
    ],
)
def test_invalid_arguments(override: dict):
    kwargs = {**PAPER, "v_rel_max_m_s": 3.0, "required_distance_m": 0.8, **override}
    with pytest.raises(ValueError):
        detection_range_bounds(**kwargs)


def test_format_table():
    result = _paper(3.0, 0.8)
    text = format_table(result, static=False, v_rel_max_m_s=3.0, required_distance_m=0.8)
    assert "quadrotor to quadrotor" in text
    assert "3.595" in text and "3.895" in text and "3.814" in text and "4.114" in text
    assert "0.800 m" in text and "3.000 m/s" in text
    static = format_table(_paper(1.5, 0.6), static=True, v_rel_max_m_s=1.5, required_distance_m=0.6)
    assert "static obstacle" in static


# --- the CLI subcommand -------------------------------------------------------------------------------------------

_HAS_CONFIG = importlib.util.find_spec("flightstack.config") is not None
needs_cli = pytest.mark.skipif(not _HAS_CONFIG, reason="flightstack.config (imported by flightstack.cli) not present")


@needs_cli
def test_cli_json(capsys: pytest.CaptureFixture[str]):
    from flightstack.cli import main

    assert main(["bounds", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {
        "conservative_m",
        "non_conservative_m",
        "conservative_discrete_m",
        "non_conservative_discrete_m",
    }
    expected = _paper(2.0 * V_MAX, 0.8).as_dict()
    assert out == pytest.approx(expected)
    assert round(out["non_conservative_discrete_m"], 1) == 3.9


@needs_cli
def test_cli_static_json(capsys: pytest.CaptureFixture[str]):
    from flightstack.cli import main

    assert main(["bounds", "--static", "--radius-other", "1.0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == pytest.approx(_paper(V_MAX, 1.4).as_dict())
    assert round(out["non_conservative_discrete_m"], 2) == 2.63


@needs_cli
def test_cli_table(capsys: pytest.CaptureFixture[str]):
    from flightstack.cli import main

    assert main(["bounds", "--static"]) == 0
    text = capsys.readouterr().out
    assert "static obstacle" in text
    assert "non-conservative" in text
    expected = _paper(V_MAX, 0.6)
    assert f"{expected.non_conservative_m:.3f}" in text
    assert f"{expected.conservative_discrete_m:.3f}" in text
