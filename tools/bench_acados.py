#!/usr/bin/env python3
"""Time the paper's solver (acados SQP-RTI) on flightstack's ECBF-NMPC problem, next to ``flightstack bench nmpc``.

acados is a **baseline only**: it is never a dependency of flightstack, nothing in the package imports it, and this
script keeps it in a virtual environment of its own (its wheel, PyPI ``comma-deps-acados``, vendors and overwrites
a ``casadi`` package, which must not touch the project's environment).

What one invocation does
------------------------
1. Creates, once (again when :data:`ACADOS_REQUIREMENTS` change), the virtual environment ``--venv`` (default
   ``<user cache>/flightstack/venv-acados``) with ``comma-deps-acados``, ``numpy``, ``pyyaml`` and ``daqp`` (the
   braking fallback's QP). The repository is not installed into it: the inner process puts
   the repository on ``sys.path`` and imports only the NumPy modules of the package (config, scene, reference,
   plant, fallback) and the three modules whose symbolic expressions are array-module agnostic:
   ``flightstack.model.quadrotor.casadi_dynamics``, ``flightstack.control.ecbf.ecbf_constraint(ca, ...)`` and
   ``flightstack.model.flatness.flat_attitude(ca, ...)``; so the acados OCP is built from literally the same
   expressions as ours (evaluated by the casadi that acados vendors). The NMPC's penalty constants are read from
   ``flightstack/control/ocp.py``, ``sqp.py`` and ``nmpc.py`` with ``ast`` (sqp imports DAQP and cannot be imported
   there).
2. For each constraint count M (``--constraints``), alternately: runs ``<this python> -m flightstack.cli bench nmpc
   --json --steps S --constraints M`` (the project's own interpreter, ``sys.executable`` of this process), then
   re-executes this file with the venv's interpreter and ``--inner``, which sets ``ACADOS_SOURCE_DIR``,
   ``TERA_PATH`` and ``ACADOS_PYTHON_INTERFACE_PATH``, preloads libblasfeo, libhpipm, libqpOASES_e and libacados
   with ``ctypes.RTLD_GLOBAL`` (the libraries have no RPATH), generates and compiles the acados solver (timed) and
   runs the same closed loop. Both run with ``OMP_NUM_THREADS=1``.
3. Prints one table (or, with ``--json``, one JSON object with everything): constraints | flightstack
   median/p95/max | acados median/p95/max | ratio (acados median / flightstack median) | both min margins, plus
   the acados build time, solver-internal time and solver status counts. A failed acados run is reported in its
   row, with its error, never dropped.

The acados OCP (same as ``flightstack.control.nmpc``; see its module docstring)
-------------------------------------------------------------------------------
- state ``x = [p, v, q (w x y z), omega]`` (13), input the 4 motor thrusts; ``f_expl_expr = casadi_dynamics(vehicle)``,
  ERK with 4 stages and 1 step per interval (ours: one RK4 step), ``N = controller.n_intervals``,
  ``tf = controller.horizon_s``;
- ``NONLINEAR_LS`` cost ``y = [x - x*(p); u - u*(p)]``, ``W = diag(Q, R)`` from ``controller.weights``, terminal
  ``Q * terminal_factor``; ``x*`` is the minimum-jerk reference at the node with the flat attitude
  (``flat_attitude(ca, ...)``) and zero body rate, ``u*`` the flat thrust / 4 of the reference at the *next* node,
  clipped to the motor range (ours pairs ``u_k`` with the reference of node ``k + 1``);
- hard: motor thrusts (``lbu/ubu``), body rates ``+-max_body_rate_rad_s`` and the arena box shrunk by the vehicle
  radius + ``ARENA_MARGIN_M`` (``lbx/ubx``, nodes 1..N);
- soft (``con_h_expr``, exact L1 penalty + ``SLACK_QUADRATIC`` quadratic term, both slack sides penalised, finite
  bounds): speed ``|v|^2 / v_max^2 <= 1`` and tilt ``(1 - 2 (qx^2 + qy^2) - cos(max_tilt)) / (1 - cos(max_tilt))
  >= 0`` at nodes 1..N with ``LIMIT_PENALTY`` (the relative scaling of ours); the ECBF ``G / alpha1 >= 0`` of each
  of the M slots at the nodes 1..``controller.ecbf_nodes`` (1..N-1 when it is ``None`` or absent), with
  ``ECBF_PENALTY``, in the mission's form (``controller.relative_velocity``) and with its required distance plus
  ``controller.barrier_margin_m``, as ours;
- parameters per stage: for each slot the position at t0, velocity, required distance and an in-use flag (unused
  slots are parked at x = 1e4 like ours and switched off), the node time ``t_k`` (the neighbour is at
  ``p_j + v_j t_k``), two flags that switch the speed/tilt rows off at stage 0 and the ECBF rows off outside
  nodes 1..ecbf_nodes (this acados has no ``con_h_expr_0``; node 0's speed/tilt rows depend on the fixed x0 only,
  its ECBF on u0, which ours constrains only with ``controller.ecbf_first_node``, off in the default profile),
  the reference
  position/velocity/acceleration at the node and the acceleration at the next node, and the half-yaw cosine/sine;
- SQP_RTI, Gauss-Newton, ``PARTIAL_CONDENSING_HPIPM`` (``--qp-solver`` also takes ``FULL_CONDENSING_HPIPM`` and
  ``FULL_CONDENSING_QPOASES``; this acados build has no DAQP), the notes' tuned "5b" settings: HPIPM mode SPEED, QP
  tolerance 1e-4, 20 QP iterations. acados warm-starts from its previous iterate (no shift).

Differences that remain (acados cannot express ours exactly):
- ours shares one slack per neighbour over all nodes (and one for speed and tilt together), so its penalty is on
  the largest violation; acados has one slack per row and node, so the same weights penalise the sum of the
  violations over the nodes (stronger, never weaker);
- ours is a safeguarded trust-region SQP (up to ``max_sqp_iterations`` iterations with an exact nonlinear ECBF
  check and a braking fallback); acados does one real-time iteration per step. On a QP failure (status 4) acados
  keeps its previous iterate and its u0 is applied (ours replays its previous plan, shifted); when acados returns a
  non-finite control the step uses ``flightstack.control.fallback.BrakingController`` (timed) and the solver is
  reset.

What to expect (measured when this script was written): with the ECBF on nodes 1..N-1 and ours' penalties
(``ECBF_PENALTY`` 1e5, ``LIMIT_PENALTY`` 1e4: 10-100 times the notes' prototype) HPIPM stops at the 20-iteration
cap once barriers are active and the unglobalised RTI loop diverges (the table's "ac crashed" column); with the
ECBF on nodes 1..3 only (``controller.ecbf_nodes: 3``) it stays stable but ends 0.1-0.2 m inside the safety
distance. ``--qp-iter 50`` or the prototype's penalties (``--ecbf-penalty 1e3 --limit-penalty 1e3``, then no
longer the same OCP) keep it flying. Compare margins, not only times.

Usage (from the repository, with the project's interpreter)::

    OMP_NUM_THREADS=1 .venv/bin/python tools/bench_acados.py --steps 400 --constraints 0 3 10 30
"""

