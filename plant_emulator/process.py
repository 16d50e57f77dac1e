"""``opspace plant``: the emulator as an OS process.

The compiled core runs the emulator's loop in its own thread on the bus's sockets
(``opspace_core.PlantHost``, core/src/plant_host.cpp): real time on the monotonic clock, or
lockstep on virtual time. This process's Python serves it from the main thread: the SDO requests
it queues (the canopen object dictionaries of plant_emulator/dictionary.py answer them), and its
telemetry (ground truth, bus load, events) to zenoh and the events file. Python is never on the
per-SYNC path; in lockstep the loop waits for an SDO request's answer (virtual time stands still).

Zenoh (optional): ground truth on ``opspace/<robot>/plant/debug/truth`` (DEBUG: a real robot has
no such topic), bus load batches, and events (EMCY, injected faults) as JSON. A liveliness token
``opspace/<robot>/alive/plant`` says the emulator is up.
"""

from __future__ import annotations

import gc
import json
import sys
import threading
import types
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

import opspace_core as core
from bus import ids, messages
from bus.answer_notes import note_sender
from bus.claim import claim_as_nodes
from bus.core_bus import fd_bus_config
from bus.errors import InitError
from bus.factory import BusConfig
from bus.proc import bus_and_session, others_below, stop_on_signals
from bus.timing import BusTiming
from bus.topics import Topics, ZenohConfig
from plant_emulator.config import PlantConfig
from plant_emulator.core_params import joint_limits_inc, plant_params
from plant_emulator.dictionary import CoreDrive, DriveDictionary, SensorDictionary, WireAdapter
from robots.core_model import core_model
from robots.description import RobotDescription, with_payload

BUS_LOAD_BATCH = 100
TRUTH_BATCH = 20  # SYNCs of ground truth per message (and fewer when the master pauses: core/src/plant_host.cpp)
SERVICE_WAIT_S = 0.1  # the service looks at the stop flag at least this often


@dataclass(frozen=True)
class PlantRun:
    plant: PlantConfig
    robot: RobotDescription
    bus: BusConfig
    topics: Topics
    zenoh: ZenohConfig | None
    lockstep: bool
    sync_period_s: float
    out_dir: Path | None = None
    duration_s: float | None = None
    gc_freeze: bool = True
    note_port: int = 0  # lockstep: where the servo takes the answer notes (bus/answer_notes.py; 0: none)


class _ZenohSinks:
    def __init__(self, run: PlantRun, session) -> None:
        from bus.zenoh_session import congestion
        t = run.topics
        self.n = run.robot.nq
        cc = congestion(run.lockstep)
        self.truth_pub = session.declare_publisher(t.plant_truth, congestion_control=cc)
        self.load_pub = session.declare_publisher(t.bus_load, congestion_control=cc)
        self.event_pub = session.declare_publisher(t.plant_events, congestion_control=cc)
        self.period = run.sync_period_s
        self.truth_batch = TRUTH_BATCH

    def truths(self, cols: dict[str, np.ndarray]) -> None:
        """In batches of :attr:`truth_batch` SYNCs (at 1 kHz one message per SYNC cost an encode
        and a put per millisecond, and every subscriber a decode)."""
        r = int(cols["t_s"].size)
        for i in range(0, r, self.truth_batch):
            part = {k: v[i:i + self.truth_batch] for k, v in cols.items()}
            self.truth_pub.put(messages.PLANT_TRUTH.encode(part, self.n, int(part["t_s"].size)))

    def loads(self, cols: dict[str, np.ndarray]) -> None:
        r = int(cols["t_s"].size)
        if not r:
            return
        done = cols["feedback_done_s"]
        self.load_pub.put(messages.BUS_LOAD.encode({
            "sync_count": cols["sync_count"], "t_s": cols["t_s"], "busy_s": cols["busy_s"],
            "load": cols["busy_s"] / self.period, "frames": cols["frames"],
            "feedback_done_s": np.where(np.isfinite(done), done, 0.0)}, self.n, r))

    def event(self, fields: str) -> None:
        self.event_pub.put(('{"schema": "opspace.event/1", "process": "plant", ' + fields[1:]).encode())


def run(r: PlantRun, stop: threading.Event | None = None) -> int:
    """Run the emulator until ``stop`` is set, SIGINT/SIGTERM, or ``duration_s`` of physics time."""
    stop = stop or threading.Event()
    restore_signals = stop_on_signals(stop.set)
    try:
        robot = with_payload(r.robot, r.plant.payload_kg, r.plant.payload_com_m) if r.plant.payload_kg else r.robot
        with bus_and_session(r.bus, r.zenoh) as (bus, session):
            return _serve(r, robot, bus, session, stop)
    finally:
        restore_signals()


