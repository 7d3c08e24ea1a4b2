"""The judge of a preflight: what was seen (:class:`~flightstack.lab.preflight.watch.Seen`) -> one result per
check, with what to fix when it fails."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from flightstack import frames
from flightstack.comms.mavlink import mav
from flightstack.config import MissionConfig
from flightstack.lab.preflight.report import CheckResult, skip_result
from flightstack.lab.preflight.watch import Seen
from flightstack.lab.site import OFFBOARD_LOSS_ACTIONS, SiteConfig

__all__ = ["MIN_PX4_VERSION", "Judge"]


#: Oldest PX4 the stack supports (EKF2_EV_CTRL, vision ODOMETRY routing).
MIN_PX4_VERSION = (1, 14)
_THRUST_FACTOR_TOLERANCE = 0.02
_EKF2_HGT_REF_VISION = 3
#: Verifier verdicts that mean "signed with another key" and "clocks apart".
_KEY_VERDICTS = ("bad_signature", "bad_tag", "untagged", "unknown_sender")
_CLOCK_VERDICTS = ("too_old", "future", "future_state")


class Judge:
    """Turns what was seen into the check results."""

    def __init__(self, site: SiteConfig, vehicle_id: int, mission: MissionConfig | None, seen: Seen) -> None:
        self.site = site
        self.vehicle = site.vehicle(vehicle_id)
        self.vehicle_id = vehicle_id
        self.mission = mission
        self.seen = seen
        self.limits = site.preflight
        self.window_s = max(seen.end_s - seen.start_s, 1e-9)

    # ---------------------------------------------------------------- autopilot
    def autopilot(self) -> CheckResult:
        seen, v = self.seen, self.vehicle
        expected = self.vehicle_id + 1
        fix_link = (f"check vehicles[id {v.id}].px4 = {v.px4!r} in the site, that PX4 is powered and its MAVLink "
                    "instance is in Onboard mode (on a VOXL2: that voxl-mavlink-server runs)")
        if seen.px4_error is not None:
            return CheckResult("autopilot", "fail", seen.px4_error, fix_link)
        if not seen.heartbeats:
            return CheckResult("autopilot", "fail", f"no PX4 heartbeat on {v.px4} in {self.window_s:.1f} s", fix_link)
        if expected not in seen.heartbeats:
            found = sorted(seen.heartbeats)
            return CheckResult("autopilot", "fail", f"the autopilot is system {found[0]}, the stack expects "
                               f"{expected} (vehicle id + 1)", f"param set MAV_SYS_ID {expected}, then reboot PX4",
                               {"system_ids": found})
        hb = seen.heartbeats[expected]
        if int(hb.autopilot) != mav.MAV_AUTOPILOT_PX4:
            return CheckResult("autopilot", "fail", f"the autopilot is not PX4 (MAV_AUTOPILOT {int(hb.autopilot)})",
                               "the stack drives PX4 only")
        if seen.armed:
            return CheckResult("autopilot", "fail", "the vehicle is armed", "preflight is for a vehicle on the "
                               "floor: land and disarm first")
        return CheckResult("autopilot", "pass", f"PX4 system {expected}, disarmed", data={"system_id": expected})

    def _no_autopilot(self, name: str) -> CheckResult | None:
        if self.seen.system_id is None or self.vehicle_id + 1 not in self.seen.heartbeats:
            return skip_result(name, "not checked: no autopilot (see autopilot)")
        return None

    def version(self) -> CheckResult:
        skipped = self._no_autopilot("version")
        if skipped is not None:
            return skipped
        word = self.seen.version
        if word is None:
            return CheckResult("version", "fail", "no AUTOPILOT_VERSION answer to MAV_CMD_REQUEST_MESSAGE",
                               "update PX4 (v1.14 or newer answers it); check that the link passes commands")
        major, minor, patch = word >> 24 & 0xFF, word >> 16 & 0xFF, word >> 8 & 0xFF
        text = f"PX4 v{major}.{minor}.{patch}"
        data = {"version": [major, minor, patch]}
        if (major, minor) < MIN_PX4_VERSION:
            return CheckResult("version", "fail", f"{text} is older than v{MIN_PX4_VERSION[0]}.{MIN_PX4_VERSION[1]}",
                               "update PX4: the stack needs EKF2_EV_CTRL and ODOMETRY vision routing (v1.14+)", data)
        return CheckResult("version", "pass", text, data=data)

    # ---------------------------------------------------------------- parameters
    def _param(self, name: str) -> tuple[float | None, CheckResult | None]:
        skipped = self._no_autopilot(name)
        if skipped is not None:
            return None, skipped
        value = self.seen.params.get(name)
        if value is None:
            return None, CheckResult(name, "fail", f"PX4 did not answer the request for {name}",
                                     "check that the link passes parameter traffic (and the PX4 version)")
        return value, None

    def offboard_loss_timeout(self) -> CheckResult:
        value, early = self._param("COM_OF_LOSS_T")
        if early is not None:
            return early
        assert value is not None
        limit = self.limits.offboard_loss_max_s
        data = {"value": value, "max": limit}
        if not 0.0 < value <= limit:
            return CheckResult("COM_OF_LOSS_T", "fail", f"offboard loss timeout {value:g} s (allowed: above 0, at most "
                               f"{limit:g} s)", f"param set COM_OF_LOSS_T {min(0.5, limit):g}", data)
        return CheckResult("COM_OF_LOSS_T", "pass", f"offboard loss timeout {value:g} s", data=data)

    def offboard_loss_action(self) -> CheckResult:
        value, early = self._param("COM_OBL_RC_ACT")
        if early is not None:
            return early
        assert value is not None
        allowed = self.limits.offboard_loss_actions
        names = {code: name for name, code in OFFBOARD_LOSS_ACTIONS.items()}
        action = names.get(round(value), f"unknown ({value:g})")
        data = {"value": value, "action": action, "allowed": list(allowed)}
        if action not in allowed:
            best = allowed[0]
            return CheckResult("COM_OBL_RC_ACT", "fail", f"offboard loss action is {action} ({value:g}); the site "
                               f"accepts {', '.join(allowed)}",
                               f"param set COM_OBL_RC_ACT {OFFBOARD_LOSS_ACTIONS[best]} ({best})", data)
        return CheckResult("COM_OBL_RC_ACT", "pass", f"offboard loss action {action} ({value:g})", data=data)

    def vision_control(self) -> CheckResult:
        value, early = self._param("EKF2_EV_CTRL")
        if early is not None:
            return early
        assert value is not None
        bits = round(value)
        need = 0b1011 if self.limits.require_vision_yaw else 0b0011
        data = {"value": bits, "required_bits": need}
        parts = [name for bit, name in ((1, "horizontal position"), (2, "vertical position"), (4, "velocity"),
                                        (8, "yaw")) if bits & bit]
        fused = ", ".join(parts) or "nothing"
        if bits & need != need:
            return CheckResult("EKF2_EV_CTRL", "fail", f"EKF2 fuses {fused} from vision ({bits})",
                               f"param set EKF2_EV_CTRL {bits | need | 0b1000} (position and yaw), then reboot PX4",
                               data)
        return CheckResult("EKF2_EV_CTRL", "pass", f"EKF2 fuses {fused} from vision ({bits})", data=data)

    def height_reference(self) -> CheckResult:
        skipped = self._no_autopilot("EKF2_HGT_REF")
        if skipped is not None:
            return skipped
        value = self.seen.params.get("EKF2_HGT_REF")
        if value is None:
            return skip_result("EKF2_HGT_REF", "not reported by this autopilot")
        data = {"value": value}
        if round(value) != _EKF2_HGT_REF_VISION:
            return CheckResult("EKF2_HGT_REF", "fail", f"EKF2 height reference is {value:g}, not vision (3)",
                               "param set EKF2_HGT_REF 3, then reboot PX4", data)
        return CheckResult("EKF2_HGT_REF", "pass", "EKF2 height reference is vision (3)", data=data)

    def thrust_curve(self) -> CheckResult:
        if self.mission is None:
            return skip_result("THR_MDL_FAC", "not checked: give --mission (the vehicle file holds the thrust curve)")
        value, early = self._param("THR_MDL_FAC")
        if early is not None:
            return early
        assert value is not None
        vehicle = self.mission.vehicle_by_id(self.vehicle_id).vehicle
        expected = vehicle.thrust_model_factor
        data = {"value": value, "vehicle_file": expected, "tolerance": _THRUST_FACTOR_TOLERANCE}
        if abs(value - expected) > _THRUST_FACTOR_TOLERANCE:
            where = vehicle.source or vehicle.name
            return CheckResult("THR_MDL_FAC", "fail", f"PX4 THR_MDL_FAC = {value:.3g}, the vehicle file says "
                               f"{expected:.3g}", f"param set THR_MDL_FAC {expected:g}, or correct thrust_model_factor "
                               f"in {where} from a thrust-stand fit", data)
        return CheckResult("THR_MDL_FAC", "pass", f"THR_MDL_FAC = {value:.3g} (vehicle file {expected:.3g})", data=data)

    # ---------------------------------------------------------------- mocap
    def _mocap_fix(self) -> str:
        v, mocap = self.vehicle, self.site.mocap
        if mocap.kind == "relay":
            return (f"start the relay on the ground PC (flightstack mocap-relay --site ...); check that rigid body "
                    f"{v.body!r} is tracked, that the relay sends to {v.companion}:{v.mocap_port} and that no "
                    "firewall drops it")
        return f"check that rigid body {v.body!r} is tracked and named so, and mocap.host = {mocap.host!r}"

    def mocap(self) -> CheckResult:
        seen, limits = self.seen, self.limits
        if seen.mocap_error is not None:
            fix = "another process holds the port: stop it (is the onboard process running?)" \
                if "in use" in seen.mocap_error else self._mocap_fix()
            return CheckResult("mocap", "fail", seen.mocap_error, fix)
        samples = seen.samples
        if not samples:
            return CheckResult("mocap", "fail", f"no pose of body {self.vehicle.body!r} in {self.window_s:.1f} s",
                               self._mocap_fix())
        t = np.array([s.t_capture_s for s in samples])
        span = float(t[-1] - t[0])
        rate = (len(samples) - 1) / span if span > 0 else 0.0
        last = samples[-1]
        rot = frames.quat_to_rotmat(last.q_enu_flu_wxyz)
        tilt = float(math.acos(min(1.0, max(-1.0, rot[2, 2]))))
        data = {"samples": len(samples), "rate_hz": rate, "pos_enu_m": last.pos_enu_m.tolist(), "tilt_rad": tilt}
        where = f"at ({', '.join(f'{c:.2f}' for c in last.pos_enu_m)}) m"
        if rate < limits.mocap_min_rate_hz:
            return CheckResult("mocap", "fail", f"{rate:.1f} Hz of poses (at least {limits.mocap_min_rate_hz:g} Hz "
                               "needed)", "raise the mocap frame rate; check Wi-Fi load and that the body is tracked "
                               "in every frame", data)
        if tilt > limits.max_tilt_rad:
            return CheckResult("mocap", "fail", f"the vehicle on the floor looks tilted by {math.degrees(tilt):.0f} "
                               f"deg {where}", "check mocap.up_axis in the site and that the rigid body was defined "
                               "with the vehicle level, facing the mocap +x axis", data)
        return CheckResult("mocap", "pass", f"{rate:.0f} Hz of poses, level, {where}", data=data)

    def _stamps(self, name: str) -> tuple[np.ndarray | None, CheckResult | None]:
        seen = self.seen
        if not seen.mocap_stamped:
            return None, skip_result(name, "not measurable: the motioncapture library gives no capture timestamps")
        if not seen.samples:
            return None, skip_result(name, "not checked: no mocap poses (see mocap)")
        return np.array([s.t_arrival_s - s.t_capture_s for s in seen.samples]), None

    def _clock_offset(self, delays: np.ndarray) -> float:
        """This clock minus the mocap clock: the least-delayed poses' delay minus the expected latency, s."""
        return float(np.percentile(delays, 5)) - self.site.clock.expected_latency_s

    def mocap_latency(self) -> CheckResult:
        delays, early = self._stamps("mocap_latency")
        if early is not None:
            return early
        assert delays is not None
        if abs(self._clock_offset(delays)) > self.site.clock.max_offset_s:
            return skip_result("mocap_latency", "not measurable while the clocks disagree (see clock)")
        median = float(np.median(delays))
        limit = self.limits.mocap_max_latency_s
        data = {"median_s": median, "p95_s": float(np.percentile(delays, 95)), "max_s": limit}
        if median > limit:
            return CheckResult("mocap_latency", "fail", f"poses arrive {median * 1e3:.1f} ms after capture (median; at "
                               f"most {limit * 1e3:.0f} ms)", "check the Wi-Fi link (signal, load) and the ground PC's "
                               "load", data)
        return CheckResult("mocap_latency", "pass", f"median capture-to-arrival {median * 1e3:.1f} ms", data=data)

    def clock(self) -> CheckResult:
        delays, early = self._stamps("clock")
        if early is not None:
            return early
        assert delays is not None
        cfg = self.site.clock
        offset = self._clock_offset(delays)
        data = {"offset_s": offset, "max_offset_s": cfg.max_offset_s, "expected_latency_s": cfg.expected_latency_s}
        text = f"clock offset to the mocap clock about {offset * 1e3:+.1f} ms"
        if abs(offset) > cfg.max_offset_s:
            ahead = "ahead of" if offset > 0 else "behind"
            return CheckResult("clock", "fail", f"{text} (at most {cfg.max_offset_s * 1e3:.0f} ms): this clock is "
                               f"{ahead} the ground PC's", "synchronize the companion to the ground PC with chrony "
                               "(chronyc tracking; chronyc makestep); if the network is slow, measure "
                               "clock.expected_latency_s", data)
        return CheckResult("clock", "pass", text, data=data)

    # ---------------------------------------------------------------- vision
    def vision(self) -> CheckResult:
        skipped = self._no_autopilot("vision")
        if skipped is not None:
            return skipped
        seen = self.seen
        if seen.armed:
            return skip_result("vision", "not checked: the vehicle is armed")
        if not seen.samples:
            return skip_result("vision", "not checked: no mocap poses to send (see mocap)")
        data: dict[str, Any] = {"vision_sent": seen.vision_sent, "local_positions": len(seen.local_positions)}
        unhealthy = False
        if seen.sys_status is not None:
            bit = mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            present = bool(int(seen.sys_status.onboard_control_sensors_present) & bit)
            unhealthy = present and not int(seen.sys_status.onboard_control_sensors_health) & bit
            data["sys_status_vision"] = "unhealthy" if unhealthy else ("healthy" if present else "not reported")
        ev_ctrl = seen.params.get("EKF2_EV_CTRL")
        fix = ("PX4 does not fuse the vision input: " + (
            "set EKF2_EV_CTRL (see that check)" if ev_ctrl is not None and not round(ev_ctrl) & 0b11 else
            "check the frames (the mocap world must be ENU, mocap.up_axis, x east) and EKF2_EV_DELAY"))
        mid = seen.start_s + 0.5 * (seen.end_s - seen.start_s)
        late = [(t, p) for t, p in seen.local_positions if t >= mid]
        if not late:
            detail = "PX4 sent no LOCAL_POSITION_NED while receiving vision: it has no position estimate"
            return CheckResult("vision", "fail", detail + (" (SYS_STATUS: vision unhealthy)" if unhealthy else ""),
                               fix, data)
        arrivals = np.array([s.t_arrival_s for s in seen.samples])
        errors = []
        for t, pos in late:
            k = int(np.searchsorted(arrivals, t, side="right")) - 1
            if k >= 0:
                errors.append(float(np.linalg.norm(pos - seen.samples[k].pos_enu_m)))
        error = float(np.median(errors)) if errors else math.inf
        data["median_error_m"] = error
        limit = self.limits.vision_max_error_m
        if unhealthy or error > limit:
            why = "SYS_STATUS reports the vision sensor unhealthy; " if unhealthy else ""
            return CheckResult("vision", "fail", f"{why}PX4's local position is {error:.3f} m from the mocap position "
                               f"(at most {limit:g} m)", fix, data)
        return CheckResult("vision", "pass", f"PX4 fuses the vision input: local position within {error * 1e3:.0f} mm "
                           "of the mocap", data=data)

    # ---------------------------------------------------------------- neighbours
    def neighbours(self, skip: Sequence[str]) -> CheckResult:
        seen = self.seen
        if seen.neighbour_spec is None:
            return skip_result("neighbours", "the vehicle flies alone")
        if "neighbours" in skip:
            return skip_result("neighbours", "skipped on request")
        key_dir = self.site.neighbours.key_dir if self.site.neighbours is not None else None
        if seen.neighbour_error is not None:
            return CheckResult("neighbours", "fail", seen.neighbour_error,
                               f"check the neighbours section of the site and the keyrings in {key_dir}")
        counters = seen.neighbour_counters
        bad_key = sum(counters[k] for k in _KEY_VERDICTS)
        clock = sum(counters[k] for k in _CLOCK_VERDICTS)
        heard = sorted(seen.heard)
        data = {"spec": seen.neighbour_spec, "heard": heard, "probes_back": seen.probes_back,
                "counters": dict(counters)}
        if bad_key:
            return CheckResult("neighbours", "fail", f"keys of another team: {bad_key} packets failed the signature "
                               "or pair-tag check (another vehicle holds a keyring that is not this one's team)",
                               f"copy each vehicle's keyring of one `flightstack keys make` ({key_dir}) to its "
                               "companion", data)
        if clock:
            return CheckResult("neighbours", "fail", f"{clock} correctly signed packets have timestamps outside the "
                               "accepted window: the vehicles' clocks disagree", "synchronize every companion with "
                               "chrony to the ground PC", data)
        if heard:
            return CheckResult("neighbours", "pass", f"signed states of vehicles {heard} accepted", data=data)
        if seen.probes_back:
            return CheckResult("neighbours", "pass", f"own signed probe came back through the group ({seen.probes_back}"
                               " packets); no other vehicle heard yet (run preflight on them too)", data=data)
        return CheckResult("neighbours", "fail", f"nothing heard on {seen.neighbour_spec}",
                           "check the neighbours section (group/port, peers' addresses), that multicast passes the "
                           "access point, and that the other vehicles' companions are on", data)