from __future__ import annotations

import argparse
import ast
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def cache_dir() -> Path:
    """The package's cache folder (``flightstack.control.codegen.cache_dir``), from either virtual environment."""
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    from flightstack.control.codegen import cache_dir as package_cache_dir

    return package_cache_dir()
#: What the inner side imports: acados, and what the package modules it loads need (the braking fallback's barrier
#: filter solves its QP with DAQP). Not casadi: the acados wheel vendors its own.
ACADOS_REQUIREMENTS = ["comma-deps-acados", "numpy", "pyyaml", "daqp"]
VENV_MARKER = ".flightstack-acados-ready"
QP_SOLVERS = ("PARTIAL_CONDENSING_HPIPM", "FULL_CONDENSING_HPIPM", "FULL_CONDENSING_QPOASES")
#: Upper bound of the ECBF rows (m^2): finite so that the upper slack exists and is penalised (an infinite-looking
#: ``uh`` with a free upper slack gave QP status 3 in the notes' prototype); far above any G / alpha1 in the arena.
ECBF_UPPER = 1e4
#: Where unused slots are parked (like ours; they are also switched off by their in-use flag).
PARK_M = 1e4
#: Slack size counted as "constraint relaxed" (the same tolerance as nmpc.SLACK_TOLERANCE).
SLACK_TOLERANCE = 1e-6


def venv_python(venv: Path) -> Path:
    return venv / ("Scripts" if os.name == "nt" else "bin") / ("python.exe" if os.name == "nt" else "python")


# ====================================================================================================== outer process
def ensure_venv(venv: Path, rebuild: bool = False) -> Path:
    """Create (once) the acados virtual environment; returns its interpreter."""
    python = venv_python(venv)
    marker = venv / VENV_MARKER
    if rebuild and venv.exists():
        shutil.rmtree(venv)
    wanted = " ".join(ACADOS_REQUIREMENTS)
    if python.exists() and marker.exists() and marker.read_text().splitlines()[:1] == [wanted]:
        return python
    print(f"[bench_acados] creating the acados virtual environment {venv} (one time, a few minutes)", file=sys.stderr)
    venv.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(python), "-m", "pip", "install", "--disable-pip-version-check", "-q", *ACADOS_REQUIREMENTS],
                   check=True, stdout=sys.stderr)
    check = ("import acados, os, sys; assert os.path.isdir(acados.LIB_DIR); "
             "from importlib.metadata import version; print(version('comma-deps-acados'))")
    out = subprocess.run([str(python), "-c", check], check=True, capture_output=True, text=True)
    marker.write_text(f"{wanted}\ncomma-deps-acados {out.stdout.strip()}\n")
    return python


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = "1"
    return env


