"""``flightstack preflight --site SITE --vehicle ID [--mission M] [--json]``: is this vehicle ready to fly here?

Run on the vehicle's companion, with the vehicle on the floor, disarmed, and the onboard process not running.
For ``duration_s`` (the site's ``preflight.duration_s``) :func:`run_preflight` watches the links the onboard
process will use, exactly as the site configures them (:mod:`flightstack.lab.site`):

- the PX4 link (:class:`~flightstack.bridge.px4.Px4Link`, the same ids as the onboard process): heartbeats,
  ``AUTOPILOT_VERSION`` (asked with ``MAV_CMD_REQUEST_MESSAGE``), the parameters the stack relies on
  (``PARAM_REQUEST_READ``), ``SYS_STATUS`` and ``LOCAL_POSITION_NED``;
- the mocap source: every pose of the vehicle's rigid body, with its capture and arrival times;
- PX4's vision input: each mocap pose is sent to PX4 as vision ``ODOMETRY`` at up to 50 Hz, as the onboard process
  does (:func:`~flightstack.bridge.setpoints.vision_odometry_message`);
- the neighbour channel (team missions): the vehicle's state (phase ``idle``) is broadcast signed at 10 Hz, and
  what arrives is verified; with multicast a second socket on the group checks that the own probe comes back.

Then each check is judged (:data:`CHECKS`); every result says what was seen and, when it fails, how to fix it:

``autopilot``
    A PX4 heartbeat arrived, from system id ``vehicle id + 1`` (what the onboard process talks to), disarmed.
``version``
    ``AUTOPILOT_VERSION`` answers with PX4 v1.14 or newer (``EKF2_EV_CTRL``, vision ``ODOMETRY`` routing and the
    rate setpoints the stack sends).
``COM_OF_LOSS_T``
    The offboard-loss timeout is in ``(0, offboard_loss_max_s]``: PX4 reacts quickly when the stack stops.
``COM_OBL_RC_ACT``
    The offboard-loss action is one the site accepts (land or hold in a mocap lab).
``EKF2_EV_CTRL``
    External-vision fusion includes horizontal and vertical position (and yaw if the site requires it).
``EKF2_HGT_REF``
    The height reference is vision (3); skipped when the autopilot has no such parameter.
``THR_MDL_FAC``
    PX4's thrust-curve factor matches the vehicle file's ``thrust_model_factor`` within 0.02 (needs the mission).
``mocap``
    Poses of the body arrive at ``mocap_min_rate_hz`` or more, and the vehicle stands level (a tilt above
    ``max_tilt_rad`` means a wrong up axis or rigid-body definition).
``mocap_latency``
    Relayed poses (capture stamps): median arrival minus capture at most ``mocap_max_latency_s``.
``vision``
    PX4 fuses the vision input: ``SYS_STATUS`` does not report the vision sensor unhealthy, and
    ``LOCAL_POSITION_NED`` (second half of the window) follows the mocap position within ``vision_max_error_m``.
``neighbours``
    Signed packets of other vehicles are accepted (or, with no other vehicle on, the own probe came back through
    the multicast group). Packets that fail signature verification mean a different key somewhere: "wrong signing
    key". Signing timestamps outside the accepted window mean unsynchronized clocks.
``clock``
    Relayed poses: the 5th percentile of (arrival - capture stamp) minus ``clock.expected_latency_s`` is within
    ``clock.max_offset_s``: the companion's clock agrees with the ground PC's.
``cpu``
    :func:`cpu_headroom`: a few hundred steps of the mission's NMPC for this vehicle, with ``cpu_neighbours``
    quadrotors in range and the mission's obstacles; the p99 step time is at most ``cpu_max_fraction`` of the
    control period.

A check whose input is missing (no autopilot, no mocap poses) is ``skip`` with the reason; the root cause is the
failing check. :attr:`PreflightReport.ok` (exit status 0) means no check failed.
"""

from flightstack.lab.preflight.cpu import cpu_check, cpu_headroom
from flightstack.lab.preflight.report import CHECKS, CheckResult, PreflightReport, format_report
from flightstack.lab.preflight.runner import run_preflight

__all__ = ["CHECKS", "CheckResult", "PreflightReport", "cpu_check", "cpu_headroom", "format_report", "run_preflight"]
