"""Tasks sent to a running servo (``opspace task``, key ``servo/task_command``): validated,
planned and handed to the compiled core, which joins each to its task sequence and answers it
on ``servo/task_reply``.

Inputs: the raw JSON messages (:meth:`LiveTasks.on_sample`, from a zenoh thread) and the core's
requests, each with its snapshot of the moment it polled (its mode, the arm's q, where a task
sent then starts). Outputs: one job per request - a planned segment, or why not - and the
segments the core accepted, kept in :attr:`segments` (the sequence's mirror: a task is planned
from where the one before ends, which may be a force task it must follow). Tasks go one at a
time in arrival order. In real time each is planned by a worker thread (a joint PD baseline's
plan takes ~20 ms per second of motion; the service thread keeps publishing meanwhile); in
lockstep at once, while the core waits (the cycle count must not depend on the host).
"""

from __future__ import annotations

import json
import queue
import threading

from bus.errors import OpspaceError
from bus.proc import just_below_the_loop
from controller.servo.core_params import core_segment
from controller.servo.planning import Planner
from controller.servo.tasks import Limits, Segment, TaskRejected, parse_task, plan

ACCEPTING = ("RUNNING", "SETTLING")  # a task sent in another mode is rejected at once


class LiveTasks:
    """``host``: the core's side (``opspace_core.ServoHost``); ``segments``: the scenario's plan,
    the sequence the live tasks join."""

    def __init__(self, limits: Limits, planner: Planner, period_s: float, lockstep: bool, host,
                 segments: list[Segment] | None = None) -> None:
        self.limits = limits
        self.planner = planner
        self.period_s = period_s
        self.lockstep = lockstep
        self.host = host
        self.segments: list[Segment] = list(segments or [])
        self._queue: queue.Queue[bytes] = queue.Queue()
        self._lock = threading.Lock()
        self._pending: tuple[Segment, bool, int] | None = None  # the job handed over, until its reply

    def on_sample(self, sample) -> None:
        """zenoh's callback."""
        self.submit(sample.payload.to_bytes())

    def submit(self, raw: bytes) -> None:
        """Queue a raw message for the core (any thread)."""
        with self._lock:
            self._queue.put(raw)
            self.host.set_live_waiting(True)

    def serve(self, snap: dict) -> None:
        """The core polled: plan the next message from its snapshot and hand the job over."""
        with self._lock:
            try:
                raw = self._queue.get_nowait()
            except queue.Empty:
                raw = None
            self.host.set_live_waiting(not self._queue.empty())
        if raw is None:
            self.host.deliver_live("null", False, None, "no task waiting")
            return
        reply_id, replace = None, False
        try:
            msg = json.loads(raw)
            reply_id = msg.get("id") if isinstance(msg, dict) else None
            if snap["mode"] not in ACCEPTING:
                raise TaskRejected(f"the servo is {snap['mode']}, not accepting tasks")
            if not isinstance(msg, dict):
                raise TaskRejected("a task message is a JSON object")
            spec = parse_task(msg.get("task", {}), "task")
            replace = msg.get("mode") == "replace"
        except (ValueError, OpspaceError) as exc:
            self.host.deliver_live(json.dumps(reply_id), False, None, str(exc))
            return
        start = self.segments[snap["last"]] if snap["pending"] and 0 <= snap["last"] < len(self.segments) else None
        args = (spec, snap["n_segments"], snap["p0"], snap["R0"], snap["q"], self.limits, self.planner, self.period_s, start)
        if self.lockstep:
            self._plan(json.dumps(reply_id), replace, snap["index"], args)
        else:
            threading.Thread(target=self._plan_in_worker, args=(json.dumps(reply_id), replace, snap["index"], args),
                             daemon=True, name="live-task").start()

    def _plan_in_worker(self, *args) -> None:
        just_below_the_loop()  # one FIFO priority below the loop (bus/proc.py); the planner paces itself
        self._plan(*args)

    def _plan(self, reply_id: str, replace: bool, index: int, args: tuple) -> None:
        try:
            seg = plan(*args)
        except (ValueError, OpspaceError) as exc:
            self.host.deliver_live(reply_id, replace, None, str(exc))
            return
        self._pending = (seg, replace, index)
        self.host.deliver_live(reply_id, replace, core_segment(seg), "")

    def replied(self, reply: dict) -> None:
        """The core's answer to the job handed over last: an accepted segment joins the mirror."""
        pending, self._pending = self._pending, None
        if pending is None or not reply.get("accepted"):
            return
        seg, replace, index = pending
        if replace:
            del self.segments[index + 1:]
        self.segments.append(seg)