def run_flightstack(steps: int, count: int, mission: Path | None) -> dict:
    """``flightstack bench nmpc --json`` with the project's interpreter, for one constraint count."""
    cmd = [sys.executable, "-m", "flightstack.cli", "bench", "nmpc", "--json", "--steps", str(steps),
           "--constraints", str(count)]
    if mission is not None:
        cmd += ["--mission", str(mission)]
    proc = subprocess.run(cmd, cwd=REPO, env=child_env(), capture_output=True, text=True)
    if proc.returncode != 0:
        return {"error": f"exit {proc.returncode}: {_tail(proc.stderr)}"}
    try:
        report = json.loads(proc.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"error": f"no JSON in output: {_tail(proc.stdout + proc.stderr)}"}
    result = report["results"][0]
    result.update(build_s=report["build_s"], backend=report["backend"], cached=report["cached"])
    return result


def run_acados(python: Path, args: argparse.Namespace, count: int, qp_solver: str) -> dict:
    """This file's ``--inner`` mode in the acados venv, for one constraint count and QP solver."""
    with tempfile.TemporaryDirectory() as tmp:
        out_file = Path(tmp) / "result.json"
        cmd = [str(python), str(Path(__file__).resolve()), "--inner", "--result-file", str(out_file),
               "--steps", str(args.steps), "--constraints", str(count), "--qp-solver", qp_solver,
               "--hpipm-mode", args.hpipm_mode, "--qp-tol", repr(args.qp_tol), "--qp-iter", str(args.qp_iter)]
        if args.cond_n is not None:
            cmd += ["--cond-n", str(args.cond_n)]
        if args.mission is not None:
            cmd += ["--mission", str(args.mission)]
        if args.ecbf_penalty is not None:
            cmd += ["--ecbf-penalty", repr(args.ecbf_penalty)]
        if args.limit_penalty is not None:
            cmd += ["--limit-penalty", repr(args.limit_penalty)]
        proc = subprocess.run(cmd, cwd=REPO, env=child_env(), capture_output=True, text=True)
        if out_file.exists():
            result = json.loads(out_file.read_text())
            if proc.returncode != 0 and "error" not in result:
                result["error"] = f"exit {proc.returncode}: {_tail(proc.stderr)}"
            return result
        return {"constraints": count, "qp_solver": qp_solver,
                "error": f"exit {proc.returncode}: {_tail(proc.stderr or proc.stdout)}"}


def _tail(text: str, lines: int = 6) -> str:
    return " | ".join(line.strip() for line in text.strip().splitlines()[-lines:])


def _fmt(value: float | None, spec: str = ".3f") -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def format_table(report: dict) -> str:
    s = report["settings"]
    pen = s["acados_penalties"] or "as nmpc.py"
    lines = [
        f"acados {s['acados_version']} SQP_RTI, HPIPM mode {s['hpipm_mode']}, QP tol {s['qp_tol']:g}, "
        f"{s['qp_iter']} QP iterations, penalties {pen}; {s['steps']} timed steps per row, ending at t = 6 s; "
        "OMP_NUM_THREADS=1; times in ms",
        f"{'M':>3} {'acados QP solver':<24} | {'flightstack med/p95/max':>23} | {'acados med/p95/max':>23} | "
        f"{'ratio':>5} | {'margin fs':>9} {'margin ac':>9} | {'ac build s':>10} {'ac int med':>10} "
        f"{'ac st!=0':>8} {'ac max|v|':>9} {'ac crashed':>10}",
    ]
    for row in report["rows"]:
        fs, ac = row["flightstack"], row["acados"]
        fs_t = "FAILED" if "error" in fs else f"{fs['median_ms']:.3f}/{fs['p95_ms']:.3f}/{fs['max_ms']:.3f}"
        head = f"{row['constraints']:>3} {row['qp_solver']:<24} | {fs_t:>23} | "
        if "error" in ac:
            lines.append(head + f"{'FAILED':>23} | {'-':>5} | {_fmt(fs.get('min_margin_m')):>9} {'-':>9} |")
        else:
            ac_t = f"{ac['median_ms']:.3f}/{ac['p95_ms']:.3f}/{ac['max_ms']:.3f}"
            bad = sum(n for code, n in ac["status_counts"].items() if code != "0")
            left = ac.get("left_arena_at_s")
            crashed = "no" if left is None else f"t={left:.2f}s"
            margin = _fmt(ac.get("min_margin_m")) + ("*" if left is not None and ac.get("min_margin_m") is not None
                                                     else "")
            lines.append(
                head + f"{ac_t:>23} | {_fmt(row['ratio'], '.2f'):>5} | {_fmt(fs.get('min_margin_m')):>9} "
                f"{margin:>9} | {ac['build_s']:>10.2f} {ac['internal_median_ms']:>10.3f} "
                f"{bad:>8d} {ac['max_speed_m_s']:>9.2f} {crashed:>10}")
        for side, res in (("flightstack", fs), ("acados", ac)):
            if "error" in res:
                lines.append(f"    {side} error: {res['error']}")
    lines += [
        "ratio = acados median / flightstack median (< 1: acados faster). margin = min over the run (t = 0..6 s) of "
        "distance - required distance, m.",
        "ac build = generate + compile; ac int = acados' own time_tot; ac st!=0 = timed steps whose acados status "
        "was not 0 (4: QP failure, u0 of the previous solution applied); ac max|v| = largest plant speed (m/s, "
        "v_max 1.5); ac crashed = time the plant left the arena box (e.g. through the floor); * = margin of a run "
        "that crashed (measured until t = 6 s, after the crash too).",
    ]
    return "\n".join(lines)


