"""``opspace servo`` as a process: the CiA 402 master's configuration (python canopen, by SDO), then
the compiled servo core in its own thread on the bus's sockets (``opspace_core.ServoHost``), served
from Python: coefficient sets from zenoh in, joint states, records and events out, the scenario
and live tasks planned when the core asks.

The core runs the cycle - read (TPDOs, F/T, EMCY, heartbeats), update (the estimators, the modes,
the tasks, the law and the safety rules), write (RPDOs) - on its schedule: real time on absolute
SYNC deadlines (an overrun starts the next cycle late or skips deadlines, never bursts SYNCs), or
lockstep, one cycle per emulator answer. Its declared behaviour is docs/controller.md's.
"""

from __future__ import annotations

import gc
import json
import socket
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pinocchio as pin

import opspace_core as core
from bus import codec, ids, messages
from bus.claim import claim_as_master
from bus.answer_notes import note_receiver
from bus.core_bus import fd_bus_config
from bus.errors import InitError, OpspaceError
from bus.factory import BusConfig
from bus.proc import DutyCycle, bus_and_session, just_below_the_loop, others_below, stop_on_signals
from bus.topics import Topics, ZenohConfig
from bus.zenoh_session import congestion, links
from controller.config import ServoConfig
from controller.params.quantities import ModelQuantities
from controller.servo.core_params import core_segment, sensor_placement, servo_params
from controller.servo.inbox import CoefficientFeed
from controller.servo.live import LiveTasks
from controller.servo.master import Cia402Master
from controller.servo.planning import Planner
from controller.servo.records import RecordBatches
from controller.servo.result import servo_result
from controller.servo.tasks import Limits, Scenario, TaskRejected, plan_all
from robots.description import RobotDescription

FAULT_EXIT_S = 2.0  # the loop ends this long after a fault even if a drive never reports disabled
SERVICE_WAIT_S = 0.05  # the service looks at the stop flag and the records at least this often


@dataclass(frozen=True)
class ServoRun:
    cfg: ServoConfig
    bus: BusConfig
    topics: Topics
    zenoh: ZenohConfig | None
    robot: RobotDescription
    lockstep: bool
    period_s: float
    params_every: int  # cycles between coefficient evaluations (servo rate / params rate)
    coefficient_delay: int  # lockstep: coefficients of cycle k are used from k + d
    scenario: Scenario | None = None
    out_dir: Path | None = None
    duration_s: float | None = None  # live mode: stop after this long (None: until a stop request)
    note_port: int = 0  # lockstep: where the emulator's answer notes come (bus/answer_notes.py; 0: none)


def run(r: ServoRun, stop: threading.Event | None = None) -> int:
    stop = stop or threading.Event()
    restore_signals = stop_on_signals(stop.set)
    try:
        with bus_and_session(r.bus, r.zenoh) as (bus, session):
            return _Servo(r, bus, session).serve(stop)
    finally:
        restore_signals()


def limits_of(cfg: ServoConfig, robot: RobotDescription, force_sensing: bool) -> Limits:
    shoulder = np.zeros(3)  # the workspace ball's centre: joint 2's axis at q = 0, in the world
    if robot.nq >= 2:
        data = robot.model.createData()
        pin.forwardKinematics(robot.model, data, pin.neutral(robot.model))
        shoulder = data.oMi[2].translation.copy()
    return Limits(cfg.max_speed_m_s, cfg.max_angular_speed_rad_s, cfg.max_acceleration_m_s2, cfg.max_force_N,
                  cfg.max_approach_speed_m_s, cfg.workspace_radius_m, cfg.workspace_min_z_m, shoulder,
                  robot.q_min_rad, robot.q_max_rad, force_sensing, dict(robot.named_configurations), cfg.max_moment_Nm)