class _Dictionaries:
    """The nodes' object dictionaries, answering the SDO requests the loop queued (with the loop
    locked: they read and write the drives)."""

    def __init__(self, r: PlantRun, robot: RobotDescription, params: core.PlantParams, plant: core.Plant) -> None:
        self.plant = plant
        self._t = 0.0
        adapter = WireAdapter(lambda cid, data: plant.submit(self._t, cid, data))
        self.by_node: dict[int, object] = {}
        for j, p in enumerate(params.drives):
            objects = types.SimpleNamespace(
                node=p.node, rated_torque_mNm=p.rated_torque_mNm, max_torque_permille=p.max_torque_permille,
                encoder_cpr=p.encoder_cpr, gear_ratio=p.gear_ratio, current_loop_tau_s=r.plant.drive.current_loop_tau_s,
                rpdo_watchdog_periods=p.rpdo_watchdog_periods, sync_timeout_s=p.sync_timeout_s,
                quick_stop_option=p.quick_stop_option)
            self.by_node[p.node] = DriveDictionary(CoreDrive(plant, j, objects), adapter, joint_limits_inc(robot, p, j))
        if r.plant.ft_sensor.enabled:
            ft = ids.ft_node(len(params.drives))
            self.by_node[ft] = SensorDictionary(ft, adapter, plant.ft_live, plant.ft_command, plant,
                                                         r.plant.ft_sensor.cutoff_hz)

    def serve(self, requests: list[tuple[int, bytes, float]]) -> None:
        for cid, data, t in requests:
            self._t = t  # the answer is ready at the request's time (queued on the modelled wire)
            target = self.by_node.get(cid & ids.NODE_MASK)
            ok = target.on_request(cid, data, t) if target is not None else False
            self.plant.after_sdo(ok)


def _serve(r: PlantRun, robot: RobotDescription, bus: can.BusABC, session, stop: threading.Event) -> int:
    token = None
    sinks = _ZenohSinks(r, session) if session is not None else None
    events_file = open(r.out_dir / "plant-events.jsonl", "w") if r.out_dir else None
    timing = BusTiming(float(r.bus.bitrate), r.bus.fd, float(r.bus.data_bitrate))
    params = plant_params(r.plant, robot, timing, r.sync_period_s, r.lockstep)
    host = core.PlantHost(params, core_model(robot))
    plant = host.plant
    dictionaries = _Dictionaries(r, robot, params, plant)
    mode = "lockstep" if r.lockstep else "realtime"
    served = False
    notes = None
    try:
        claim_as_nodes(bus, plant.node_ids, r.bus.describe())  # before its first frame: the bus is not another's
        # then only what the nodes consume reaches the loop: every other frame (another master's SYNC
        # producer: 1000 a second in the bench) cost a wake-up and a pass through it
        bus.set_filters(ids.slave_acceptance(plant.node_ids))
        plant.boot()
        if session is not None:
            token = session.liveliness().declare_token(r.topics.alive("plant"))
        opts = core.PlantRunOptions()
        opts.lockstep, opts.sync_period_s = r.lockstep, r.sync_period_s
        opts.release_resolution_s = r.plant.release_resolution_s
        opts.wall_stamps = r.bus.host_clock_timestamps
        opts.duration_s = r.duration_s if r.duration_s is not None else -1.0
        opts.truth_batch = TRUTH_BATCH
        opts.load_batch = BUS_LOAD_BATCH
        if r.lockstep and r.note_port:
            notes = note_sender(r.note_port)  # open until the loop has ended (the finally below)
            opts.note_fd = notes.fileno()
        try:
            bus_cfg = fd_bus_config(bus)
        except InitError as exc:
            raise InitError(f"plant: {exc}") from exc
        if r.gc_freeze:
            gc.collect()
            gc.freeze()
        host.start(bus_cfg, opts)
        print(f"plant ready: {mode}, {r.bus.describe()}, SYNC period {r.sync_period_s * 1e3:.3f} ms, "
              f"{robot.nq} drives + F/T sensor", flush=True)
        others_below(host.native_id)  # the loop's thread alone at its FIFO priority
        _service(host, dictionaries, sinks, events_file, stop, r.lockstep)
        served = True
    finally:
        host.request_stop()
        host.join()
        if notes is not None:
            notes.close()
        _publish(host, sinks, events_file)
        if host.error:
            print(f"plant: the loop failed: {host.error}", file=sys.stderr, flush=True)
        status = plant.status()
        if served:  # the loop's own count, written when its thread ended
            switches = host.switches_per_sync
            status["switches_per_sync"] = {"voluntary": round(switches[0], 3), "involuntary": round(switches[1], 3)}
        if r.out_dir:
            (r.out_dir / "plant-status.json").write_text(json.dumps(status, indent=1, default=str))
        print("plant stopped: " + json.dumps({"t_s": round(status["t_s"], 6), "sync_count": status["sync_count"],
                                               "counters": status["counters"]}), flush=True)
        if token is not None:
            token.undeclare()
        if events_file:
            events_file.close()
    return 1 if host.error else 0


def _service(host: core.PlantHost, dictionaries: _Dictionaries, sinks: _ZenohSinks | None, events_file,
             stop: threading.Event, lockstep: bool) -> None:
    """Until the loop ends (its duration) or a stop: SDO requests, then telemetry."""
    while True:
        if stop.is_set():
            return
        woke = host.wait(SERVICE_WAIT_S)
        if woke & core.PlantHost.SDO:
            host.acquire()
            try:
                dictionaries.serve(host.plant.take_sdo())
            finally:
                host.release_lock()
            if lockstep:
                host.sdo_served()
            else:
                host.wake_loop()  # the answers are on the modelled wire: the loop looks at it again
        if woke & (core.PlantHost.TELEMETRY | core.PlantHost.ENDED):
            _publish(host, sinks, events_file)
        if woke & core.PlantHost.ENDED:
            return


def _publish(host: core.PlantHost, sinks: _ZenohSinks | None, events_file) -> None:
    truths, loads, events = host.take_telemetry()
    for fields in events:
        print(f"plant: event {fields}", file=sys.stderr, flush=True)
        if events_file:
            events_file.write(fields + "\n")
            events_file.flush()
        if sinks:
            sinks.event(fields)
    if sinks:
        if truths["t_s"].size:
            sinks.truths(truths)
        sinks.loads(loads)