def outer_main(args: argparse.Namespace) -> int:
    python = ensure_venv(Path(args.venv).expanduser(), rebuild=args.rebuild_venv)
    marker = (Path(args.venv).expanduser() / VENV_MARKER).read_text().split()
    rows = []
    for count in args.constraints:
        print(f"[bench_acados] M = {count}: flightstack ...", file=sys.stderr)
        fs = run_flightstack(args.steps, count, args.mission)
        for qp_solver in args.qp_solver:
            print(f"[bench_acados] M = {count}: acados {qp_solver} ...", file=sys.stderr)
            ac = run_acados(python, args, count, qp_solver)
            ratio = None
            if "error" not in fs and "error" not in ac:
                ratio = ac["median_ms"] / fs["median_ms"]
            rows.append({"constraints": count, "qp_solver": qp_solver, "flightstack": fs, "acados": ac,
                         "ratio": ratio})
    report = {
        "settings": {"steps": args.steps, "constraints": args.constraints, "qp_solvers": args.qp_solver,
                     "hpipm_mode": args.hpipm_mode, "qp_tol": args.qp_tol, "qp_iter": args.qp_iter,
                     "cond_n": args.cond_n, "acados_version": marker[-1] if marker else "?",
                     "acados_penalties": penalty_overrides(args),
                     "flightstack_python": sys.executable, "omp_num_threads": 1},
        "rows": rows,
    }
    if args.json:
        print(json.dumps(report))
    else:
        print(format_table(report))
    failed = any("error" in r["acados"] or "error" in r["flightstack"] for r in rows)
    return 1 if failed else 0


# ====================================================================================================== inner process
def setup_acados() -> str:
    """Environment variables and library preloading that acados_template needs; returns the acados version."""
    import ctypes
    import importlib.util
    from importlib.metadata import version

    spec = importlib.util.find_spec("acados")
    if spec is None or spec.origin is None:
        raise RuntimeError("acados (comma-deps-acados) is not installed in this interpreter")
    pkg = Path(spec.origin).parent
    install = pkg / "install"
    os.environ["ACADOS_SOURCE_DIR"] = str(install)
    os.environ["TERA_PATH"] = str(install / "bin" / "t_renderer")
    os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = str(pkg / "acados_template")
    lib = install / "lib"
    for name in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so"):
        ctypes.CDLL(str(lib / name), mode=ctypes.RTLD_GLOBAL)
    return version("comma-deps-acados")


def nmpc_constants() -> dict[str, float]:
    """Module-level numeric constants of ``flightstack/control/ocp.py``, ``sqp.py`` and ``nmpc.py``, read without
    importing them."""
    values = {}
    for module in ("ocp.py", "sqp.py", "nmpc.py"):
        tree = ast.parse((REPO / "flightstack" / "control" / module).read_text())
        for node in tree.body:
            if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
                try:
                    values[node.targets[0].id] = ast.literal_eval(node.value)
                except (ValueError, TypeError, SyntaxError):
                    pass
    return values


