"""Minimum detection ranges of the paper's Propositions 1 and 2 (section IV-C) and their discrete-time versions.

A quadrotor ``q_i`` detects an entity ``e_j`` (quadrotor or obstacle) when their distance is ``R``, and only from
then on does it enforce the pairwise ECBF constraint

    G = hddot + alpha2 hdot + alpha1 h >= 0,    h = |p_rel|^2 - D^2,    D = d_s + r_i + r_j.

With the worst case of the appendix (``e_j`` coming straight at ``q_i`` at ``v_rel,max``, the ego accelerating with
``a_max`` towards it for the conservative bound, away from it for the non-conservative one) the three conditions of
Definitions 2 and 3 become quadratic inequalities in ``R``:

    (i)    alpha1 R^2 + b R + 2 v^2 - alpha1 D^2 >= 0,   b = -2 (a_max + alpha2 v)  (conservative, inf over u)
                                                          b = +2 (a_max - alpha2 v)  (non-conservative, sup over u)
    (ii)   p1 R^2 - 2 v R - p1 D^2 >= 0                   (hdot + p1 h >= 0, i.e. x0 in C_1)
    (iii)  R^2 - D^2 >= 0                                 (x0 in C_0)

with ``v = v_rel,max``. All three have a positive leading coefficient, so each holds on ``(-inf, R_1k]`` and on
``[R_2k, +inf)`` (or everywhere when its discriminant is negative).

Reading of the Propositions
---------------------------
* **max, not min.** The paper prints ``min{R_2i, R_2ii, R_2iii}``. The smallest range from which on *all three*
  inequalities hold is the **max** of the three larger roots (inequality k holds for ``R >= R_2k``). With the paper's
  numbers (alpha1 = 36, alpha2 = 22, a_max = 2 m/s^2, v_rel,max = 2 * 1.5 = 3 m/s, D = 0.8 m) the max gives
  3.5945 m, printed as 3.60 m in the paper (3.5945 + 2 dt v_max = 3.8945, printed 3.9 m); the min would give
  D = 0.8 m.
* **Upper half-lines only.** Like the appendix ("we retain R_2k"), a bound here is the smallest ``R`` such that the
  conditions hold at ``R`` *and at every larger range*; the lower half-lines ``(-inf, R_1k]`` are discarded. A
  quadratic with a negative discriminant holds for every ``R`` and contributes nothing (no NaN); a larger root
  below ``D`` is overridden by condition (iii), so every bound is at least ``D``.
* **Sign of c_(ii).** The paper prints ``c_(ii) = +p1 D^2``; expanding ``hdot + p1 h = -2 R v + p1 (R^2 - D^2)``
  gives ``-p1 D^2``, which is what is used here. With the printed sign condition (ii) has no real root in the
  obstacle case and the paper's 2.48 m below cannot be reproduced; with ``-p1 D^2`` it is.
* **Which root is p1.** ``p1 <= p2`` are the positive numbers with ``(l + p1)(l + p2) = l^2 + alpha2 l + alpha1``
  (the paper's "roots of the polynomial" up to sign). Theorem 1's chain ``nu_1 = hdot + p1 h``,
  ``nu_2 = nu_1dot + p2 nu_1 = hddot + alpha2 hdot + alpha1 h`` is symmetric in the two roots, so the paper's labels
  do not say which one enters condition (ii). Because ``h >= 0`` by (iii), ``hdot + p h`` grows with ``p``: the
  smaller root gives the harder condition (ii) and the larger bound. **This module uses the smaller root** in (ii):
  it is the conservative choice, and it is the one that reproduces the paper's obstacle bound (2.4764 m, printed
  2.48 m; the larger root would give 2.4663 m). Note that the smaller-root condition is sufficient, not
  necessary: Theorem 1 already holds when ``hdot + p2 h >= 0`` (label the roots the other way round), and for the
  comparison system ``G = 0`` the condition ``hdot + p_max h >= 0, h >= 0`` is exactly the one that keeps ``h``
  non-negative. The larger root does not make (ii) vacuous (for the quadrotor case its root is 0.962 m > D), it
  just never binds in the paper's cases.
* **Worst-case speed.** The appendix takes the infimum over ``v~_rel`` at ``|v~_rel| = v_rel,max``. As a function
  of the speed ``s``, ``G`` contains ``2 s^2 - 2 alpha2 R s``, minimal at ``s = v_rel,max`` only while
  ``v_rel,max <= alpha2 R / 2``. Condition (ii) forces ``R >= 2 v / p1 > 2 v / alpha2`` (as ``p1 < alpha2``), so
  at every range that passes (ii) the appendix's worst case is the true infimum and the closed form is exact.

Discrete time (section V): ``R_dd = R_d + dt * v_rel,max``, the one-step Euler displacement of the two entities
towards each other. The caller passes ``v_rel,max = 2 v_max`` between quadrotors and ``v_max`` to static obstacles.

Check against the paper's printed numbers
-----------------------------------------
alpha1 = 36, alpha2 = 22 (p1 = 1.7805, p2 = 20.2195), a_max = 2 m/s^2, v_max = 1.5 m/s, dt = 0.1 s, r_q = 0.2 m;
computed by this module (conservative / non-conservative, continuous -> discrete):

* quadrotors, d_s = 0.4 m (D = 0.8 m, v_rel,max = 3 m/s): 3.8145 -> 4.1145 m / 3.5945 -> 3.8945 m.
  Paper: 3.60 -> 3.9 m. **Matches** to the paper's rounding (non-conservative, condition (i) binds).
* obstacles with r_o = 1 m, d_so = 0.2 m (D = 1.4 m, v_rel,max = 1.5 m/s): 2.6396 -> 2.7896 m /
  2.4764 -> 2.6264 m. Paper: 2.48 -> 2.63 m. **Matches** (non-conservative, condition (ii) binds with the smaller
  root; condition (i) alone gives 2.4663 m).
* lab obstacles with r_o = 0.15 m (D = 0.55 m, v_rel,max = 1.5 m/s): 2.0318 -> 2.1818 m / 1.8486 -> 1.9986 m.
  Paper: 1.7 -> 1.85 m. **Does not match**: the paper's values are 0.1486 m below the non-conservative bound,
  both continuous and discrete. Neither reading of the root ordering yields 1.7 m: with the larger root in (ii)
  the bound is 1.8198 m (condition (i) binds). The paper's discrete 1.85 m equals the continuous 1.8486 m
  computed here, and 1.7 = 1.85 - dt v_max; a plausible (unconfirmed) explanation is that the continuous value
  was printed as the discrete one. The module keeps its own values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["DetectionRangeBounds", "detection_range_bounds", "ecbf_roots", "format_table"]


@dataclass(frozen=True)
class DetectionRangeBounds:
    """Minimum detection ranges for one pair (ego quadrotor, entity), in metres.

    Attributes
    ----------
    conservative_m : float
        Continuous-time conservative bound of Proposition 1 (every action of the ego keeps the ECBF satisfied), m.
    non_conservative_m : float
        Continuous-time non-conservative bound of Proposition 2 (some action keeps it satisfied), m.
    conservative_discrete_m : float
        ``conservative_m + dt * v_rel,max``, m.
    non_conservative_discrete_m : float
        ``non_conservative_m + dt * v_rel,max``, m.
    """

    conservative_m: float
    non_conservative_m: float
    conservative_discrete_m: float
    non_conservative_discrete_m: float

    def as_dict(self) -> dict[str, float]:
        """The four bounds keyed by their field names.

        Returns
        -------
        dict of str to float
            ``conservative_m``, ``non_conservative_m``, ``conservative_discrete_m``,
            ``non_conservative_discrete_m``, in metres.
        """
        return {
            "conservative_m": self.conservative_m,
            "non_conservative_m": self.non_conservative_m,
            "conservative_discrete_m": self.conservative_discrete_m,
            "non_conservative_discrete_m": self.non_conservative_discrete_m,
        }


def _check_finite(name: str, value: float, *, positive: bool = False, non_negative: bool = False) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and value <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    if non_negative and value < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return value


def ecbf_roots(alpha1: float, alpha2: float) -> tuple[float, float]:
    """Positive roots ``p1 <= p2`` of the second-order ECBF, ``(l + p1)(l + p2) = l^2 + alpha2 l + alpha1``.

    Parameters
    ----------
    alpha1 : float
        ECBF gain on ``h``, 1/s^2; must be > 0.
    alpha2 : float
        ECBF gain on ``hdot``, 1/s; must be > 0.

    Returns
    -------
    p1, p2 : float
        ``p1 + p2 = alpha2``, ``p1 * p2 = alpha1``, ``0 < p1 <= p2``, in 1/s.

    Raises
    ------
    ValueError
        If the gains are not finite and positive (then a root is not positive and Theorem 1 does not apply) or if
        ``alpha2^2 < 4 alpha1`` (complex roots).
    """
    alpha1 = _check_finite("alpha1", alpha1, positive=True)
    alpha2 = _check_finite("alpha2", alpha2, positive=True)
    disc = alpha2 * alpha2 - 4.0 * alpha1
    if disc < 0.0:
        raise ValueError(
            f"complex ECBF roots: alpha2^2 - 4 alpha1 = {disc:g} < 0 (alpha1={alpha1:g}, alpha2={alpha2:g}); "
            "Theorem 1 needs real positive roots"
        )
    sq = math.sqrt(disc)
    p2 = 0.5 * (alpha2 + sq)
    p1 = alpha1 / p2  # = (alpha2 - sq) / 2 without the cancellation
    return p1, p2


def _larger_root(a: float, b: float, c: float) -> float:
    """Threshold from which on ``a R^2 + b R + c >= 0`` holds for every larger ``R`` (``a > 0``).

    The larger root when the discriminant is non-negative, ``-inf`` when it is negative (satisfied everywhere).
    """
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return -math.inf
    sq = math.sqrt(disc)
    if b <= 0.0:
        return (-b + sq) / (2.0 * a)
    # -b - sq < 0 here: the cancellation-free form of the larger root when b > 0.
    return (2.0 * c) / (-b - sq)


def detection_range_bounds(
    *,
    alpha1: float,
    alpha2: float,
    a_max_m_s2: float,
    v_rel_max_m_s: float,
    required_distance_m: float,
    dt_s: float,
) -> DetectionRangeBounds:
    """Conservative and non-conservative minimum detection ranges, continuous and discrete.

    See the module docstring for the conditions, the reading of the Propositions (max of the larger roots, smaller
    ECBF root in condition (ii)) and the check against the paper.

    Parameters
    ----------
    alpha1 : float
        ECBF gain on ``h``, 1/s^2.
    alpha2 : float
        ECBF gain on ``hdot``, 1/s; ``alpha2^2 >= 4 alpha1``.
    a_max_m_s2 : float
        Acceleration limit of the ego quadrotor, m/s^2, >= 0.
    v_rel_max_m_s : float
        Largest relative speed of the pair, m/s, >= 0: ``2 v_max`` between two quadrotors, ``v_max`` to a static
        obstacle.
    required_distance_m : float
        ``D = d_s + r_i + r_j``, the centre distance at which ``h = 0``, m, > 0.
    dt_s : float
        NMPC discretization step, s, >= 0; the discrete bounds add ``dt_s * v_rel_max_m_s``.

    Returns
    -------
    DetectionRangeBounds
        The four bounds in metres, each >= ``required_distance_m``.

    Raises
    ------
    ValueError
        On a non-finite or out-of-range argument, or complex ECBF roots.
    """
    p1, _p2 = ecbf_roots(alpha1, alpha2)
    alpha1 = float(alpha1)
    alpha2 = float(alpha2)
    a = _check_finite("a_max_m_s2", a_max_m_s2, non_negative=True)
    v = _check_finite("v_rel_max_m_s", v_rel_max_m_s, non_negative=True)
    d = _check_finite("required_distance_m", required_distance_m, positive=True)
    dt = _check_finite("dt_s", dt_s, non_negative=True)

    c_i = 2.0 * v * v - alpha1 * d * d
    r_cons_i = _larger_root(alpha1, -2.0 * (a + alpha2 * v), c_i)
    r_ncons_i = _larger_root(alpha1, 2.0 * (a - alpha2 * v), c_i)
    r_ii = _larger_root(p1, -2.0 * v, -p1 * d * d)
    r_iii = d

    conservative = max(r_cons_i, r_ii, r_iii)
    non_conservative = max(r_ncons_i, r_ii, r_iii)
    step = dt * v
    return DetectionRangeBounds(
        conservative_m=conservative,
        non_conservative_m=non_conservative,
        conservative_discrete_m=conservative + step,
        non_conservative_discrete_m=non_conservative + step,
    )


def format_table(
    result: DetectionRangeBounds, *, static: bool, v_rel_max_m_s: float, required_distance_m: float
) -> str:
    """Human-readable table of the four bounds, for the ``flightstack bounds`` command.

    Parameters
    ----------
    result : DetectionRangeBounds
        Bounds from :func:`detection_range_bounds`.
    static : bool
        Whether the other entity is a static obstacle (only changes the title).
    v_rel_max_m_s : float
        Relative speed the bounds were computed for, m/s.
    required_distance_m : float
        ``D = d_s + r_i + r_j`` the bounds were computed for, m.

    Returns
    -------
    str
        Several lines, no trailing newline.
    """
    pair = "quadrotor to static obstacle" if static else "quadrotor to quadrotor"
    step = result.conservative_discrete_m - result.conservative_m
    rows = [
        ("conservative (Prop. 1)", result.conservative_m, result.conservative_discrete_m),
        ("non-conservative (Prop. 2)", result.non_conservative_m, result.non_conservative_discrete_m),
    ]
    lines = [
        f"Minimum detection range, {pair}",
        f"  v_rel,max = {v_rel_max_m_s:.3f} m/s, required distance d_s + r_i + r_j = {required_distance_m:.3f} m",
        "",
        f"  {'bound':<28}{'continuous [m]':>16}{'discrete [m]':>14}",
    ]
    lines += [f"  {name:<28}{cont:>16.3f}{disc:>14.3f}" for name, cont, disc in rows]
    lines += ["", f"  discrete = continuous + dt * v_rel,max = continuous + {step:.3f} m"]
    return "\n".join(lines)
