"""The fault scenarios of docs/reliability.md and their runner (``flightstack faults``).

Each :class:`Scenario` is one real ``flightstack fly`` run (the emulator and one onboard process per vehicle, as
separate OS processes over UDP) with some faults injected (:mod:`flightstack.faults.spec`), and what the stack is
expected to do, written down before it ran: in words (the table's "expected" column) and as an
:class:`~flightstack.faults.judge.Expectation`, against which :func:`~flightstack.faults.judge.judge` holds the run
folder. Most scenarios fly ``missions/faults_pass.yaml`` (two vehicles passing each other on lanes 1.8 m apart,
there and back, about 35 s from launch to landing); the neighbour-channel ones ``missions/faults_close.yaml`` (lanes
1.2 m apart: the barrier acts as they pass); the combined one the three-vehicle ``missions/lab_demo.yaml``.

:func:`run_scenarios` runs them one after the other (real-time processes: never two at once) into
``OUT/<name>/`` and writes each verdict next to the run (``verdict.json``); :func:`write_report` turns every verdict
found in ``OUT`` into the markdown page (the whole page: it is generated, not edited).

Emulator faults count their ``at_s`` from the vehicle's takeoff; the mission starts about 3.5 s after it, so
``at_s=8`` acts about 4.5 s into the mission, when the two vehicles pass each other. The other faults count on the
mission clock.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import shutil
import subprocess
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flightstack.comms.mavlink import PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_MAIN_AUTO
from flightstack.config import ConfigError, load_mission
from flightstack.faults import judge as j
from flightstack.faults.spec import LOCKSTEP_KINDS, FaultSpec, parse_faults

__all__ = ["MISSIONS_DIR", "SCENARIOS", "Scenario", "run_scenario", "run_scenarios", "select", "write_report"]

log = logging.getLogger(__name__)

#: The bundled missions (the repository's ``missions/``).
MISSIONS_DIR = Path(__file__).resolve().parents[2] / "missions"
_PASS = "faults_pass.yaml"
_CLOSE = "faults_close.yaml"
_LAB = "lab_demo.yaml"
_NOT_RUN = "not run"
_KILL_EMULATOR = "kill-emulator:at_s=4"
_TIME_FORGERY = "hostile:attack=time-forgery,to=0"
#: Below this emulator real-time factor a failing run is put down to the machine's load.
_LOADED_RTF = 0.97


@dataclass(frozen=True)
class Scenario:
    """One fault scenario.

    Attributes
    ----------
    name : str
        Short name (``--only``, the run folder).
    group : str
        What fails (neighbour channel, mocap, PX4 link, controller, process, hostile input, ...).
    fault : str
        The fault in words.
    faults : tuple of str
        The fault specifications given to ``flightstack fly``.
    expected : str
        What the stack must do, in words (written before the run).
    expect : Expectation
        The same, as checks.
    mission : str
        Mission file in :data:`MISSIONS_DIR`.
    note : str
        Why it fails, if it does and the cause is known (shown with a failing result), or a remark.
    """

    name: str
    group: str
    fault: str
    faults: tuple[str, ...]
    expected: str
    expect: j.Expectation = field(default_factory=j.Expectation)
    mission: str = _PASS
    note: str = ""

    @property
    def lockstep_capable(self) -> bool:
        """Whether every fault of the row acts on simulated time (:data:`~flightstack.faults.spec.LOCKSTEP_KINDS`)."""
        return all(FaultSpec.parse(text).kind in LOCKSTEP_KINDS for text in self.faults)


_LANDED_AFTER_FAILSAFE = ("landed after failsafe",)
_LANDED_AFTER_RELEASE = ("landed after released",)
_NORMAL = "Both vehicles fly every leg and land; no barrier violation, no collision; every process exits 0 with its " \
          "logs complete."


def _nominal(*checks: j.Check) -> j.Expectation:
    return j.Expectation(checks=checks)


SCENARIOS: tuple[Scenario, ...] = (
    Scenario("baseline", "none", "No fault (the reference run of missions/faults_pass.yaml).", (), _NORMAL),
    Scenario("baseline-close", "none", "No fault (the reference run of missions/faults_close.yaml).", (), _NORMAL,
             mission=_CLOSE),
    # ------------------------------------------------------------------------------------------ neighbour channel
    Scenario(
        "neighbours-loss-30", "neighbour channel", "30 % of the neighbour datagrams lost, every link, the whole run.",
        ("neighbours:loss=0.3,seed=1",),
        "The neighbour table bridges the gaps (it extrapolates a neighbour at constant velocity for up to 0.25 s, "
        "then grows it as a silent one); the barrier keeps its distance. " + _NORMAL,
        _nominal(j.check_counter(0, ("neighbour_counters", "accepted"), ">", 0, "accepted neighbour packets")),
        mission=_CLOSE),
    Scenario(
        "neighbours-delay-100ms", "neighbour channel", "Neighbour datagrams delayed 100 ms +- 50 ms (uniform), every "
        "link, the whole run.", ("neighbours:delay_s=0.1,jitter_s=0.05,seed=2",),
        "States arrive late but in order; the table extrapolates each from its own time stamp, so the barrier sees "
        "the neighbour where it is now. " + _NORMAL,
        _nominal(j.check_counter(0, ("neighbour_counters", "replayed"), "==", 0, "packets dropped as replays")),
        mission=_CLOSE),
    Scenario(
        "neighbours-reorder", "neighbour channel", "30 % of the neighbour datagrams swap places with the next one "
        "(5 ms delay), every link.", ("neighbours:reorder=0.3,delay_s=0.005,seed=3",),
        "A datagram older than one already accepted fails the signing-time check and is dropped as a replay (no "
        "state goes back in time); the newer ones suffice. " + _NORMAL,
        _nominal(j.check_counter(0, ("neighbour_counters", "replayed"), ">", 0, "packets dropped as replays")),
        mission=_CLOSE),
    Scenario(
        "neighbours-duplicate", "neighbour channel", "30 % of the neighbour datagrams arrive twice, every link.",
        ("neighbours:duplicate=0.3,seed=4",),
        "The second copy fails the signing-time check (same time stamp) and is dropped. " + _NORMAL,
        _nominal(j.check_counter(0, ("neighbour_counters", "replayed"), ">", 0, "duplicates dropped as replays")),
        mission=_CLOSE),
    Scenario(
        "neighbours-corrupt", "neighbour channel", "One byte of 10 % of the neighbour datagrams changed, every link.",
        ("neighbours:corrupt=0.1,seed=5",),
        "A changed byte breaks the packet's CRC or signature: the packet is dropped and counted, never decoded into a "
        "state. " + _NORMAL,
        _nominal(j.check_counter(0, ("neighbour_counters", "bad_signature"), ">", 0, "packets with a bad signature")),
        mission=_CLOSE),
    Scenario(
        "neighbour-silent", "neighbour channel", "Vehicle 1's broadcasts stop reaching vehicle 0 from 2 s into the "
        "mission (v1 still hears v0).", ("neighbours:from=1,to=0,loss=1,at_s=2",),
        "v0 keeps v1 in its constraints as a silent neighbour whose possible position grows at v_max: it gives way "
        "(slows or stops) rather than pass blindly; v1, which still hears v0, avoids it. No collision, no barrier "
        "violation; both land, v0 possibly without finishing its legs.",
        j.Expectation(legs={"v0": 0}, checks=(j.check_saw_silent(0, 1),)), mission=_CLOSE),
    # ------------------------------------------------------------------------------------------ hostile input
    Scenario(
        "hostile-wrong-key", "hostile input", "An attacker sends v0 forged states of v1 at 50 Hz, signed with another "
        "key, every other one time-stamped 30 s ahead, placed on v0's lane.", ("hostile:attack=wrong-key,to=0",),
        "Every forged packet fails the signature check before it can change any state (the future time stamps do "
        "not lock the real v1 out); v0 never sees the phantom. " + _NORMAL,
        _nominal(j.check_counter(0, ("neighbour_counters", "bad_signature"), ">", 0, "forged packets rejected"),
                 j.check_counter(0, ("neighbour_counters", "accepted"), ">", 100, "genuine packets accepted"),
                 j.check_no_foreign_neighbours(0)), mission=_CLOSE),
    Scenario(
        "hostile-replay", "hostile input", "An attacker records every vehicle's broadcasts and sends them to both "
        "vehicles again 1 s later.", ("hostile:attack=replay",),
        "Replayed packets carry old signing times: dropped as replays; the states used stay the fresh ones. "
        + _NORMAL,
        _nominal(j.check_counter(0, ("neighbour_counters", "replayed"), ">", 0, "replays dropped"),
                 j.check_counter(1, ("neighbour_counters", "replayed"), ">", 0, "replays dropped")), mission=_CLOSE),
    Scenario(
        "hostile-junk", "hostile input", "An attacker sends each vehicle, 100 times a second: random bytes, a "
        "1600-byte datagram, a truncated packet and an unsigned state from a fake vehicle id (20..249, cycling).",
        ("hostile:attack=junk,rate_hz=100",),
        "Everything is dropped and counted (oversized unread, malformed, unsigned); no fake id enters the neighbour "
        "table; the loop keeps its rate. " + _NORMAL,
        _nominal(j.check_counter(0, ("neighbour_counters", "unsigned"), ">", 0, "unsigned packets dropped"),
                 j.check_counter(0, ("neighbour_counters", "oversized"), ">", 0, "oversized datagrams dropped"),
                 j.check_no_foreign_neighbours(0), j.check_no_foreign_neighbours(1)), mission=_CLOSE),
    Scenario(
        "insider-impersonation", "hostile input", "A holder of the console's keyring (the team's signing key and "
        "the console's own pair keys) sends v0 states of v1 at 50 Hz, correctly signed at the right time, placed on "
        "v0's lane.", ("hostile:attack=insider,to=0",),
        "Every forged datagram passes the signature check but fails v0's pair tag (made with the console's pair key, "
        "not v1's): dropped before any state or stream time is stored; v0 never takes the phantom and keeps v1's "
        "genuine states. " + _NORMAL,
        _nominal(j.check_counter_covers_attacker(0, ("neighbour_counters", "bad_tag"), "hostile:attack=insider,to=0",
                                                 ("impersonated",), 0.8, "forged datagrams failing the pair tag"),
                 j.check_counter(0, ("neighbour_counters", "authenticated"), ">", 1000, "genuine datagrams taken"),
                 j.check_saw_silent(0, 1, present=False), j.check_no_foreign_neighbours(0)), mission=_CLOSE),
    Scenario(
        "future-timestamp", "hostile input", "A copy of v1's own keyring (a cloned companion) sends v0 states of v1 "
        "at 50 Hz with times inside the old 5 s window but outside today's, in turn: signed 0.3-4.9 s ahead; signed "
        "now, the state stamped that far ahead; signed that far behind on v1's own stream; and on a new stream.",
        ("hostile:attack=time-forgery,to=0",),
        "Each kind is dropped by its own check: signing time beyond the 0.05 s window ahead (future), state time not "
        "its signing time (state_time_mismatch), older than v1's last packet (replayed), a new stream more than "
        "0.25 s behind (too_old). None locks v1's genuine stream out: v0 keeps taking v1's states and never holds it "
        "as silent. " + _NORMAL,
        _nominal(*(j.check_counter_covers_attacker(0, ("neighbour_counters", counter), _TIME_FORGERY, (sent,), 0.8,
                                                   f"{label} dropped as {counter}", unit)
                   for counter, sent, label, unit in (
                       ("future", "signed_ahead", "signed ahead", "packets"),
                       ("state_time_mismatch", "stamped_ahead", "stamped ahead", "states"),
                       ("replayed", "signed_behind_own_stream", "signed behind", "packets"),
                       ("too_old", "signed_behind_new_stream", "new streams behind", "packets"))),
                 j.check_counter(0, ("neighbour_counters", "authenticated"), ">", 1000, "genuine datagrams taken"),
                 j.check_saw_silent(0, 1, present=False)), mission=_CLOSE),
    Scenario(
        "clock-skew", "clock", "v1's companion clock runs 30 ms ahead of v0's, the whole run: its neighbour "
        "channel signs and stamps in v0's future, and judges v0's packets by its own clock.",
        ("clock-skew:vehicle=1,offset_s=0.03",),
        "Inside the 0.05 s window both take each other's states; each measures the other's offset from the signing "
        "times (v0: v1 about 30 ms ahead, less the delivery time; v1: v0 about 30 ms behind), so a skew that grows "
        "shows before it drops packets. " + _NORMAL,
        _nominal(j.check_clock_lead(0, 1, 0.03, 0.01), j.check_clock_lead(1, 0, -0.03, 0.01),
                 j.check_counter(0, ("neighbour_counters", "future"), "==", 0, "packets beyond the window"),
                 j.check_counter(0, ("neighbour_counters", "authenticated"), ">", 1000, "v1's datagrams taken"),
                 j.check_counter(1, ("neighbour_counters", "authenticated"), ">", 1000, "v0's datagrams taken")),
        mission=_CLOSE),
    # ------------------------------------------------------------------------------------------ mocap
    Scenario(
        "mocap-dropout-50ms", "mocap", "No mocap frames for v0 for 50 ms, as the vehicles pass each other.",
        ("mocap-dropout:vehicle=0,at_s=8,for_s=0.05",),
        "The EKF predicts on the IMU through the gap (health 'dropout' after 0.1 s at most, never 'lost'); nothing "
        "else changes. " + _NORMAL, _nominal(j.check_phase(0, "failsafe", present=False))),
    Scenario(
        "mocap-dropout-1s", "mocap", "No mocap frames for v0 for 1 s, as the vehicles pass each other.",
        ("mocap-dropout:vehicle=0,at_s=8,for_s=1",),
        "0.5 s into the gap v0's estimate is 'lost': the stack fails safe, asks PX4 to land (AUTO.LAND) and tells "
        "its neighbour; v1 avoids the landing v0 and flies on. No collision, no violation; v0 exits 1 ('landed "
        "after failsafe'), v1 lands normally.",
        j.Expectation(exits={"v0": 1}, reasons={"v0": _LANDED_AFTER_FAILSAFE}, legs={"v0": 0},
                      checks=(j.check_phase(0, "failsafe"),
                              j.check_mode(0, PX4_MAIN_AUTO, PX4_AUTO_LAND, "AUTO.LAND")))),
    Scenario(
        "mocap-outlier-2m", "mocap", "v0's mocap position jumps 2 m along x for 0.1 s (about 10 frames), as the "
        "vehicles pass.", ("mocap-outlier:vehicle=0,at_s=8,for_s=0.1,offset_m=2",),
        "The EKF's chi-square gate rejects every outlier (none is forwarded to PX4 as vision); the estimate and "
        "the flight are unaffected. " + _NORMAL,
        _nominal(j.check_counter_covers_emulator(0, ("estimator_counters", "gated"), "fault_mocap-outlier_frames",
                                                 "mocap samples gated, of the frames displaced"),
                 j.check_phase(0, "failsafe", present=False))),
    Scenario(
        "mocap-frozen", "mocap", "v0's mocap frames keep coming for 1 s with the time stamp of the first one (a stuck "
        "mocap clock), as the vehicles pass.", ("mocap-frozen:vehicle=0,at_s=8,for_s=1",),
        "A frame no newer than the last fused one is a duplicate, not news: the estimate ages as in a dropout, is "
        "'lost' after 0.5 s and the stack fails safe (PX4 lands v0); v1 flies on. No collision, no violation.",
        j.Expectation(exits={"v0": 1}, reasons={"v0": _LANDED_AFTER_FAILSAFE}, legs={"v0": 0},
                      checks=(j.check_counter(0, ("estimator_counters", "duplicate"), ">", 0, "frozen frames dropped"),
                              j.check_phase(0, "failsafe")))),
    Scenario(
        "mocap-wrong-body", "mocap", "For 1 s v0 is sent v1's pose instead of its own (a mislabelled rigid body), as "
        "the vehicles pass.", ("mocap-wrong-body:vehicle=0,body=1,at_s=8,for_s=1",),
        "The foreign pose is 1.8 m or more from v0's prediction: gated. The estimate must not follow it: it ages, "
        "is 'lost' after 0.5 s and the stack fails safe (PX4 lands v0); v1 flies on. No collision, no violation.",
        j.Expectation(exits={"v0": 1}, reasons={"v0": _LANDED_AFTER_FAILSAFE}, legs={"v0": 0},
                      checks=(j.check_counter(0, ("estimator_counters", "gated"), ">", 0, "foreign poses gated"),
                              j.check_counter(0, ("estimator_counters", "reinit_refused"), ">", 0,
                                              "re-initializations on the foreign pose refused"),
                              j.check_phase(0, "failsafe")))),
    Scenario(
        "mocap-link-lossy", "mocap", "v0's mocap stream over a poor network: 20 % loss, 5 ms +- 5 ms delay, 5 % "
        "duplicates, the whole run.", ("mocap-link:vehicle=0,loss=0.2,delay_s=0.005,jitter_s=0.005,duplicate=0.05,"
                                        "seed=6",),
        "Lost frames are bridged by the IMU, duplicates are dropped by the EKF, the delay is compensated by fusing at "
        "the capture time. " + _NORMAL,
        _nominal(j.check_counter(0, ("estimator_counters", "duplicate"), ">", 0, "duplicate frames dropped"),
                 j.check_phase(0, "failsafe", present=False))),
    # ------------------------------------------------------------------------------------------ PX4 link
    Scenario(
        "setpoint-stream-loss", "PX4 link", "From 4 s into the mission nothing v0 sends reaches its autopilot "
        "(setpoints, vision, heartbeats); the autopilot's telemetry still reaches v0.",
        ("px4-link:vehicle=0,direction=up,loss=1,at_s=4",),
        "After COM_OF_LOSS_T (1 s) PX4's offboard-loss failsafe engages; with vision gone too, it lands (AUTO.LAND). "
        "v0 sees the autopilot leave OFFBOARD, stops commanding for good ('released') and exits once PX4 has "
        "landed and disarmed it (exit 1). v1 avoids the landing v0 and flies on. No collision, no violation.",
        j.Expectation(exits={"v0": 1}, reasons={"v0": _LANDED_AFTER_RELEASE}, legs={"v0": 0},
                      checks=(j.check_mode(0, PX4_MAIN_AUTO, PX4_AUTO_LAND, "AUTO.LAND"),
                              j.check_stopped_commanding(0, ("released",))))),
    Scenario(
        "px4-link-lossy", "PX4 link", "v0's PX4 link loses 5 % of the datagrams both ways, with 2 ms +- 2 ms delay, "
        "the whole run.", ("px4-link:vehicle=0,loss=0.05,delay_s=0.002,jitter_s=0.002,seed=7",),
        "Commands are retransmitted until acknowledged; a lost setpoint or IMU sample is replaced by the next one 10 "
        "ms later. " + _NORMAL),
    Scenario(
        "pilot-mode-change", "PX4 link", "The pilot switches v0's autopilot to hold as the vehicles pass, then to land "
        "5 s later.", ("pilot-mode:vehicle=0,at_s=8,mode=hold", "pilot-mode:vehicle=0,at_s=13,mode=land"),
        "v0 sees the autopilot leave OFFBOARD, stops commanding for good and never takes the vehicle back "
        "('released'); PX4 holds, then lands it; v0 exits 1 ('landed after released'). v1 avoids the hovering v0 "
        "and flies on. No collision, no violation.",
        j.Expectation(exits={"v0": 1}, reasons={"v0": _LANDED_AFTER_RELEASE}, legs={"v0": 0},
                      checks=(j.check_mode(0, PX4_MAIN_AUTO, PX4_AUTO_LOITER, "AUTO.LOITER"),
                              j.check_stopped_commanding(0, ("released",))))),
    Scenario(
        "autopilot-reboot", "PX4 link", "v0's autopilot reboots in flight as the vehicles pass (silent for 2 s, "
        "motors off, back disarmed with its clock restarted).", ("reboot:vehicle=0,at_s=8,for_s=2",),
        "v0 falls (nothing onboard can prevent it; a hard landing). When the autopilot is back, disarmed, the stack "
        "stops commanding and never re-arms; it exits 1. v1 flies on. No collision between vehicles.",
        j.Expectation(exits={"v0": 1}, reasons={"v0": _LANDED_AFTER_RELEASE}, legs={"v0": 0}, hard_landings=("v0",),
                      checks=(j.check_hard_landing(0, True), j.check_stopped_commanding(0, ("released", "landed"))))),
    Scenario(
        "autopilot-reboot-preflight", "PX4 link", "v0's autopilot reboots on the ground 0.5 s after it first spoke "
        "(silent for 2 s).", ("reboot:vehicle=0,at_s=0.5,for_s=2,clock=world",),
        "The stack keeps retrying its commands until the autopilot answers again, then enters OFFBOARD, arms and "
        "flies; v1 waits at its start for the team. " + _NORMAL,
        _nominal(j.check_emulator_counter(0, "reboots", "==", 1, "reboots"))),
    # ------------------------------------------------------------------------------------------ controller
    Scenario(
        "qp-failure", "controller", "Every QP of v0's NMPC fails for 0.3 s (30 control steps), as the vehicles pass.",
        ("qp-fail:vehicle=0,at_s=4.5,for_s=0.3",),
        "The NMPC never leaves the vehicle without a command: it replays its last plan for 0.1 s, then the braking "
        "fallback takes over, and the NMPC resumes afterwards. " + _NORMAL,
        _nominal(j.check_counter(0, ("counters", "status_braking"), ">", 0, "braking steps"),
                 j.check_counter(0, ("counters", "status_reused"), ">", 0, "steps on the replayed plan"))),
    Scenario(
        "nan-estimate", "controller", "v0's state estimate is NaN for 0.1 s (10 control steps), as the vehicles pass.",
        ("nan-estimate:vehicle=0,at_s=4.5,for_s=0.1",),
        "The NMPC rejects the non-finite state and the braking fallback commands a level attitude and hover thrust; "
        "no non-finite number reaches PX4; the NMPC resumes. " + _NORMAL,
        _nominal(j.check_setpoints_finite(0), j.check_counter(0, ("counters", "status_braking"), ">", 0,
                                                               "braking steps"))),
    # ------------------------------------------------------------------------------------------ process
    Scenario(
        "kill-onboard", "process", "kill -9 of v1's onboard process 4 s into the mission.", ("kill:vehicle=1,at_s=4",),
        "v1's autopilot loses its setpoint stream and its vision: PX4's failsafe lands and disarms it. v0 holds v1 as "
        "a silent neighbour, avoids it, flies every leg and lands. No collision, no violation; v1's logs read up to "
        "the kill, every other log is complete.",
        j.Expectation(exits={"v1": -9}, killed=("v1",), legs={"v1": 0},
                      checks=(j.check_mode(1, PX4_MAIN_AUTO, PX4_AUTO_LAND, "AUTO.LAND"), j.check_saw_silent(0, 1)))),
    Scenario(
        "kill-emulator", "process", "kill -9 of the emulator (every autopilot and the mocap) 4 s into the mission.",
        (_KILL_EMULATOR,),
        "Each onboard process sees the heartbeats stop: after 3 s the link is lost (no more setpoints), after 10 s "
        "more it gives up and exits by itself (1, 'link_lost_final') with complete logs. The ground truth is read up "
        "to the kill: no collision, no violation until then.",
        j.Expectation(exits={"emulator": -9, "v0": 1, "v1": 1}, killed=("emulator",), legs={"v0": 0, "v1": 0},
                      reasons={"v0": ("link_lost_final",), "v1": ("link_lost_final",)},
                      checks=(j.check_ended_within(0, _KILL_EMULATOR, 16.0),
                              j.check_ended_within(1, _KILL_EMULATOR, 16.0)))),
    # ------------------------------------------------------------------------------------------ host
    Scenario(
        "emulator-stall", "host", "The emulator's loop stops for 0.3 s of wall time at world time 14 s, with both "
        "vehicles in the air (an overloaded or suspended host).", ("stall:at_s=14,for_s=0.3",),
        "The world catches up 0.1 s and gives up the other 0.2 s (logged, counted); every stamp it sends moves on "
        "with it, so the onboard estimators see late mocap, not a lost one, and neither vehicle fails safe. "
        + _NORMAL,
        _nominal(j.check_emulator_loop("slips", ">=", 1, "slips"),
                 j.check_emulator_loop("slipped_s", "<", 0.3, "seconds given up"),
                 j.check_phase(0, "failsafe", present=False), j.check_phase(1, "failsafe", present=False))),
    # ------------------------------------------------------------------------------------------ combined
    Scenario("baseline-lab", "none", "No fault (the reference run of missions/lab_demo.yaml, three vehicles).", (),
             "Every vehicle flies its 4 legs and lands; no barrier violation, no collision; every process exits 0 "
             "with its logs complete.", mission=_LAB),
    Scenario(
        "failed-neighbour-near-goal", "combined", "On the close lanes, v0's mocap drops out for 1 s as the vehicles "
        "pass: v0 fails safe and lands right next to v1's lane, about 2 m from v1's goal.",
        ("mocap-dropout:vehicle=0,at_s=8,for_s=1",),
        "v0 fails safe and lands (exit 1, 'landed after failsafe'). v1 keeps v0's last good state as a hazard (v0 "
        "stops broadcasting once it has landed); it may not reach its goal, but it must not hover forever: it "
        "lands by itself, exit 0. No collision, no violation.",
        j.Expectation(exits={"v0": 1}, reasons={"v0": _LANDED_AFTER_FAILSAFE}, legs={"v0": 0, "v1": 0},
                      checks=(j.check_phase(0, "failsafe"), j.check_saw_silent(1, 0))),
        mission=_CLOSE),
    Scenario(
        "network-partition", "combined", "The three-vehicle lab mission with v0 cut off from v1 and v2, both ways, "
        "for 3 s from 6 s into the mission (a partition of the team's network; v1 and v2 still hear each other).",
        ("neighbours:from=0,loss=1,at_s=6,for_s=3", "neighbours:to=0,loss=1,at_s=6,for_s=3"),
        "Each side holds the other as silent neighbours whose possible positions grow at v_max, and gives way to "
        "them rather than pass blindly; once the network heals the fresh states replace them. No collision, no "
        "barrier violation; every vehicle lands and every process exits 0, possibly without finishing its legs.",
        j.Expectation(legs={"v0": 0, "v1": 0, "v2": 0},
                      checks=(j.check_saw_silent(0, 1), j.check_saw_silent(1, 0), j.check_saw_silent(2, 0))),
        mission=_LAB),
    Scenario(
        "lab-demo-loss-delay", "combined", "The three-vehicle lab mission (missions/lab_demo.yaml, 4 legs past two "
        "obstacles) with 30 % neighbour loss and 100 ms neighbour delay on every link, the whole run.",
        ("neighbours:loss=0.3,delay_s=0.1,seed=8",),
        "Zero collisions; the barrier violations are stated (the delayed, thinned neighbour information may cost "
        "some margin). Every vehicle flies its 4 legs and lands; every process exits 0 with its logs complete.",
        j.Expectation(max_violations=None), mission=_LAB),
)


def select(names: Sequence[str] | None) -> list[Scenario]:
    """The scenarios called ``names`` (all when ``None`` or empty), in table order.

    Raises
    ------
    ConfigError
        On an unknown name.
    """
    known = {s.name: s for s in SCENARIOS}
    for name in names or ():
        if name not in known:
            raise ConfigError("unknown scenario", key_path="--only", value=name, allowed=", ".join(known))
    return [s for s in SCENARIOS if not names or s.name in names]


def run_scenario(scenario: Scenario, out_dir: str | os.PathLike[str], *, lockstep: bool = False,
                 seeds: int = 1) -> dict[str, Any]:
    """Fly one scenario ``seeds`` times into ``OUT/<name>/`` (replacing an older run there) and judge each run.

    With ``lockstep`` a row whose faults all act on simulated time (:attr:`Scenario.lockstep_capable`) flies in
    lockstep; the others fly in real time (the verdict says which). Run ``k`` (seed ``k``) goes to
    ``OUT/<name>/seed<k>/`` when ``seeds > 1``, else to ``OUT/<name>/``.

    Returns
    -------
    dict
        The verdict (also written to ``OUT/<name>/verdict.json``): ``name``, ``passed`` (every run passed),
        ``happened``, ``failures``, ``details`` (of the first failed run, else of the first), ``runs`` (each run's
        seed, passed, failures), ``passed_runs``, ``lockstep``, ``load_avg`` (1-minute load average before and
        after), ``wall_s``.
    """
    from flightstack.fly import FlyConfig, fly

    mission_path = MISSIONS_DIR / scenario.mission
    mission = load_mission(mission_path)
    faults = parse_faults(scenario.faults)
    in_lockstep = lockstep and scenario.lockstep_capable
    run_dir = Path(out_dir) / scenario.name
    if run_dir.exists():
        shutil.rmtree(run_dir)
    load_before = os.getloadavg()[0]
    start = time.time()
    verdicts = []
    for seed in range(seeds):
        folder = run_dir / f"seed{seed}" if seeds > 1 else run_dir
        log.warning("fault scenario %s (seed %d%s): %s", scenario.name, seed, ", lockstep" if in_lockstep else "",
                    "; ".join(scenario.faults) or "no fault")
        fly(FlyConfig(mission_path=mission_path, out_dir=folder, faults=faults, seed=seed, lockstep=in_lockstep))
        verdict = j.judge(j.Run(folder, mission), scenario.expect, faults)
        verdicts.append(verdict)
    result = {"name": scenario.name, **_tally(range(seeds), verdicts), "lockstep": in_lockstep, "commit": _commit(),
              "load_avg": [round(load_before, 2), round(os.getloadavg()[0], 2)],
              "wall_s": round(time.time() - start, 1)}
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "verdict.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    return result


def _tally(seeds: Iterable[int], verdicts: Sequence[j.Verdict]) -> dict[str, Any]:
    """The verdict fields of a row's runs: passed (every run), what the first failed run (else the first) showed,
    each run's outcome, the passes."""
    shown = next((v for v in verdicts if not v.passed), verdicts[0])
    return {"passed": all(v.passed for v in verdicts), "happened": shown.happened, "failures": shown.failures,
            "details": shown.details,
            "runs": [{"seed": seed, "passed": v.passed, "failures": v.failures}
                     for seed, v in zip(seeds, verdicts, strict=True)],
            "passed_runs": sum(1 for v in verdicts if v.passed)}