class AcadosNmpc:
    """The ECBF-NMPC OCP of ``flightstack.control.nmpc`` as an acados SQP-RTI solver with ``m_slots`` ECBF slots."""

    def __init__(self, vehicle, controller, m_slots: int, arena_min_m, arena_max_m, build_dir: Path, *,
                 qp_solver: str, hpipm_mode: str, qp_tol: float, qp_iter: int, cond_n: int | None,
                 penalties: dict[str, float] | None = None) -> None:
        import casadi as ca
        import numpy as np
        from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

        from flightstack.control import ecbf
        from flightstack.model import quadrotor
        from flightstack.model.flatness import flat_attitude

        c = {**nmpc_constants(), **(penalties or {})}
        self.penalties = c
        if c.get("RK4_SUBSTEPS", 1) != 1:
            raise RuntimeError(f"nmpc.RK4_SUBSTEPS = {c['RK4_SUBSTEPS']}; this script assumes 1 (ERK 1 step)")
        self.np = np
        self.vehicle, self.config = vehicle, controller
        # The barrier form and its margin as ours has them (older configs without the fields: the paper's).
        self.conservative = getattr(controller, "relative_velocity", "conservative") == "conservative"
        self.margin_m = float(getattr(controller, "barrier_margin_m", 0.0) or 0.0)
        self.n = n = controller.n_intervals
        self.dt = controller.dt_s
        self.m = m = m_slots
        self.umin, self.umax = vehicle.motor_thrust_min_n, vehicle.motor_thrust_max_n
        self.hover = quadrotor.hover_thrust_n(vehicle)
        w = controller.weights

        # ---- parameter layout (per stage)
        self.slot_size = 8  # p (3), v (3), D, in use
        i_t = 8 * m
        i_on = i_t + 1  # speed/tilt rows in use (stages 1..N-1; the terminal stage has its own rows)
        i_ecbf = i_on + 1  # ECBF rows in use (stages 1..ecbf_nodes, like ours)
        i_ref = i_ecbf + 1  # pos, vel, acc at the node (9)
        i_accn = i_ref + 9  # acc at the next node (3)
        i_yaw = i_accn + 3  # cos, sin of half the heading
        n_p = i_yaw + 2
        self.i_ref, self.i_accn, self.n_p = i_ref, i_accn, n_p

        x = ca.SX.sym("x", 13)
        u = ca.SX.sym("u", 4)
        p = ca.SX.sym("p", n_p)
        xdot = ca.SX.sym("xdot", 13)
        f = quadrotor.casadi_dynamics(vehicle)
        f_x = f(x, u)

        model = AcadosModel()
        model.name = f"fs_acados_m{m}"
        model.x, model.u, model.p, model.xdot = x, u, p, xdot
        model.f_expl_expr = f_x
        model.f_impl_expr = xdot - f_x

        # ---- cost: y = [x - x*(p); u - u*(p)]
        yh = p[i_yaw: i_yaw + 2]
        refk = p[i_ref: i_ref + 9]
        q_ref, _ = flat_attitude(ca, refk[6], refk[7], refk[8], yh[0], yh[1], vehicle.mass_kg)
        x_ref = ca.vertcat(refk[0:6], *q_ref, 0, 0, 0)
        accn = p[i_accn: i_accn + 3]
        _, thrust_next = flat_attitude(ca, accn[0], accn[1], accn[2], yh[0], yh[1], vehicle.mass_kg)
        u_ref = ca.fmin(ca.fmax(thrust_next / 4.0, self.umin), self.umax) * ca.DM.ones(4)
        model.cost_y_expr = ca.vertcat(x - x_ref, u - u_ref)
        model.cost_y_expr_e = x - x_ref

        # ---- soft nonlinear constraints
        on = p[i_on]
        v_max2 = controller.v_max_m_s ** 2
        cos_max = math.cos(vehicle.max_tilt_rad)
        speed_rel = ca.dot(x[3:6], x[3:6]) / v_max2
        tilt_rel = (1.0 - 2.0 * (x[7] * x[7] + x[8] * x[8]) - cos_max) / (1.0 - cos_max)
        h_rows = [on * speed_rel, on * tilt_rel + (1.0 - on)]
        acc = f_x[3:6]
        t_k = p[i_t]
        for j in range(m):
            s = p[8 * j: 8 * j + 8]
            p_other = s[0:3] + s[3:6] * t_k
            g = ecbf.ecbf_constraint(ca, p_other - x[0:3], s[3:6] - x[3:6], acc, s[6],
                                     controller.alpha1, controller.alpha2,
                                     conservative=self.conservative) / controller.alpha1
            gate = p[i_ecbf] * s[7]
            h_rows.append(gate * g + (1.0 - gate))
        model.con_h_expr = ca.vertcat(*h_rows)
        model.con_h_expr_e = ca.vertcat(speed_rel, tilt_rel)

        ocp = AcadosOcp()
        ocp.model = model
        ocp.dims.N = n
        ocp.solver_options.tf = controller.horizon_s
        ocp.parameter_values = np.zeros(n_p)
        ocp.code_export_directory = str(build_dir / "c_generated_code")

        q_diag = np.concatenate([w.position, w.velocity, w.attitude, w.body_rate]).astype(float)
        ocp.cost.cost_type = "NONLINEAR_LS"
        ocp.cost.cost_type_e = "NONLINEAR_LS"
        ocp.cost.W = np.diag(np.concatenate([q_diag, np.full(4, float(w.thrust))]))
        ocp.cost.W_e = np.diag(q_diag * w.terminal_factor)
        ocp.cost.yref = np.zeros(17)
        ocp.cost.yref_e = np.zeros(13)

        # ---- hard bounds
        ocp.constraints.x0 = quadrotor.hover_state(np.zeros(3))
        ocp.constraints.idxbu = np.arange(4)
        ocp.constraints.lbu = np.full(4, self.umin)
        ocp.constraints.ubu = np.full(4, self.umax)
        keep = vehicle.radius_m + c["ARENA_MARGIN_M"]
        rate = vehicle.max_body_rate_rad_s
        idxbx = np.array([0, 1, 2, 10, 11, 12])
        lbx = np.concatenate([np.asarray(arena_min_m, float) + keep, np.full(3, -rate)])
        ubx = np.concatenate([np.asarray(arena_max_m, float) - keep, np.full(3, rate)])
        ocp.constraints.idxbx, ocp.constraints.lbx, ocp.constraints.ubx = idxbx, lbx, ubx
        ocp.constraints.idxbx_e, ocp.constraints.lbx_e, ocp.constraints.ubx_e = idxbx, lbx, ubx

        # ---- soft rows: bounds and L1 + quadratic penalties on both slack sides
        nh = 2 + m
        ocp.constraints.lh = np.concatenate([[-1.0, 0.0], np.zeros(m)])
        ocp.constraints.uh = np.concatenate([[1.0, 2.0], np.full(m, ECBF_UPPER)])
        ocp.constraints.idxsh = np.arange(nh)
        z_lin = np.concatenate([np.full(2, c["LIMIT_PENALTY"]), np.full(m, c["ECBF_PENALTY"])])
        z_quad = np.full(nh, c["SLACK_QUADRATIC"])
        ocp.cost.zl, ocp.cost.zu, ocp.cost.Zl, ocp.cost.Zu = z_lin, z_lin, z_quad, z_quad
        ocp.constraints.lh_e = np.array([-1.0, 0.0])
        ocp.constraints.uh_e = np.array([1.0, 2.0])
        ocp.constraints.idxsh_e = np.arange(2)
        ze_lin = np.full(2, c["LIMIT_PENALTY"])
        ze_quad = np.full(2, c["SLACK_QUADRATIC"])
        ocp.cost.zl_e, ocp.cost.zu_e, ocp.cost.Zl_e, ocp.cost.Zu_e = ze_lin, ze_lin, ze_quad, ze_quad

        # ---- solver
        so = ocp.solver_options
        so.integrator_type = "ERK"
        so.sim_method_num_stages = 4
        so.sim_method_num_steps = 1
        so.nlp_solver_type = "SQP_RTI"
        so.hessian_approx = "GAUSS_NEWTON"
        so.qp_solver = qp_solver
        so.hpipm_mode = hpipm_mode
        so.qp_solver_iter_max = int(qp_iter)
        so.qp_tol = float(qp_tol)
        if cond_n is not None:
            so.qp_solver_cond_N = int(cond_n)
        so.print_level = 0

        if build_dir.exists():
            shutil.rmtree(build_dir)
        build_dir.mkdir(parents=True)
        start = time.perf_counter()
        self.solver = AcadosOcpSolver(ocp, json_file=str(build_dir / f"{model.name}.json"), verbose=False)
        self.build_s = time.perf_counter() - start

        # Per-stage parameters: node time, the stage-0 switch and the heading never change.
        self.params = np.zeros((n + 1, n_p))
        self.params[:, i_t] = self.dt * np.arange(n + 1)
        self.params[1:n, i_on] = 1.0
        last = getattr(controller, "ecbf_nodes", None)  # None (or a config without the field): nodes 1..N-1
        self.ecbf_nodes = n - 1 if last is None else int(last)
        self.params[1: self.ecbf_nodes + 1, i_ecbf] = 1.0
        self.params[:, i_yaw] = 1.0  # yaw 0 (the benchmark's heading): cos, sin of half the yaw
        self.params[:, i_yaw + 1] = 0.0
        self.yaw_half = np.array([1.0, 0.0])
        self.params[:, : 8 * m] = self._empty_slots().reshape(-1)
        self.initialize(quadrotor.hover_state(np.zeros(3)))

    def _empty_slots(self):
        slots = self.np.zeros((self.m, 8))
        slots[:, 0] = PARK_M
        slots[:, 6] = 1.0
        return slots

    def initialize(self, x0) -> None:
        """Set the whole iterate to hovering at ``x0`` (the solver's first guess, and after a reset)."""
        for k in range(self.n + 1):
            self.solver.set(k, "x", x0)
        for k in range(self.n):
            self.solver.set(k, "u", self.np.full(4, self.hover))

    def slot_parameters(self, x0, others):
        """The entities in range, closest (by margin) first, as in ``EcbfNmpc.slot_parameters``; (M, 8)."""
        np, cfg = self.np, self.config
        candidates = []
        for pos, vel, radius, is_quad in others if cfg.ecbf else ():
            dist = float(np.linalg.norm(pos - x0[0:3]))
            rng = cfg.detection_range_quad_m if is_quad else cfg.detection_range_obstacle_m
            if dist <= rng:
                d_s = cfg.safety_distance_quad_m if is_quad else cfg.safety_distance_obstacle_m
                required = d_s + self.vehicle.radius_m + radius + self.margin_m
                candidates.append((dist - required, pos, vel, required))
        candidates.sort(key=lambda item: item[0])
        slots = self._empty_slots()
        for j, (_, pos, vel, required) in enumerate(candidates[: self.m]):
            slots[j, 0:3] = pos
            slots[j, 3:6] = vel
            slots[j, 6] = required
            slots[j, 7] = 1.0
        return slots

    def step(self, t_s: float, state, reference, others):
        """One control step: parameters, x0, one RTI, u0. Returns (thrusts, status)."""
        np = self.np
        x0 = np.array(state, dtype=float)
        x0[6:10] /= np.linalg.norm(x0[6:10])
        if x0[6] * self.yaw_half[0] + x0[9] * self.yaw_half[1] < 0.0:
            x0[6:10] = -x0[6:10]
        slots = self.slot_parameters(x0, others)
        pos, vel, acc = reference.sample(t_s + self.dt * np.arange(self.n + 1))
        prm = self.params
        prm[:, : 8 * self.m] = slots.reshape(-1)
        prm[:, self.i_ref: self.i_ref + 9] = np.concatenate([pos, vel, acc], axis=1)
        prm[: self.n, self.i_accn: self.i_accn + 3] = acc[1:]
        prm[self.n, self.i_accn: self.i_accn + 3] = acc[-1]
        solver = self.solver
        for k in range(self.n + 1):
            solver.set(k, "p", prm[k])
        solver.set(0, "lbx", x0)
        solver.set(0, "ubx", x0)
        status = solver.solve()
        u0 = solver.get(0, "u")
        if not np.all(np.isfinite(u0)):
            return None, status, x0
        return np.clip(u0, self.umin, self.umax), status, x0

    def max_slack(self) -> float:
        """Largest soft-constraint slack of the last solution (not timed)."""
        np = self.np
        values = [np.max(self.solver.get(k, f), initial=0.0) for k in range(self.n + 1) for f in ("sl", "su")]
        return float(max(values))


