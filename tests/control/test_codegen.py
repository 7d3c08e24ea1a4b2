"""The generated-code call path: every accepted form of input reaches the C function as CasADi itself reads it."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from flightstack.control.codegen import CodegenError, CompiledFunction, build_function

IN_SHAPES = [(3, 1), (1, 1), (2, 3)]
OUT_SHAPES = [(2, 1), (1, 1)]


def _make() -> ca.Function:
    a, s, m = ca.SX.sym("a", 3, 1), ca.SX.sym("s", 1, 1), ca.SX.sym("m", 2, 3)
    return ca.Function("cg_probe", [a, s, m], [ca.densify(s * (m @ a)), ca.densify(ca.sumsqr(m) + s)])


@pytest.fixture(scope="module")
def compiled(tmp_path_factory: pytest.TempPathFactory) -> CompiledFunction:
    cache = tmp_path_factory.mktemp("codegen-cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("FLIGHTSTACK_CACHE_DIR", str(cache))
        fn, info = build_function(_make, "cg_probe test", "cg_probe", IN_SHAPES, OUT_SHAPES)
    if info["backend"] != "c":
        pytest.skip("no C compiler on this machine")
    assert isinstance(fn, CompiledFunction)
    return fn


def _expected(a: np.ndarray, s: float, m: np.ndarray) -> list[np.ndarray]:
    return [np.asarray(r, dtype=float) for r in _make()(a.reshape(3, 1), s, m)]


def test_every_input_form_gives_casadis_result(compiled: CompiledFunction) -> None:
    rng = np.random.default_rng(4)
    a, s, m = rng.normal(size=3), 0.7, rng.normal(size=(2, 3))
    want = _expected(a, s, m)
    forms = [
        (a.reshape(3, 1), np.array([[s]]), m),  # exact shapes
        (a, s, m),  # a vector into a column, a Python float into a 1 x 1 input
        (a.tolist(), np.float64(s), m.T.reshape(-1).tolist()),  # lists (column-major), a NumPy scalar
        (a, np.array(s), np.asfortranarray(m)),  # a 0-d array, a Fortran-ordered matrix
    ]
    for inputs in forms:
        got = compiled(*inputs)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)


def test_a_new_call_overwrites_every_input(compiled: CompiledFunction) -> None:
    rng = np.random.default_rng(5)
    first = (rng.normal(size=3), 2.0, rng.normal(size=(2, 3)))
    second = (rng.normal(size=3), -1.5, rng.normal(size=(2, 3)))
    compiled(*first)
    got = [g.copy() for g in compiled(*second)]
    for g, w in zip(got, _expected(*second), strict=True):
        np.testing.assert_array_equal(g, w)


def test_wrong_inputs_are_refused(compiled: CompiledFunction) -> None:
    a, m = np.zeros(3), np.zeros((2, 3))
    with pytest.raises(CodegenError, match="2 inputs given, 3 expected"):
        compiled(a, 1.0)
    with pytest.raises(ValueError):
        compiled(np.zeros(4), 1.0, m)  # a vector of the wrong length
    with pytest.raises(ValueError):
        compiled(a, np.zeros(2), m)  # two numbers for a 1 x 1 input
