"""``opspace plant``: the emulator as an OS process (real-time and lockstep loops).

Real time: physics time is the monotonic clock since start; between frames the loop sleeps
until the next modelled frame release or the next physics tick, then integrates up to "now".
Lockstep: time stands still between SYNCs; each SYNC advances physics by exactly one servo
period, and every answer is released at once in wire order, so the frame stream depends only
on the frames received (and the seed), never on the wall clock.

Both modes share :class:`~plant_emulator.node.PlantNode`; only the clock differs.

Zenoh (optional): ground truth on ``opspace/<robot>/plant/debug/truth`` (DEBUG: a real robot has
no such topic), bus load batches, and events (EMCY, injected faults) as JSON. A liveliness token
``opspace/<robot>/alive/plant`` says the emulator is up.
"""

from __future__ import annotations

import gc
import json
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import can
import numpy as np

from bus import ids, messages
from bus.claim import claim_as_nodes
from bus.factory import BusConfig
from bus.proc import SwitchCount, bus_and_session, helper_threads_below_the_loop, stop_on_signals
from bus.timing import BusTiming
from bus.topics import Topics, ZenohConfig
from plant_emulator.config import PlantConfig
from plant_emulator.node import PlantNode, Sinks
from plant_emulator.wire import PeriodLoad
from robots.description import RobotDescription, with_payload

BUS_LOAD_BATCH = 100
TRUTH_BATCH = 20  # real time: SYNCs of ground truth per message (lockstep: one, so tests can wait for a SYNC's)
_TRUTH_FIELDS = tuple(f.name for f in messages.PLANT_TRUTH.fields)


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


class _ZenohSinks:
    def __init__(self, run: PlantRun, session) -> None:
        from bus.zenoh_session import AsyncPublisher, congestion
        t = run.topics
        self.n = run.robot.nq
        cc = congestion(run.lockstep)
        # real time: a worker thread does the puts (ground truth is 1 kHz), never the loop
        self.async_pub = None if run.lockstep else AsyncPublisher(session)
        if self.async_pub is None:
            self.truth_pub = session.declare_publisher(t.plant_truth, congestion_control=cc)
            self.load_pub = session.declare_publisher(t.bus_load, congestion_control=cc)
            self.event_pub = session.declare_publisher(t.plant_events, congestion_control=cc)
        else:
            a = self.async_pub
            self.truth_pub, self.load_pub, self.event_pub = (a.declare(k, cc) for k in
                                                             (t.plant_truth, t.bus_load, t.plant_events))
        self.loads: list[tuple[int, PeriodLoad]] = []
        self.period = run.sync_period_s
        self.truths: list[dict] = []
        self.truth_batch = 1 if run.lockstep else TRUTH_BATCH

    def truth(self, v: dict) -> None:
        """Batched: at 1 kHz one message per SYNC cost the emulator an encode and a put per
        millisecond, and every subscriber a decode."""
        self.truths.append(v)
        if len(self.truths) >= self.truth_batch:
            self.flush_truth()

    def flush_truth(self) -> None:
        if not self.truths:
            return
        cols = {k: np.array([t[k] for t in self.truths], dtype=float) for k in _TRUTH_FIELDS}
        self.truth_pub.put(messages.PLANT_TRUTH.encode(cols, self.n, len(self.truths)))
        self.truths.clear()

    def bus_load(self, load: PeriodLoad, sync_count: int) -> None:
        self.loads.append((sync_count, load))
        if len(self.loads) >= BUS_LOAD_BATCH:
            self.flush()

    def flush(self) -> None:
        if not self.loads:
            return
        r = len(self.loads)
        self.load_pub.put(messages.BUS_LOAD.encode({
            "sync_count": [s for s, _ in self.loads], "t_s": [l.t_start_s for _, l in self.loads],
            "busy_s": [l.busy_s for _, l in self.loads], "load": [l.busy_s / self.period for _, l in self.loads],
            "frames": [l.frames for _, l in self.loads],
            "feedback_done_s": [l.feedback_done_s if np.isfinite(l.feedback_done_s) else 0.0 for _, l in self.loads],
        }, self.n, r))
        self.loads.clear()

    def event(self, ev: dict) -> None:
        self.event_pub.put(json.dumps({"schema": "opspace.event/1", "process": "plant", **ev}).encode())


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