def rejudge_scenario(scenario: Scenario, out_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """Judge the runs already in ``OUT/<name>/`` again with the current checks (a run is judged from its folder
    alone); the verdict keeps the runs' ``commit`` and adds ``judged_by``. ``None`` when the row has no verdict.
    """
    run_dir = Path(out_dir) / scenario.name
    path = run_dir / "verdict.json"
    if not path.exists():
        return None
    old = json.loads(path.read_text())
    mission = load_mission(MISSIONS_DIR / scenario.mission)
    faults = parse_faults(scenario.faults)
    seeds = [int(r["seed"]) for r in old.get("runs") or [{"seed": 0}]]
    folders = [run_dir / f"seed{seed}" for seed in seeds] if len(seeds) > 1 else [run_dir]
    verdicts = [j.judge(j.Run(folder, mission), scenario.expect, faults) for folder in folders]
    result = {**old, **_tally(seeds, verdicts), "judged_by": _commit()}
    path.write_text(json.dumps(result, indent=2, default=str) + "\n")
    return result


def run_scenarios(scenarios: Sequence[Scenario], out_dir: str | os.PathLike[str], *, lockstep: bool = False,
                  seeds: int = 1, on_result: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run scenarios one after the other (see :func:`run_scenario`); ``on_result`` is called after each."""
    results = []
    for scenario in scenarios:
        result = run_scenario(scenario, out_dir, lockstep=lockstep, seeds=seeds)
        results.append(result)
        if on_result is not None:
            on_result(result)
    return results


def _verdicts(out_dir: Path) -> dict[str, dict[str, Any]]:
    found = {}
    for scenario in SCENARIOS:
        path = out_dir / scenario.name / "verdict.json"
        if path.exists():
            try:
                found[scenario.name] = json.loads(path.read_text())
            except ValueError:
                continue
    return found


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _code(specs: Sequence[str]) -> str:
    return "<br>".join(f"`{s}`" for s in specs) if specs else "-"


def write_report(path: str | os.PathLike[str], out_dir: str | os.PathLike[str]) -> str:
    """Write the reliability page from the verdicts in ``out_dir`` (every scenario; those without a verdict say so).

    Parameters
    ----------
    path : str or Path
        The markdown file (``docs/reliability.md``).
    out_dir : str or Path
        Where :func:`run_scenarios` put the runs.

    Returns
    -------
    str
        The page.
    """
    verdicts = _verdicts(Path(out_dir))
    passed = sum(1 for v in verdicts.values() if v["passed"])
    any_lockstep = any(v.get("lockstep") for v in verdicts.values())
    seeds = max((len(v.get("runs") or [{}]) for v in verdicts.values() if v.get("lockstep")), default=1)
    commits = sorted({str(v["commit"]) for v in verdicts.values() if v.get("commit")})
    judges = sorted({str(v["judged_by"]) for v in verdicts.values() if v.get("judged_by")})
    loads = [x for v in verdicts.values() for x in v.get("load_avg", [])]
    wall = sum(float(v.get("wall_s") or 0.0) for v in verdicts.values())
    lines = [
        "# Reliability: fault scenarios",
        "",
        "<!-- Generated by `flightstack faults --doc docs/reliability.md` (flightstack/faults/scenarios.py): do not "
        "edit by hand, change the scenarios and regenerate. -->",
        "",
        "Each run of a row is one real `flightstack fly` run: the emulator and one onboard process per vehicle as "
        "separate OS processes talking MAVLink over UDP, with the faults of the row injected by the layer they belong "
        "to (the "
        "emulator, an onboard process, or `fly` itself with impairment proxies, attackers and `kill -9`; see "
        "`flightstack/faults/spec.py`). The expected behaviour was written down before the run; the run is judged "
        "from its folder alone: barrier violations and collisions on the emulator's ground truth, the legs flown, "
        "how every process ended (exit code and, for onboard processes, the exit reason), whether every log "
        "(`onboard.log`, `onboard.json`, the vehicle tables, every `.tlog`, the ground truth) reads to its end, "
        "whether each fault visibly took effect, and the row's own checks. "
        + (f"Rows whose faults act on simulated time flew in lockstep (`fly --lockstep`: the emulator owns time, so a "
           f"run depends on its seed alone, not on the machine's load), {seeds} runs each with seeds 0 to "
           f"{seeds - 1}, and say 'k of {seeds} pass (lockstep)'; the other rows' faults (network impairment, "
           "attackers, kills, a stalled emulator, an autopilot reboot) act on the wall clock, and they flew in real "
           "time, as many runs as their result says." if any_lockstep else
           "Every row flew in real time, as many runs as its result says (one unless it says otherwise)."),
        "",
        "Code: " + (", ".join(f"commit {c}" for c in commits) if commits else "commit not recorded")
        + (f"; judged by commit {', '.join(judges)}" if judges else "") + ".",
        "",
        "Missions: two vehicles pass each other, there and back, on lanes 1.8 m apart (`missions/faults_pass.yaml`, "
        "the default) or 1.2 m apart (`missions/faults_close.yaml`, where each one's barrier to the other is active "
        "as they pass: the neighbour-channel and hostile-input rows); the mocap, controller and autopilot faults "
        "strike as they pass. Emulator faults count `at_s` from the vehicle's takeoff (the mission starts about 3.5 s "
        "later), the others on the mission clock.",
        "",
        f"Result: **{passed} of {len(SCENARIOS)} scenarios pass**"
        + (f"; {len(SCENARIOS) - len(verdicts)} not run" if len(verdicts) < len(SCENARIOS) else "")
        + f". The runs, flown one at a time, took {wall / 60.0:.0f} min of wall time in all; 1-minute load average "
        + (f"{min(loads):.1f} to {max(loads):.1f}" if loads else "unknown")
        + f" on {os.cpu_count()} cores (the real-time processes need most of two: on a loaded machine the emulator "
        "falls behind real time, which a row then states).",
        "",
        "| # | Scenario | Fault | Expected behaviour | What happened | Result |",
        "|---|---|---|---|---|---|",
    ]
    for n, scenario in enumerate(SCENARIOS, start=1):
        verdict = verdicts.get(scenario.name)
        fault = f"**{scenario.group}.** {scenario.fault}<br>{_code(scenario.faults)}"
        if scenario.mission != _PASS:
            fault += f"<br>mission `missions/{scenario.mission}`"
        if verdict is None:
            happened, result = _NOT_RUN, _NOT_RUN
        else:
            happened = verdict["happened"]
            result = "pass" if verdict["passed"] else "**FAIL**: " + "; ".join(verdict["failures"])
            runs = verdict.get("runs") or [{}]
            if len(runs) > 1 or verdict.get("lockstep"):
                clock = "lockstep" if verdict.get("lockstep") else "real time"
                result = f"{verdict['passed_runs']} of {len(runs)} pass ({clock})" \
                    + ("" if verdict["passed"] else "; first failure: " + "; ".join(verdict["failures"]))
        lines.append(f"| {n} | `{scenario.name}` | {_cell(fault)} | {_cell(scenario.expected)} | {_cell(happened)} "
                     f"| {_cell(result)} |")
    combined, reference = verdicts.get("lab-demo-loss-delay"), verdicts.get("baseline-lab")
    lines += ["", "## The lab mission with 30 % neighbour loss and 100 ms delay", ""]
    if combined is None:
        lines.append("Not run yet.")
    else:
        d = combined["details"]
        lines.append(f"Three vehicles, `missions/lab_demo.yaml`, every neighbour link losing 30 % of the datagrams and "
                     f"delaying the rest by 100 ms: **{d.get('collisions')} collisions, {d.get('violations')} barrier "
                     f"violations**, smallest margin to the barrier distance {_margin(d.get('min_margin_m'))}, legs "
                     f"flown {_legs(d.get('legs'))}; "
                     f"{'as expected' if combined['passed'] else 'not as expected: ' + '; '.join(combined['failures'])}"
                     ".")
        if reference is not None:
            r = reference["details"]
            lines.append(f"Without faults (`baseline-lab`): {r.get('collisions')} collisions, {r.get('violations')} "
                         f"barrier violations, smallest margin {_margin(r.get('min_margin_m'))}, legs flown "
                         f"{_legs(r.get('legs'))}.")
    failed = [s for s in SCENARIOS if s.name in verdicts and not verdicts[s.name]["passed"]]
    if failed:
        lines += ["", "## Open failures", "",
                  "Why each failing row fails, as far as it is known (the failed checks are in the table):", ""]
        lines += [f"- `{s.name}`: {s.note or _load_note(verdicts[s.name]) or 'not analysed yet.'}" for s in failed]
    lines += ["", f"Generated {_dt.date.today().isoformat()} by `flightstack faults --doc docs/reliability.md` (the "
              "run folders and each one's `verdict.json` are in its `--out` folder, `runs/faults/` by default).", ""]
    text = "\n".join(lines)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text)
    return text


def _commit() -> str:
    """The short commit of the repository this package runs from, with ``+changes`` when the tree differs from it;
    ``unknown`` outside a git checkout."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "flightstack", "missions",
                                "vehicles"], capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{head}+changes" if dirty else head


def _load_note(verdict: dict[str, Any]) -> str:
    """The likely cause of a failure in a run whose emulator fell behind real time (empty otherwise)."""
    rtf = (verdict.get("details") or {}).get("real_time_factor")
    if rtf is None or rtf >= _LOADED_RTF:
        return ""
    load = max(verdict.get("load_avg") or [0.0])
    return (f"the machine was loaded (emulator real-time factor {rtf:.2f}, load average {load:.1f}): the emulator "
            "slips to catch up, the onboard EKF gates mocap samples whose timing no longer fits the IMU and the state "
            "estimate is lost, so the stack fails safe (lands) before or instead of the fault. Rerun on a quiet "
            "machine.")


def _legs(legs: Any) -> str:
    return ", ".join(f"{name} {n}" for name, n in (legs or {}).items()) or "none"


def _margin(value: Any) -> str:
    return f"{float(value):.2f} m" if isinstance(value, (int, float)) else "unknown"