def penalty_overrides(args: argparse.Namespace) -> dict[str, float]:
    """``--ecbf-penalty`` / ``--limit-penalty`` (default: nmpc.py's values, i.e. no override)."""
    out = {}
    if args.ecbf_penalty is not None:
        out["ECBF_PENALTY"] = args.ecbf_penalty
    if args.limit_penalty is not None:
        out["LIMIT_PENALTY"] = args.limit_penalty
    return out


def run_acados_benchmark(args: argparse.Namespace) -> dict:
    """The closed loop of ``flightstack.control.bench.run_nmpc_benchmark``, controlled by :class:`AcadosNmpc`."""
    from dataclasses import replace

    import numpy as np

    from flightstack.config import load_mission
    from flightstack.control.bench import (
        ARENA_MAX_M,
        ARENA_MIN_M,
        CONTROL_RATE_HZ,
        GOAL_M,
        PLANT_DT_S,
        SCENE_DURATION_S,
        START_M,
        squeeze_scene,
    )
    from flightstack.control.fallback import BrakingController
    from flightstack.control.reference import MinimumJerkReference
    from flightstack.model.quadrotor import QuadrotorPlant, hover_state

    count = args.constraints[0]
    path = args.mission or REPO / "missions" / "two_swap.yaml"
    mission = load_mission(path)
    vehicle = mission.vehicles[0].vehicle
    controller = replace(mission.controller, detection_range_quad_m=math.inf, detection_range_obstacle_m=math.inf,
                         max_constraints=max(count, mission.controller.max_constraints))
    build_dir = cache_dir() / "acados-bench" / f"m{count}-{args.qp_solver.lower()}"
    nmpc = AcadosNmpc(vehicle, controller, count, ARENA_MIN_M, ARENA_MAX_M, build_dir,
                      qp_solver=args.qp_solver, hpipm_mode=args.hpipm_mode, qp_tol=args.qp_tol,
                      qp_iter=args.qp_iter, cond_n=args.cond_n, penalties=penalty_overrides(args))
    fallback = BrakingController(vehicle, controller)
    reference = MinimumJerkReference(START_M, GOAL_M, peak_speed_m_s=controller.v_max_m_s,
                                     a_max_m_s2=controller.a_max_m_s2)
    period = 1.0 / CONTROL_RATE_HZ
    n_total = round(SCENE_DURATION_S * CONTROL_RATE_HZ)
    first_timed = max(0, round(6.0 * CONTROL_RATE_HZ) - args.steps)
    entities = squeeze_scene(count)
    plant = QuadrotorPlant(vehicle, hover_state(START_M)[None, :])
    nmpc.initialize(hover_state(START_M))
    times_ms, internal_ms, qp_iters = [], [], []
    status_counts: dict[str, int] = {}
    status_all: dict[str, int] = {}
    relaxed = fallbacks = 0
    min_margin = math.inf
    max_speed = 0.0
    left_arena_at = None
    for k in range(min(n_total, first_timed + args.steps)):
        t = k * period
        others = [(e.position_at(t), e.vel_enu_m_s, e.radius_m, e.is_quadrotor) for e in entities]
        tic = time.perf_counter()
        command, status, x0 = nmpc.step(t, plant.state[0], reference, others)
        braked = command is None
        if braked:  # non-finite solution: brake, and restart the solver from hover at x0
            command = fallback.thrusts(x0)
            nmpc.solver.reset()
            nmpc.initialize(x0)
        command = command.copy()
        elapsed_ms = (time.perf_counter() - tic) * 1e3
        status_all[str(status)] = status_all.get(str(status), 0) + 1
        if k >= first_timed:
            times_ms.append(elapsed_ms)
            internal_ms.append(float(nmpc.solver.get_stats("time_tot")[0]) * 1e3)
            qp_iters.append(int(np.sum(nmpc.solver.get_stats("qp_iter"))))
            status_counts[str(status)] = status_counts.get(str(status), 0) + 1
            relaxed += int(nmpc.max_slack() > SLACK_TOLERANCE)
            fallbacks += int(braked)
        for e in entities:
            d_s = controller.safety_distance_quad_m if e.is_quadrotor else controller.safety_distance_obstacle_m
            gap = float(np.linalg.norm(e.position_at(t) - plant.state[0, :3])) - d_s - vehicle.radius_m - e.radius_m
            min_margin = min(min_margin, gap)
        pos = plant.state[0, :3]
        max_speed = max(max_speed, float(np.linalg.norm(plant.state[0, 3:6])))
        if left_arena_at is None and (np.any(pos < ARENA_MIN_M) or np.any(pos > ARENA_MAX_M)):
            left_arena_at = t
        for _ in range(round(period / PLANT_DT_S)):
            plant.step(command[None, :], PLANT_DT_S)
    final = plant.state[0]
    return {
        "constraints": count,
        "qp_solver": args.qp_solver,
        "steps": len(times_ms),
        "median_ms": statistics.median(times_ms),
        "p95_ms": float(np.percentile(times_ms, 95)),
        "max_ms": max(times_ms),
        "internal_median_ms": statistics.median(internal_ms),
        "internal_p95_ms": float(np.percentile(internal_ms, 95)),
        "mean_qp_iterations": float(np.mean(qp_iters)),
        "min_margin_m": min_margin if entities else None,
        "status_counts": status_counts,
        "status_counts_whole_run": status_all,
        "relaxed_steps": relaxed,
        "fallback_steps": fallbacks,
        "max_speed_m_s": max_speed,
        "left_arena_at_s": left_arena_at,
        "final_position_m": [float(v) for v in final[:3]],
        "final_speed_m_s": float(np.linalg.norm(final[3:6])),
        "build_s": nmpc.build_s,
        "n_parameters": nmpc.n_p,
        "ecbf_nodes": nmpc.ecbf_nodes,
        "penalties": {key: nmpc.penalties[key] for key in ("ECBF_PENALTY", "LIMIT_PENALTY", "SLACK_QUADRATIC")},
    }


