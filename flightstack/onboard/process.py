"""One vehicle's onboard process: estimator -> neighbour table -> ECBF-NMPC -> PX4 setpoints, at the control rate.

``flightstack onboard --mission MISSION --vehicle ID [--px4 CONN] [--mocap SOURCE] [--neighbours SPEC]`` runs
:class:`Onboard`. One thread, one loop; every control tick (``controller.rate_hz``, 100 Hz in the paper's
missions):

1. read the PX4 link (heartbeat, acknowledgements, HIGHRES_IMU -> estimator), the mocap source (pose ->
   estimator, and forwarded to PX4 as vision input in NED/FRD, which EKF2 needs to arm and to run its failsafes) and
   the neighbour channel (verified states -> neighbour table);
2. predict the state estimate to now;
3. advance the offboard state machine (:mod:`flightstack.bridge.offboard`) and the flight phase;
4. while the stack owns the vehicle: the NMPC's thrusts for the phase's reference, with every neighbour (the table
   extrapolates them, grows silent ones) and the mission's obstacles; the detection ranges are applied in the
   NMPC; the thrusts become an attitude-rate or actuator setpoint (:mod:`flightstack.bridge.setpoints`);
5. broadcast the own state to the neighbours; log one row of the vehicle table.

Flight phases (:mod:`flightstack.onboard.phases`): ``idle`` -> ``takeoff`` -> ``ready`` (until the team starts: at
``--start-at`` if given; with ``--start operator`` at the instant of the ground console's signed team start
(:mod:`flightstack.comms.team_start`); else, ``--start auto``, when every vehicle of the mission is ready or
flying, or after ``ready_timeout_s``) -> ``mission`` -> ``descend`` -> ``landing`` -> ``landed``; ``released`` and
``failsafe`` when the stack stopped commanding.

The run folder (``--out``) gets ``onboard.log``, ``px4.tlog`` (both directions of the PX4 link),
``neighbours.tlog`` (what was sent), ``vehicle_<id>.csv`` (one row per control tick, flushed every second so a
killed process loses at most a second) and ``onboard.json`` (phases, loop rate, latency and solve-time
percentiles, counters), written when the process ends.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import selectors
import signal
import time
from collections import Counter
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from flightstack.bridge.offboard import OffboardState, OffboardStateMachine
from flightstack.bridge.px4 import Px4Link
from flightstack.bridge.setpoints import (
    SetpointConverter,
    actuator_message,
    attitude_message,
    attitude_rate_message,
    body_rates_frd,
    setpoint_thrusts,
    vision_odometry_message,
)
from flightstack.comms.keys import load_keyring
from flightstack.comms.mavlink import (
    MavlinkCodec,
    MavlinkError,
    MavlinkLink,
    TlogWriter,
    mav,
)
from flightstack.comms.neighbour_table import NeighbourStatus, NeighbourTable
from flightstack.comms.neighbour_wire import NeighbourState, Phase
from flightstack.comms.neighbours import NeighbourChannel, NeighbourChannelConfig
from flightstack.comms.team_start import StartListener
from flightstack.config import vehicle_name
from flightstack.control.nmpc import ControlOutput, EcbfNmpc, Other
from flightstack.estimation.ekf import Estimate, Estimator
from flightstack.estimation.mocap import MocapSourceError, open_mocap_source
from flightstack.mission import make_controller
from flightstack.onboard.config import OnboardConfig, OnboardError
from flightstack.onboard.phases import MissionPhases
from flightstack.records import VEHICLE_COLUMNS, format_row
from flightstack.stats import CpuByPart, sample_stats

__all__ = ["TICK_PARTS", "Onboard"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

_LOG_FLUSH_S = 1.0
#: The parts of a tick whose CPU time the summary reports (``cpu_share_by_part``), in tick order: the autopilot link
#: (its messages, the IMU samples into the estimator), the mocap frames (decoded, fused by the estimator, forwarded
#: to PX4), the neighbour channel (packets verified, the table, team commands), the estimate and the flight logic,
#: the controller, the setpoint to PX4, the team broadcast, the table row.
TICK_PARTS = ("autopilot", "mocap", "neighbours", "estimate", "control", "setpoint", "broadcast", "log")


class _Percentiles:
    """Collects samples (ms) and reports median, p95, p99 and max."""

    def __init__(self) -> None:
        self.values: list[float] = []

    def add(self, value: float) -> None:
        if math.isfinite(value):
            self.values.append(value)

    def summary(self) -> dict[str, float | None]:
        return {**sample_stats(self.values, (95, 99)), "count": len(self.values)}


class InputFaults(Protocol):
    """Debug fault injection into the control step's inputs (``--fault``; the onboard kinds of
    :mod:`flightstack.faults.spec`, injected by :class:`flightstack.faults.onboard.OnboardFaults`)."""

    #: Control steps with an injected fault, by kind; merged into the process's counters.
    counters: Counter[str]

    def estimate(self, t_mission_s: float | None, estimate: Estimate) -> Estimate:
        """The estimate as a faulty estimator would hand it over."""
        ...

    def arm_controller(self, nmpc: EcbfNmpc, t_mission_s: float | None) -> None:
        """Prepare the controller for this control step (make its QP fail, or work again)."""
        ...


class Onboard:
    """One vehicle's flight stack process; :meth:`run` flies the mission and returns an exit status.

    Parameters
    ----------
    config : OnboardConfig
    faults : InputFaults, optional
        Fault injection for tests of the failure handling; ``None`` (the default) in normal runs.

    Raises
    ------
    OnboardError
        If a link cannot be opened or the run folder cannot be written.
    ConfigError
        On a bad key file or mocap/neighbour specification.
    """

    def __init__(self, config: OnboardConfig, *, faults: InputFaults | None = None) -> None:
        self.config = config
        self.mission = config.mission
        self.entry = config.entry
        self.name = vehicle_name(self.entry.id)
        self.out_dir = Path(config.out_dir)
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OnboardError(f"cannot create the run folder {self.out_dir}: {exc.strerror or exc}") from None
        self.ctrl_cfg = self.mission.controller
        self.period_s = 1.0 / self.ctrl_cfg.rate_hz
        self.counters: Counter[str] = Counter()
        self.faults = faults
        self._stop_requests = 0
        self._closed = False
        self._opened: list[Any] = []
        try:
            self._open(config)
        except (MavlinkError, MocapSourceError) as exc:
            self.close()
            raise OnboardError(str(exc)) from None

    # ------------------------------------------------------------------ set-up
    def _open(self, config: OnboardConfig) -> None:
        system_id = self.entry.id + 1
        codec = MavlinkCodec(system_id, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
        # In lockstep the records carry the loop's clock, like its table; in real time the wall clock.
        self._now_s = time.time()  # the loop's clock at its last tick
        self._team_now_s = self._now_s  # the team clock (the neighbour channel's) at the last tick
        clock_us = (lambda: round(self._now_s * 1e6)) if config.lockstep else None
        link = MavlinkLink(config.px4, codec, tlog=TlogWriter(self.out_dir / "px4.tlog", clock_us=clock_us))
        self.px4 = Px4Link(link, target_system=system_id, on_imu=self._on_imu)
        self._opened.append(self.px4)
        self.offboard = OffboardStateMachine(self.px4, config.offboard)
        self.estimator = Estimator(config.estimator)
        self.mocap = open_mocap_source(config.mocap, body=config.mocap_body or self.name)
        self._opened.append(self.mocap)
        self.channel: NeighbourChannel | None = None
        self.table: NeighbourTable | None = None
        if config.neighbours is not None:
            assert config.key_file is not None
            keyring = load_keyring(config.key_file)
            channel_cfg = NeighbourChannelConfig.parse(config.neighbours, own_id=self.entry.id)
            self.channel = NeighbourChannel(channel_cfg, own_id=self.entry.id, keyring=keyring,
                                            tlog=TlogWriter(self.out_dir / "neighbours.tlog"))
            self._opened.append(self.channel)
            self.table = NeighbourTable(own_id=self.entry.id, v_max_m_s=self.ctrl_cfg.v_max_m_s,
                                        allowed_ids=[e.id for e in self.mission.vehicles])
        self.starts = StartListener(self.entry.id, mode=config.start)
        build_start = time.perf_counter()
        self.nmpc: EcbfNmpc = make_controller(self.entry, self.mission)
        self.build_s = time.perf_counter() - build_start
        self.phases = MissionPhases(config, self.offboard, self.nmpc, self.table, self.starts)
        self.converter: SetpointConverter | None = None
        self._table_file = (self.out_dir / f"vehicle_{self.entry.id}.csv").open("w", newline="")
        self._opened.append(self._table_file)
        self._table = csv.writer(self._table_file)
        self._table.writerow(VEHICLE_COLUMNS)

    # ------------------------------------------------------------------ inputs
    def _on_imu(self, t_s: float, accel_frd_m_s2: Array, gyro_frd_rad_s: Array) -> None:
        self.estimator.on_imu(t_s, accel_frd_m_s2, gyro_frd_rad_s)

    def _read_mocap(self, now: float) -> None:
        """Fuse the mocap samples that arrived since the last tick (and forward them to PX4 as vision)."""
        for sample in self.mocap.poll():
            verdict = self.estimator.on_mocap(sample.t_capture_s, sample.pos_enu_m, sample.q_enu_flu_wxyz,
                                              t_arrival_s=now)
            self.counters["mocap_samples"] += 1
            if verdict.accepted:
                self._last_capture_s = max(self._last_capture_s, sample.t_capture_s)
                self._forward_vision(now, sample)

    def _read_neighbours(self, now: float) -> None:
        """Take the neighbour states and team commands that arrived since the last tick."""
        if self.channel is not None and self.table is not None:
            states = self.channel.poll(now_s=now)
            if self.config.lockstep:  # a neighbour that already computed this tick: its state counts from the next
                states, self._deferred = self._deferred + [s for s in states if s.t_s < now - 1e-6], \
                    [s for s in states if s.t_s >= now - 1e-6]
            for state in states:
                self.table.update(state, now)
            for msg, sender in self.channel.take_commands():
                answer = self.starts.handle(msg, now, self.phases.phase, self.phases.mission_t0_s)
                if answer is not None:
                    self.channel.send_message(answer.message(self.channel.codec, msg), sender, now)

    def _forward_vision(self, now: float, sample: Any) -> None:
        if self.px4.status.system_id is None or now - self._last_vision_s < 1.0 / self.config.vision_rate_hz:
            return
        self._last_vision_s = now
        est_cfg = self.config.estimator
        self.px4.send(vision_odometry_message(
            self.px4.codec, time_usec=round(sample.t_capture_s * 1e6), pos_enu_m=sample.pos_enu_m,
            q_enu_flu_wxyz=sample.q_enu_flu_wxyz, pos_std_m=max(est_cfg.mocap_pos_std_m, 1e-3),
            angle_std_rad=max(est_cfg.mocap_att_std_rad, 1e-3)))
        self.counters["vision_forwarded"] += 1

    # ------------------------------------------------------------------ the loop
    def run(self) -> int:
        """Fly the mission; returns 0 after a normal landing, 1 otherwise (see ``onboard.json``)."""
        self._install_signals()
        self._wall0_s = time.time()
        self._cpu0_s = time.process_time()
        self.cpu_by_part = CpuByPart(TICK_PARTS)
        self._start_clock(self._wall0_s)
        self._last_capture_s = -math.inf
        self._last_vision_s = -math.inf
        self._last_broadcast_s = -math.inf
        self._deferred: list[Any] = []  # lockstep: neighbour states of the current tick, for the next one
        # The estimator needs HIGHRES_IMU; the attitude, position and time-sync streams PX4 sends a companion by
        # default (ATTITUDE at 100 Hz, ...) are not used here, so they are switched off to save both sides' CPU.
        self._rate_requests: list[tuple[int, float]] = [
            (mav.MAVLINK_MSG_ID_HIGHRES_IMU, self.config.imu_rate_hz), (mav.MAVLINK_MSG_ID_ATTITUDE, 0.0),
            (mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 0.0), (mav.MAVLINK_MSG_ID_ODOMETRY, 0.0),
            (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0.0), (mav.MAVLINK_MSG_ID_TIMESYNC, 0.0)]
        self.loop_dt_ms, self.latency_ms, self.solve_ms = _Percentiles(), _Percentiles(), _Percentiles()
        self.exit_reason = ""
        log.info("%s: onboard process started (PX4 %s, mocap %s, neighbours %s, %s setpoints, NMPC built in "
                 "%.2f s)", self.name, self.config.px4, self.config.mocap, self.config.neighbours,
                 self.config.setpoint_mode, self.build_s)
        try:
            if self.config.lockstep:
                self._run_lockstep()
            else:
                self._run_real_time()
        finally:
            self.close()
        return 0 if self.exit_reason == OffboardState.LANDED.value else 1

    def _start_clock(self, now: float) -> None:
        """The process's clock starts at ``now``: the NMPC's time zero, the time limit, the log flushes."""
        self.phases.start(now)
        limit = self.config.time_limit_s if self.config.time_limit_s is not None else self.mission.duration_s + 60.0 \
            + (self.config.start_wait_s if self.config.start == "operator" else 0.0)
        self._deadline = now + limit
        self._next_flush_s = now + _LOG_FLUSH_S

    def _run_lockstep(self) -> None:
        """Tick on the emulator's tick requests, with their times as the clock; answer each once it is done."""
        last_tick = None
        waiting_since = time.time()
        timeout = max(self.config.lockstep_timeout_s, 120.0)  # the first tick waits for the emulator to start
        ticks = selectors.DefaultSelector()  # only the PX4 link brings the tick: wake on it alone
        ticks.register(self.px4.link.fileno(), selectors.EVENT_READ)
        while True:
            now = self.px4.poll_tick()
            if now is None:
                if time.time() - waiting_since > timeout:
                    self.exit_reason = "lockstep clock lost"
                    log.error("%s: no tick request from the emulator for %.0f s: stopping", self.name, timeout)
                    return
                try:
                    ticks.select(0.05)
                except (OSError, ValueError):
                    time.sleep(0.001)
                continue
            waiting_since, timeout = time.time(), self.config.lockstep_timeout_s
            if last_tick is None:
                self._start_clock(now)
            else:
                self.loop_dt_ms.add((now - last_tick) * 1e3)
            self._tick(now, (now - last_tick) * 1e3 if last_tick is not None else math.nan)
            self.px4.answer_tick()
            last_tick = now
            if self._finished(now):
                return

    def _run_real_time(self) -> None:
        """Tick every control period on the wall clock (re-anchored after a stall, never in bursts)."""
        next_tick = time.time()
        last_tick = None
        while True:
            now = time.time()
            if now < next_tick:  # inputs wait in their sockets: the tick reads them all, at once
                time.sleep(next_tick - now)
                continue
            if last_tick is not None:
                self.loop_dt_ms.add((now - last_tick) * 1e3)
                if now - last_tick > 1.5 * self.period_s:
                    self.counters["late_ticks"] += 1
            self._tick(now, (now - last_tick) * 1e3 if last_tick is not None else math.nan)
            last_tick = now
            next_tick += self.period_s
            if next_tick < now - self.period_s:  # fell far behind (a stall): re-anchor, do not burst
                self.counters["tick_reanchors"] += 1
                next_tick = now + self.period_s
            if self._finished(now):
                return

    def _finished(self, now: float) -> bool:
        off = self.offboard
        if off.final:
            self.exit_reason = str(off.state)
            if off.state is OffboardState.LANDED and self.phases.phase is not Phase.LANDED:
                self.exit_reason = f"landed after {self.phases.phase}"
            return True
        if now >= self._deadline:
            self.exit_reason = "time limit"
            log.error("%s: time limit reached in phase %s / %s", self.name, self.phases.phase, off.state)
            return True
        if self._stop_requests and not (off.flying or off.state is OffboardState.LANDING):
            self.exit_reason = "stopped"
            return True
        if self._stop_requests > 1:
            self.exit_reason = "stopped (forced)"
            return True
        return False

    def _tick(self, now: float, loop_dt_ms: float) -> None:
        self._now_s = now
        self._team_now_s = self.faults.team_clock(now) if self.faults is not None else now
        cpu = self.cpu_by_part
        cpu.start()
        self.px4.poll(now)  # the autopilot's messages (IMU to the estimator), then keep the link alive
        self.px4.tick(now)
        cpu.mark("autopilot")
        self._read_mocap(now)
        cpu.mark("mocap")
        self._read_neighbours(self._team_now_s)
        cpu.mark("neighbours")
        est = self.estimator.estimate(now)
        if self.faults is not None:
            est = self.faults.estimate(self.phases.mission_time(now), est)
        self._preflight_requests(now)
        # A healthy estimate is needed to start the sequence; once it runs, a short mocap dropout does not undo it.
        healthy = ("ok", "late") if self.offboard.state in (OffboardState.WAIT_AUTOPILOT, OffboardState.PREFLIGHT) \
            else ("ok", "late", "dropout")
        ready = est.health in healthy and self.converter is not None and not self._stop_requests
        self.offboard.update(now, ready=ready)
        self.phases.advance(now, est, stop_requested=self._stop_requests > 0)
        cpu.mark("estimate")
        out: ControlOutput | None = None
        ref_pos = ref_vel = np.full(3, math.nan)
        rates = np.full(3, math.nan)
        collective = math.nan
        motors = np.full(4, math.nan)
        if self.offboard.streaming and self.converter is not None:
            attitude = None
            if self.offboard.flying or self.offboard.state is OffboardState.LANDING:
                out, ref_pos, ref_vel = self._control(now, est)
                rates = body_rates_frd(out.predicted_states, self.ctrl_cfg.dt_s, self.config.rate_lookahead_s)
                thrusts, attitude = setpoint_thrusts(out.thrusts_n, out.attitude_target_wxyz, out.collective_n,
                                                     self.config.setpoint_mode)
            else:  # idle stream before OFFBOARD and arming: zero rates, zero thrust
                thrusts = np.zeros(4)
                rates = np.zeros(3)
            cpu.mark("control")
            collective, motors = self._send_setpoint(now, thrusts, rates, attitude)
            cpu.mark("setpoint")
        done = now if self.config.lockstep else time.time()  # when the setpoint went out, on the loop's clock
        latency_ms = (done - self._last_capture_s) * 1e3 if out is not None else math.nan
        self.latency_ms.add(latency_ms)
        if out is not None:
            self.solve_ms.add(out.solve_ms)
        self._broadcast(self._team_now_s, est)
        cpu.mark("broadcast")
        self._log_row(now, est, ref_pos, ref_vel, out, rates, collective, motors, loop_dt_ms, latency_ms)
        cpu.mark("log")

    def _preflight_requests(self, now: float) -> None:
        st = self.px4.status
        if st.system_id is None:
            return
        if "THR_MDL_FAC" not in st.params:
            self.px4.request_param("THR_MDL_FAC", now)
        elif self.converter is None:
            self.converter = SetpointConverter(self.entry.vehicle, float(st.params["THR_MDL_FAC"]))
            if abs(self.converter.param_factor - self.entry.vehicle.thrust_model_factor) > 0.02:
                log.warning("%s: PX4 THR_MDL_FAC = %.3f but the vehicle file says %.3f; compensating, but fix the "
                            "parameter or the file", self.name, self.converter.param_factor,
                            self.entry.vehicle.thrust_model_factor)
        if self._rate_requests and not self.px4.pending(mav.MAV_CMD_SET_MESSAGE_INTERVAL):
            message_id, rate_hz = self._rate_requests.pop(0)
            self.px4.set_message_rate(message_id, rate_hz, now)

    # ------------------------------------------------------------------ control
    def _others(self, now: float) -> list[Other]:
        since_start = self.phases.mission_time(now)
        t_mission = 0.0 if since_start is None else max(0.0, since_start)
        others = list(self.table.others(self._team_now_s)) if self.table is not None else []
        others.extend(Other(pos_enu_m=np.asarray(obstacle.position_at(t_mission), dtype=float),
                            vel_enu_m_s=np.asarray(obstacle.velocity_at(t_mission), dtype=float),
                            radius_m=float(obstacle.radius_m), is_quadrotor=False, ident=obstacle.name)
                      for obstacle in self.mission.obstacles)
        return others

    def _control(self, now: float, est: Estimate) -> tuple[ControlOutput, Array, Array]:
        phases = self.phases
        t = phases.clock(now)
        reference = phases.hold_reference(est.state[0:3])  # landing before any phase reference: hold where it is
        if phases.phase is Phase.TAKEOFF:  # from the ground: the floor limit follows the vehicle up
            self.nmpc.lower_floor(float(est.state[2]) - 0.05)
        elif phases.phase in (Phase.DESCEND, Phase.LANDING) and phases.land_target_m is not None:
            self.nmpc.lower_floor(float(phases.land_target_m[2]) - 0.1)
        else:
            self.nmpc.lower_floor(None)
        if self.faults is not None:
            self.faults.arm_controller(self.nmpc, self.phases.mission_time(now))
        out = self.nmpc.step(t, est.state, reference, self._others(now))
        self.counters[f"status_{out.status}"] += 1
        ref_pos, ref_vel, _ = reference.sample(t)
        return out, ref_pos[0], ref_vel[0]

    def _send_setpoint(self, now: float, thrusts_n: Array, rates_frd: Array,
                       attitude_wxyz: Array | None = None) -> tuple[float, Array]:
        assert self.converter is not None
        target = self.px4.status.system_id or self.entry.id + 1
        if attitude_wxyz is not None:  # rate mode only (setpoint_thrusts)
            collective = self.converter.collective(thrusts_n)
            self.px4.send(attitude_message(self.px4.codec, time_boot_ms=self.px4.time_boot_ms(now),
                                           target_system=target, q_enu_flu_wxyz=attitude_wxyz, thrust=collective))
            self.counters["attitude_setpoints"] += 1
            return collective, np.full(4, math.nan)
        if self.config.setpoint_mode == "actuator":
            motors = self.converter.motor_commands(thrusts_n)
            self.px4.send(actuator_message(self.px4.codec, time_usec=round(now * 1e6), target_system=target,
                                           motor_commands=motors))
            return math.nan, motors
        collective = self.converter.collective(thrusts_n)
        self.px4.send(attitude_rate_message(self.px4.codec, time_boot_ms=self.px4.time_boot_ms(now),
                                            target_system=target, rates_frd_rad_s=rates_frd, thrust=collective))
        return collective, np.full(4, math.nan)

    # ------------------------------------------------------------------ outputs
    def _broadcast(self, now: float, est: Estimate) -> None:
        if self.channel is None or now - self._last_broadcast_s < 1.0 / self.config.neighbour_rate_hz:
            return
        if est.health == "initializing":
            return
        self._last_broadcast_s = now
        quality = {"ok": 100, "late": 75, "dropout": 50}.get(est.health, -1)
        self.channel.send(NeighbourState(vehicle_id=self.entry.id, t_s=now, pos_enu_m=est.state[0:3].copy(),
                                         vel_enu_m_s=est.state[3:6].copy(), radius_m=self.entry.vehicle.radius_m,
                                         quality=quality, phase=self.phases.phase), now)

    def _log_row(self, now: float, est: Estimate, ref_pos: Array, ref_vel: Array, out: ControlOutput | None,
                 rates: Array, collective: float, motors: Array, loop_dt_ms: float, latency_ms: float) -> None:
        t_mission = self.phases.mission_time(now)
        statuses = self.table.statuses(self._team_now_s) if self.table is not None else []
        silent = statuses.count(NeighbourStatus.SILENT)
        hazards = statuses.count(NeighbourStatus.HAZARD)
        nan4 = (math.nan,) * 4
        row: list[Any] = [math.nan if t_mission is None else t_mission, f"{now:.6f}", self.phases.phase,
                          self.offboard.state, *est.state.tolist(), est.health,
                          est.mocap_age_s, float(np.max(est.pos_std_m)), *ref_pos, *ref_vel,
                          *(out.thrusts_n.tolist() if out is not None else nan4), *rates, collective, *motors]
        if out is not None:
            row += [out.solve_ms, out.status, out.sqp_iterations, out.n_constraints, out.min_h_m2, out.min_g,
                    out.max_violation, ";".join(out.neighbours)]
        else:
            row += [math.nan, "", 0, 0, math.nan, math.nan, math.nan, ""]
        row += [silent, hazards, loop_dt_ms, latency_ms]
        self._table.writerow(format_row(row))  # VEHICLE_COLUMNS order
        if now >= self._next_flush_s:
            self._next_flush_s = now + _LOG_FLUSH_S
            self._table_file.flush()

    # ------------------------------------------------------------------ stopping
    def _install_signals(self) -> None:
        def handler(signum: int, frame: Any) -> None:
            self._stop_requests += 1
            log.warning("%s: %s received (%d): %s", self.name, signal.Signals(signum).name, self._stop_requests,
                        "landing, then stopping" if self._stop_requests == 1 else "stopping now")

        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                signal.signal(sig, handler)
            except ValueError:  # not the main thread (tests): no signal handling
                return

    def summary(self) -> dict[str, Any]:
        """What ``onboard.json`` holds."""
        wall = time.time() - getattr(self, "_wall0_s", time.time())
        # Ticks per second of the process's clock (simulated seconds in lockstep); CPU shares are per wall second.
        intervals_s = sum(self.loop_dt_ms.values) / 1e3 if hasattr(self, "loop_dt_ms") else 0.0
        return {
            "vehicle": self.name,
            "vehicle_id": self.entry.id,
            "exit_reason": getattr(self, "exit_reason", "not started"),
            "phase": self.phases.phase,
            "offboard_state": self.offboard.state,
            "phases": [{"t_s": round(t, 3), "phase": p} for t, p in self.phases.history],
            "offboard_transitions": [{"t_s": round(self.phases.clock(t), 3), "from": a, "to": b}
                                     for t, a, b in self.offboard.transitions],
            "mission_t0_unix_s": self.phases.mission_t0_s,
            "setpoint_mode": self.config.setpoint_mode,
            "control_rate_hz": self.ctrl_cfg.rate_hz,
            "achieved_rate_hz": len(self.loop_dt_ms.values) / intervals_s if intervals_s > 0 else None,
            "cpu_share": (time.process_time() - self._cpu0_s) / wall if wall > 0 and hasattr(self, "_cpu0_s")
            else None,
            "cpu_share_by_part": {part: seconds / wall for part, seconds in self.cpu_by_part.seconds.items()}
            if wall > 0 and hasattr(self, "cpu_by_part") else None,
            "loop_dt_ms": self.loop_dt_ms.summary() if hasattr(self, "loop_dt_ms") else None,
            "latency_ms": self.latency_ms.summary() if hasattr(self, "latency_ms") else None,
            "solve_ms": self.solve_ms.summary() if hasattr(self, "solve_ms") else None,
            "build_s": self.build_s,
            "counters": dict(self.counters + (self.faults.counters if self.faults is not None else Counter())),
            "px4_counters": dict(self.px4.counters),
            "link": {"rx_bytes": self.px4.link.rx_bytes, "tx_packets": self.px4.link.tx_packets},
            "estimator_counters": dict(getattr(self.estimator, "counters", {})),
            "neighbour_counters": dict(self.channel.counters) if self.channel is not None else {},
            "neighbour_clock_lead_ms": {str(vid): round(lead_s * 1e3, 3) for vid, lead_s
                                        in sorted(self.channel.clock_lead_s.items())} if self.channel else {},
            "start": self.config.start,
            "start_counters": dict(self.starts.counters) if hasattr(self, "starts") else {},
            "neighbours": [r.as_row() for r in self.table.report(getattr(self, "_now_s", time.time()))]
            if self.table is not None else [],
            "lockstep": self.config.lockstep,
        }

    def close(self) -> None:
        """Close every link and file, write ``onboard.json`` (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if hasattr(self, "phases"):
            try:
                with (self.out_dir / "onboard.json").open("w") as stream:
                    json.dump(self.summary(), stream, indent=2, default=str)
                    stream.write("\n")
            except OSError as exc:
                log.error("%s: cannot write onboard.json: %s", self.name, exc)
        for item in reversed(self._opened):
            try:
                item.close()
            except Exception as exc:  # closing must not hide the summary
                log.debug("close %r: %s", item, exc)
        log.info("%s: onboard process stopped: %s", self.name, getattr(self, "exit_reason", ""))