def _serve(r: PlantRun, robot, bus: can.BusABC, session, stop: threading.Event) -> int:
    token = None
    switches: SwitchCount | None = None
    sinks_z = _ZenohSinks(r, session) if session is not None else None
    events_file = open(r.out_dir / "plant-events.jsonl", "w") if r.out_dir else None

    def on_event(ev: dict) -> None:
        if not r.lockstep:
            ev = {**ev, "t_mono_s": time.monotonic()}  # for cross-process timing (supervisor: death -> torque off)
        line = json.dumps(ev)
        print(f"plant: event {line}", file=sys.stderr, flush=True)
        if events_file:
            events_file.write(line + "\n")
            events_file.flush()
        if sinks_z:
            sinks_z.event(ev)

    sinks = Sinks(truth=sinks_z.truth if sinks_z else (lambda v: None),
                  bus_load=sinks_z.bus_load if sinks_z else (lambda l, s: None), event=on_event)
    timing = BusTiming(float(r.bus.bitrate), r.bus.fd, float(r.bus.data_bitrate))
    node = PlantNode(r.plant, robot, bus, timing, r.sync_period_s, r.lockstep, sinks)
    mode = "lockstep" if r.lockstep else "realtime"
    try:
        claim_as_nodes(bus, node.node_ids(), r.bus.describe())  # before its first frame: the bus is not another's
        # then only what the nodes consume reaches the loop: every other frame (another master's SYNC
        # producer: 1000 a second in the bench) cost a wake-up and a pass through it
        bus.set_filters(ids.slave_acceptance(node.node_ids()))
        node.boot()
        if r.lockstep:
            node.release(float("inf"))
        if session is not None:
            token = session.liveliness().declare_token(r.topics.alive("plant"))
        print(f"plant ready: {mode}, {r.bus.describe()}, SYNC period {r.sync_period_s * 1e3:.3f} ms, "
              f"{robot.nq} drives + F/T sensor", flush=True)
        if r.gc_freeze:
            gc.collect()
            gc.freeze()
        sys.setswitchinterval(0.0002)  # the GIL comes back from a helper thread within 0.2 ms
        helper_threads_below_the_loop()
        switches = SwitchCount()
        if r.lockstep:
            _lockstep_loop(node, bus, stop, r)
        else:
            wake = sinks_z.async_pub.wake if sinks_z is not None and sinks_z.async_pub is not None else None
            _realtime_loop(node, bus, stop, r, wake)
    finally:
        status = node.status()
        if switches is not None:  # the loop's wake-ups and preemptions, per SYNC
            status["switches_per_sync"] = switches.per_cycle(node.sync_count)
        if sinks_z:
            sinks_z.flush()
            sinks_z.flush_truth()
            if sinks_z.async_pub is not None:
                sinks_z.async_pub.close()
        if r.out_dir:
            (r.out_dir / "plant-status.json").write_text(json.dumps(status, indent=1, default=str))
        print("plant stopped: " + json.dumps({"t_s": round(status["t_s"], 6), "sync_count": status["sync_count"],
                                               "counters": status["counters"]}), flush=True)
        if token is not None:
            token.undeclare()
        if events_file:
            events_file.close()
    return 0


