"""The ``cpu`` check of a preflight: a few hundred closed-loop steps of the vehicle's NMPC, timed against the
control period."""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from flightstack.config import MissionConfig
from flightstack.lab.preflight.report import CheckResult, skip_result
from flightstack.lab.site import SiteConfig

__all__ = ["cpu_check", "cpu_headroom"]


def cpu_headroom(mission: MissionConfig, vehicle_id: int, *, steps: int = 300, neighbours: int = 3,
                 timer: Callable[[], float] = time.perf_counter) -> dict[str, Any]:
    """Time ``steps`` closed-loop steps of the vehicle's NMPC as the onboard process would run it.

    The vehicle flies its mission reference from its start (a simulated plant closes the loop); ``neighbours``
    quadrotors ride along on a ring just outside the required distance around its reference (so their barrier
    constraints are in range every step), plus the mission's obstacles.

    Parameters
    ----------
    mission : MissionConfig
    vehicle_id : int
    steps : int
        Timed control steps.
    neighbours : int
        Quadrotors on the ring.
    timer : callable
        Clock read before and after every step, s (``time.perf_counter``).

    Returns
    -------
    dict
        ``period_ms`` (control period), ``median_ms``, ``p99_ms``, ``max_ms`` of the step times, ``steps``,
        ``statuses`` (solver status counts).
    """
    from flightstack.control.nmpc import Other
    from flightstack.control.reference import MinimumJerkReference
    from flightstack.mission import make_controller
    from flightstack.model.quadrotor import QuadrotorPlant, hover_state

    entry = mission.vehicle_by_id(vehicle_id)
    ctrl = mission.controller
    nmpc = make_controller(entry, mission)
    ref_cfg = mission.reference
    reference = MinimumJerkReference(entry.start_m, entry.goal_m, peak_speed_m_s=mission.peak_speed_m_s,
                                     a_max_m_s2=ctrl.a_max_m_s2, legs=ref_cfg.legs, hover_s=ref_cfg.hover_s)
    plant = QuadrotorPlant(entry.vehicle, hover_state(entry.start_m, entry.yaw_rad)[None, :])
    ring_m = ctrl.safety_distance_quad_m + 2.0 * entry.vehicle.radius_m + 0.3
    offsets = [ring_m * np.array([math.cos(a), math.sin(a), 0.1 * (-1) ** k])
               for k, a in enumerate(2.0 * math.pi * np.arange(neighbours) / max(neighbours, 1))]
    period_s = 1.0 / ctrl.rate_hz
    plant_steps = mission.plant_steps_per_control
    times_ms: list[float] = []
    statuses: Counter[str] = Counter()
    for k in range(steps):
        t = k * period_s
        ref_pos, ref_vel, _ = reference.sample(t)
        others = [Other(ref_pos[0] + offset, ref_vel[0].copy(), entry.vehicle.radius_m, True, f"ring{i}")
                  for i, offset in enumerate(offsets)]
        others += [Other(np.asarray(o.position_at(t), dtype=float), np.asarray(o.velocity_at(t), dtype=float),
                         float(o.radius_m), False, o.name) for o in mission.obstacles]
        tic = timer()
        out = nmpc.step(t, plant.state[0], reference, others)
        times_ms.append((timer() - tic) * 1e3)
        statuses[out.status] += 1
        for _ in range(plant_steps):
            plant.step(out.thrusts_n[None, :], mission.plant_dt_s)
    a = np.asarray(times_ms)
    return {"period_ms": period_s * 1e3, "median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(np.max(a)), "steps": steps, "neighbours": neighbours, "statuses": dict(statuses)}


def cpu_check(site: SiteConfig, vehicle_id: int, mission: MissionConfig | None,
              timer: Callable[[], float] = time.perf_counter) -> CheckResult:
    """The ``cpu`` check: :func:`cpu_headroom` with the site's settings, judged against its budget."""
    if mission is None:
        return skip_result("cpu", "not checked: give --mission (the controller and its rate come from it)")
    limits = site.preflight
    data = cpu_headroom(mission, vehicle_id, steps=limits.cpu_steps, neighbours=limits.cpu_neighbours, timer=timer)
    budget = limits.cpu_max_fraction * data["period_ms"]
    data["budget_ms"] = budget
    text = (f"NMPC step p99 {data['p99_ms']:.2f} ms (median {data['median_ms']:.2f} ms) of a {data['period_ms']:.1f} "
            f"ms control period with {data['neighbours']} neighbours")
    if data["p99_ms"] > budget:
        return CheckResult("cpu", "fail", f"{text}: above the {budget:.1f} ms budget", "stop other processes on the "
                           "companion, run the onboard process with real-time priority (flightstack "
                           "install-service), set the CPU governor to performance, or lower controller.rate_hz", data)
    return CheckResult("cpu", "pass", f"{text}, within {budget:.1f} ms", data=data)