class _Servo:
    def __init__(self, r: ServoRun, bus: can.BusABC, session) -> None:
        self.r, self.bus, self.session = r, bus, session
        self.n = r.robot.nq
        # real time: planning runs in worker threads under FIFO, paced so that it never spins
        self.planner = Planner(ModelQuantities(r.robot), pace=None if r.lockstep else DutyCycle())
        self.host: core.ServoHost | None = None
        self.notes: socket.socket | None = None
        self.pubs: dict = {}
        self.subs: list = []
        self.token = None
        self.live: LiveTasks | None = None
        self.coeffs: CoefficientFeed | None = None
        self.records = RecordBatches(self.n, {"timing": r.cfg.timing_batch, "task_state": r.cfg.task_record_batch})

    # --- set-up -------------------------------------------------------------------------------

    def setup(self) -> None:
        r, cfg = self.r, self.r.cfg
        claim_as_master(self.bus, r.bus.describe())  # before its first frame: no other master here
        self.bus.set_filters(ids.MASTER_ACCEPTANCE)  # then what a master consumes: no other master's SYNCs
        master = Cia402Master(self.bus, r.bus.fd, self.n)
        drives = master.configure(cfg.use_drive_velocity, cfg.drive_heartbeat_consumer_ms)
        placement = sensor_placement(r.robot)
        self.limits = limits_of(cfg, r.robot, master.ft_every_sync and placement is not None)
        params = servo_params(cfg, r.robot, period_s=r.period_s, lockstep=r.lockstep, params_every=r.params_every,
                              coefficient_delay=r.coefficient_delay, has_scenario=r.scenario is not None,
                              duration_s=r.duration_s, drives=drives, ft_present=master.ft_present,
                              ft_every_sync=master.ft_every_sync, fd=r.bus.fd,
                              host_clock_timestamps=r.bus.host_clock_timestamps)
        self.ft_present = master.ft_present
        if cfg.ft_bias_on_start and master.ft_present:
            master.ft_command(codec.FT_CMD_BIAS)
        try:
            bus_cfg = fd_bus_config(self.bus)
        except InitError as exc:
            raise InitError(f"servo: {exc}") from exc
        if r.lockstep and r.note_port:
            self.notes = note_receiver(r.note_port)  # open as long as the servo is
            bus_cfg.note_fd = self.notes.fileno()
        self.host = core.ServoHost(params, bus_cfg)
        self.live = LiveTasks(self.limits, self.planner, r.period_s, r.lockstep, self.host)
        self.coeffs = CoefficientFeed(self.host, self.n, need_derivatives=cfg.estimator == "second_order",
                                      lockstep=r.lockstep)
        if self.session is not None:
            t = r.topics
            # lockstep: never lose a record (reports are complete and reproducible); real time:
            # a congested link drops records, the loop keeps its deadline either way
            cc = congestion(r.lockstep)
            keys = {"joint_state": t.joint_state, "task_state": t.task_state, "timing": t.timing("servo"),
                    "events": t.servo_events, "task_reply": t.task_reply}
            self.pubs = {name: self.session.declare_publisher(key, congestion_control=cc) for name, key in keys.items()}
            self.subs = [self.session.declare_subscriber(t.coefficients, self.coeffs.on_sample),
                         self.session.declare_subscriber(t.task_command, self.live.on_sample),
                         self.session.declare_subscriber(t.control, self._on_control)]

    def _on_control(self, sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if isinstance(msg, dict) and msg.get("command") == "stop" and self.host is not None:
            self.host.request_stop()

    # --- the run ------------------------------------------------------------------------------

    def serve(self, stop: threading.Event) -> int:
        r = self.r
        rc = 0
        result: dict = {"ok": False, "faults": [], "rejections": []}
        try:
            try:
                self.setup()
            except OpspaceError as exc:
                raise InitError(f"servo set-up failed: {exc}") from exc
            if self.session is not None:
                self.token = self.session.liveliness().declare_token(r.topics.alive("servo"))
            print(f"servo ready: {'lockstep' if r.lockstep else 'realtime'}, {1 / r.period_s:.0f} Hz, "
                  f"{r.bus.describe()}, F/T sensor {'present' if self.ft_present else 'absent'}", flush=True)
            gc.collect()
            gc.freeze()
            opts = core.ServoRunOptions()
            opts.lockstep, opts.fault_exit_s = r.lockstep, FAULT_EXIT_S
            self.host.start(opts)
            others_below(self.host.native_id)  # the loop's thread alone at its FIFO priority
            self._service(stop)
        finally:
            if self.host is not None:
                self.host.request_stop()
                self.host.stop_waiting()  # a lockstep core waiting on Python waits no more
                self.host.join()
                if self.notes is not None:
                    self.notes.close()
                self._drain()
                self._flush(everything=True)
                result = self._result()
            if not result["ok"]:
                rc = 3
            if r.out_dir:
                (r.out_dir / "servo-result.json").write_text(json.dumps(result, indent=1, default=str))
            print("servo stopped: " + json.dumps({k: result.get(k) for k in ("ok", "mode", "counters", "faults")},
                                                 default=str), flush=True)
            if self.token is not None:
                self.token.undeclare()
            for s in self.subs:
                s.undeclare()
        return rc

    def _service(self, stop: threading.Event) -> None:
        host = self.host
        while True:
            if stop.is_set():
                host.request_stop()
            woke = host.wait(SERVICE_WAIT_S)
            self._drain()
            if woke & core.ServoHost.PLAN:
                self._plan()
            if woke & core.ServoHost.LIVE:
                snap = host.take_live_request()
                if snap is not None:
                    self.live.serve(snap)
            if woke & core.ServoHost.ENDED or not host.running:
                return

    def _plan(self) -> None:
        req = self.host.take_plan_request()
        if req is None:
            return
        if self.r.lockstep:  # at once: the core waits (the cycle count must not depend on the host)
            self._plan_scenario(*req)
        else:  # a worker, one FIFO priority below the loop; the service keeps publishing meanwhile
            threading.Thread(target=self._plan_in_worker, args=req, daemon=True, name="planner").start()

    def _plan_in_worker(self, p, R, q) -> None:
        just_below_the_loop()
        self._plan_scenario(p, R, q)

    def _plan_scenario(self, p: np.ndarray, R: np.ndarray, q: np.ndarray) -> None:
        sc = self.r.scenario
        try:
            segments = [] if sc is None else plan_all(sc.tasks, p, R, q, self.limits, self.planner, self.r.period_s)
        except (TaskRejected, ValueError, OpspaceError) as exc:
            self.host.deliver_plan(True, str(exc), [])
            return
        self.live.segments = list(segments)
        self.host.deliver_plan(False, "", [core_segment(s) for s in segments])

    # --- what the core hands out ----------------------------------------------------------------

    def _drain(self) -> None:
        joint_states, timing, tasks, events = self.host.take()
        for typ, cycle, t_s, fields in events:
            self._event(typ, cycle, t_s, fields)
        for seq, cycle, t_s, q, qd, tau, payload_seq, payload_kg, payload_com in joint_states:
            if "joint_state" in self.pubs:
                self.pubs["joint_state"].put(messages.JOINT_STATE.encode(
                    {"seq": seq, "cycle": cycle, "t_s": t_s, "q_rad": q, "qd_rad_s": qd, "tau_cmd_Nm": tau,
                     "evaluate": 1.0, "payload_seq": payload_seq, "payload_kg": payload_kg,
                     "payload_com_m": payload_com}, self.n))
        self.records.add("timing", timing)
        self.records.add("task_state", tasks)
        self._flush()

    def _event(self, typ: str, cycle: int, t_s: float, fields: str) -> None:
        print(f"servo: {typ} {fields}", file=sys.stderr, flush=True)
        values = json.loads(fields)
        if "events" in self.pubs:
            ev = {"schema": "opspace.event/1", "process": "servo", "type": typ, "cycle": cycle, "t_s": t_s, **values}
            self.pubs["events"].put(json.dumps(ev, default=str).encode())
        if typ == "task_reply":
            self.live.replied(values)
            if "task_reply" in self.pubs:
                self.pubs["task_reply"].put(json.dumps(values).encode())

    def _flush(self, everything: bool = False) -> None:
        """Full batches of records (``everything``: all held) to zenoh."""
        self.records.ship(self._put_record if self.pubs else None, everything)

    def _put_record(self, topic: str, payload: bytes) -> None:
        self.pubs[topic].put(payload)

    def _result(self) -> dict:
        r, host = self.r, self.host
        out = servo_result(host.results(), lockstep=r.lockstep, scenario=r.scenario is not None, error=host.error,
                           coefficients={"received": self.coeffs.received, "rejected": dict(self.coeffs.rejected),
                                         "arrived_ms": self.coeffs.arrived_s.summary_ms()})
        if self.session is not None:
            out["zenoh"] = links(self.session)
        voluntary, involuntary = host.switches_per_cycle
        out["switches_per_cycle"] = {"voluntary": round(voluntary, 3), "involuntary": round(involuntary, 3)}
        if not r.lockstep:  # records a reader too slow for the loop lost (lockstep never drops one)
            out["counters"]["telemetry_dropped"] = host.dropped_records
        return out