def _realtime_loop(node: PlantNode, bus, stop: threading.Event, r: PlantRun,
                   before_blocking: Callable[[], None] | None = None) -> None:
    """Physics follows the monotonic clock; the loop sleeps until the next frame release (within
    ``release_resolution_s``) or at most a SYNC period. ``before_blocking``: called before each
    such wait (the telemetry worker sends then, see :class:`~bus.zenoh_session.AsyncPublisher`).

    Physics never runs to "now" past a frame still waiting in the socket: the clock is read
    before each look at the socket, each frame is taken at its arrival, and the arm is advanced
    to the last reading at which the socket was empty (see ``catch_up``). Advanced first, a
    stall of this process (not scheduled, or stopped) anywhere but inside its wait let the
    drives' SYNC watchdog fire on SYNCs that had all come on time and were still unread."""
    t0 = time.monotonic()
    tick = min(r.sync_period_s, 0.001)
    slack = r.plant.release_resolution_s
    wall = r.bus.host_clock_timestamps

    def catch_up(first: can.Message | None = None) -> float:
        """Take what waits in the socket, then advance to when it was last found empty. Each
        frame is taken no later than when it was read: a backlog takes a while, and frames go
        on arriving during it (clamped to the time the drain began, a SYNC 15 ms later was
        taken as if it had come before, and the watchdog fired on it). The drain ends at the
        first frame that came after it began, the arm advanced to that frame: an emulator
        slower than its SYNCs (a saturated CPU) would otherwise drain for ever and never send
        the answers waiting on the wire."""
        began = time.monotonic() - t0
        # this loop's clock from a frame's receive stamp (the host's wall clock), if it has one
        wall_to_loop = began - time.time() if wall else None
        if first is not None:
            take(node, first, began, wall_to_loop)
        while True:
            now = time.monotonic() - t0  # the socket is looked at after this reading
            more = bus.recv(0.0)
            if more is None:
                break
            t = take(node, more, now, wall_to_loop)
            if t > began:
                now = t  # what came after it is read next time round, after the answers went out
                break
        node.advance(now)
        return now

    now = catch_up()
    while not stop.is_set():
        if r.duration_s is not None and now >= r.duration_s:
            break
        node.release(now + slack)
        wake = now + tick
        nxt = node.next_release_s()
        if nxt is not None:
            wake = min(wake, nxt - slack)
        if before_blocking is not None:
            before_blocking()
        msg = bus.recv(max(0.0, wake - (time.monotonic() - t0)))
        now = catch_up(msg)  # after a timeout too: the stop may fall between the wait and the clock
        node.release(now + slack)
        node.after_sync()
        now = time.monotonic() - t0
        node.release(now + slack)
        node.background(now)


def arrival_s(msg: can.Message, now_s: float, physics_s: float, wall_to_loop_s: float | None) -> float:
    """When ``msg`` reached the bus, on the real-time loop's clock: its receive stamp where the
    bus stamps on the host's clock (``wall_to_loop_s`` converts it), else ``now_s``; never
    before the physics already is, nor after ``now_s``."""
    if wall_to_loop_s is None or not msg.timestamp:
        return now_s
    return min(max(msg.timestamp + wall_to_loop_s, physics_s), now_s)


def take(node: PlantNode, msg: can.Message, now_s: float, wall_to_loop_s: float | None) -> float:
    """Handle a frame at the time it arrived: the physics first runs up to then. After a stall
    of the emulator (its loop not scheduled for 40+ ms, the machine's probes quiet) the frames
    wait in its socket; handled at the time it read them, with the physics run up to that time
    first, the drives' SYNC watchdog fired on SYNCs that had all come on time (EMCY 0x8100
    blaming the master). A real drive sees each frame when it comes."""
    t = arrival_s(msg, now_s, node.t, wall_to_loop_s)
    node.advance(t)
    node.handle(msg, t)
    return t


def _lockstep_loop(node: PlantNode, bus, stop: threading.Event, r: PlantRun) -> None:
    """Virtual time: SYNC k on the bus is at k periods. Counted here, from the wire: the node's
    own count stops for a SYNC it does not take (injected bus-off, a dropped SYNC), and with it
    the time - a bus-off window then never ended, and the drives never heard the master again."""
    syncs = 0
    while not stop.is_set():
        msg = bus.recv(0.2)  # the wall clock only decides how often we look at the stop flag
        if msg is None:
            continue
        if msg.arbitration_id == ids.SYNC_ID and not msg.is_extended_id and not msg.is_remote_frame and len(msg.data) <= 1:
            syncs += 1
            node.advance(syncs * r.sync_period_s)
            node.handle(msg, syncs * r.sync_period_s)
        else:
            node.handle(msg, node.t)
        node.after_sync()
        node.release(float("inf"))
        node.background(node.t)
        if r.duration_s is not None and node.t >= r.duration_s:
            break