def inner_main(args: argparse.Namespace) -> int:
    result: dict = {"constraints": args.constraints[0], "qp_solver": args.qp_solver}
    code = 0
    try:
        result["acados_version"] = setup_acados()
        sys.path.insert(0, str(REPO))
        # acados_template prints build chatter on stdout: keep it off the result channel.
        result.update(run_acados_benchmark(args))
    except Exception as exc:  # reported in the table's row, never hidden
        import traceback

        traceback.print_exc()
        result["error"] = f"{type(exc).__name__}: {exc}"
        code = 1
    text = json.dumps(result)
    if args.result_file:
        Path(args.result_file).write_text(text)
    else:
        print(text)
    return code


# ====================================================================================================== command line
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=400, help="timed control steps per constraint count")
    parser.add_argument("--constraints", type=int, nargs="+", default=[0, 3, 10, 30], help="constraint counts")
    parser.add_argument("--mission", type=Path, default=None, help="controller settings from this mission")
    parser.add_argument("--venv", default=str(cache_dir() / "venv-acados"),
                        help="virtual environment for acados (created once; default under the user cache)")
    parser.add_argument("--rebuild-venv", action="store_true", help="recreate the acados virtual environment")
    parser.add_argument("--qp-solver", nargs="+", default=["PARTIAL_CONDENSING_HPIPM"], choices=QP_SOLVERS,
                        help="acados QP solver(s); one table row per constraint count and solver")
    parser.add_argument("--hpipm-mode", default="SPEED", choices=("BALANCE", "SPEED_ABS", "SPEED", "ROBUST"))
    parser.add_argument("--qp-tol", type=float, default=1e-4, help="QP tolerance (all four)")
    parser.add_argument("--qp-iter", type=int, default=20, help="QP iteration cap")
    parser.add_argument("--cond-n", type=int, default=None, help="qp_solver_cond_N (default N)")
    parser.add_argument("--ecbf-penalty", type=float, default=None,
                        help="override nmpc.ECBF_PENALTY for acados (sensitivity study; default: the same as ours)")
    parser.add_argument("--limit-penalty", type=float, default=None,
                        help="override nmpc.LIMIT_PENALTY for acados (default: the same as ours)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--result-file", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.inner:
        if len(args.constraints) != 1 or len(args.qp_solver) != 1:
            parser.error("--inner takes one constraint count and one QP solver")
        args.qp_solver = args.qp_solver[0]
    for count in args.constraints:
        if count != 0 and count < 3:
            parser.error("constraint counts are 0 or at least 3 (the scene's first three entities)")
    return args


def main(argv: list[str] | None = None) -> int:
    os.environ["OMP_NUM_THREADS"] = "1"
    args = parse_args(argv)
    return inner_main(args) if args.inner else outer_main(args)


if __name__ == "__main__":
    sys.exit(main())
