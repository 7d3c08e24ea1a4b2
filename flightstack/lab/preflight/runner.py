"""A whole preflight: the observation window, then every check judged (:func:`run_preflight`)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

from flightstack.config import ConfigError, MissionConfig
from flightstack.lab.preflight.cpu import cpu_check
from flightstack.lab.preflight.judge import Judge
from flightstack.lab.preflight.report import CHECKS, PreflightReport, skip_result
from flightstack.lab.preflight.watch import Watch
from flightstack.lab.site import SiteConfig

__all__ = ["run_preflight"]

log = logging.getLogger(__name__)

def run_preflight(site: SiteConfig, vehicle_id: int, mission: MissionConfig | None = None, *,
                  skip: Sequence[str] = (), duration_s: float | None = None,
                  cpu_timer: Callable[[], float] = time.perf_counter) -> PreflightReport:
    """Watch the vehicle's links for a while, then judge every check.

    Parameters
    ----------
    site : SiteConfig
    vehicle_id : int
    mission : MissionConfig, optional
        Needed for ``THR_MDL_FAC`` and ``cpu``; its team decides the neighbour channel (default: every vehicle of
        the site).
    skip : sequence of str
        Checks not to run (``"cpu"``, ``"neighbours"``).
    duration_s : float, optional
        Observation window, s (default ``site.preflight.duration_s``).
    cpu_timer : callable
        Clock of the CPU check.

    Returns
    -------
    PreflightReport

    Raises
    ------
    ConfigError
        If the vehicle is not in the site (or the mission), a check name is unknown, or the site cannot serve the
        mission.
    """
    unknown = sorted(set(skip) - set(CHECKS))
    if unknown:
        raise ConfigError("unknown check", key_path="skip", value=unknown[0], allowed=", ".join(CHECKS))
    if mission is not None:
        try:
            mission.vehicle_by_id(vehicle_id)
        except KeyError as exc:
            raise ConfigError(f"mission {mission.name!r} has no vehicle {vehicle_id}", key_path="vehicle",
                              allowed=f"one of {[e.id for e in mission.vehicles]}") from exc
    team = [e.id for e in mission.vehicles] if mission is not None else [v.id for v in site.vehicles]
    window = site.preflight.duration_s if duration_s is None else float(duration_s)
    radius = mission.vehicle_by_id(vehicle_id).vehicle.radius_m if mission is not None else None
    watch = Watch(site, vehicle_id, team, skip, radius)
    try:
        seen = watch.run(window)
    finally:
        watch.close()
    judge = Judge(site, vehicle_id, mission, seen)
    results = {
        "autopilot": judge.autopilot(), "version": judge.version(), "COM_OF_LOSS_T": judge.offboard_loss_timeout(),
        "COM_OBL_RC_ACT": judge.offboard_loss_action(), "EKF2_EV_CTRL": judge.vision_control(),
        "EKF2_HGT_REF": judge.height_reference(), "THR_MDL_FAC": judge.thrust_curve(), "mocap": judge.mocap(),
        "mocap_latency": judge.mocap_latency(), "vision": judge.vision(), "neighbours": judge.neighbours(skip),
        "clock": judge.clock(),
    }
    results["cpu"] = skip_result("cpu", "skipped on request") if "cpu" in skip else \
        cpu_check(site, vehicle_id, mission, cpu_timer)
    ordered = tuple(results[name] if name not in skip or name in ("cpu", "neighbours")
                    else skip_result(name, "skipped on request") for name in CHECKS)
    report = PreflightReport(site.name, vehicle_id, mission.name if mission is not None else None, ordered)
    for r in report.results:
        log.info("preflight %s: %s %s", r.name, r.status, r.detail)
    return report
