"""Tasks sent to a running servo (``opspace task``, key ``servo/task_command``): validated,
planned and joined to the task sequence, each answered on ``servo/task_reply``.

Inputs: the raw JSON messages (:meth:`LiveTasks.on_sample`, from a zenoh thread) and, once per
cycle, the loop's mode, sequence and joint angles (:meth:`LiveTasks.poll`). Outputs: the
segments added to that sequence and one reply per message, ``{id, accepted, message}``. Before
the first message: nothing. Tasks go one at a time in arrival order, each planned from where the
one before ends. In real time each is planned by a worker thread, never inside a cycle: a joint
PD baseline's plan (differential IK along the path) takes ~20 ms per second of motion, and a 4 s
one inline stalled the loop past the drives' SYNC watchdog. In lockstep it is planned inline
(the cycle count must not depend on how long the host took).
"""

from __future__ import annotations

import json
import queue
import threading
from dataclasses import dataclass, field

import numpy as np

from bus.errors import OpspaceError
from bus.proc import just_below_the_loop
from controller.servo.modes import ENDED, Mode
from controller.servo.planning import Planner
from controller.servo.sequence import TaskSequence
from controller.servo.tasks import Limits, Segment, TaskRejected, parse_task, plan

ACCEPTING = (Mode.RUNNING, Mode.SETTLING)  # a task sent in another mode is rejected at once


@dataclass
class LiveTask:
    """One message on its way: planned (in a worker thread in real time), then joined or rejected."""
    reply: dict = field(default_factory=dict)
    replace: bool = False
    worker: threading.Thread | None = None
    segment: Segment | None = None
    error: str | None = None

    def plan(self, *args) -> None:
        try:
            self.segment = plan(*args)
        except (ValueError, OpspaceError) as exc:
            self.error = str(exc)

    def plan_in_worker(self, *args) -> None:
        just_below_the_loop()  # one FIFO priority below the loop (bus/proc.py); the planner paces itself
        self.plan(*args)


class LiveTasks:
    def __init__(self, limits: Limits, planner: Planner, period_s: float, lockstep: bool) -> None:
        self.limits = limits
        self.planner = planner
        self.period_s = period_s
        self.lockstep = lockstep
        self._queue: queue.Queue[bytes] = queue.Queue()
        self._job: LiveTask | None = None  # the one being planned

    def on_sample(self, sample) -> None:
        """zenoh's callback."""
        self.submit(sample.payload.to_bytes())

    def submit(self, raw: bytes) -> None:
        """Queue a raw message for the loop (any thread)."""
        self._queue.put(raw)

    def poll(self, mode: Mode, seq: TaskSequence, q: np.ndarray) -> list[dict]:
        """The replies of this cycle; accepted tasks are in ``seq``. A task planned meanwhile is
        still joined in a safe hold (it only pauses the tasks), not once the servo stops."""
        replies: list[dict] = []
        job = self._job
        if job is not None:
            if job.worker is not None and job.worker.is_alive():
                return replies
            self._job = None
            replies.append(self._joined(job, mode, seq))
        while self._job is None:
            try:
                raw = self._queue.get_nowait()
            except queue.Empty:
                break
            job = LiveTask()
            try:
                msg = json.loads(raw)
                job.reply["id"] = msg.get("id")
                if mode not in ACCEPTING:
                    raise TaskRejected(f"the servo is {mode.name}, not accepting tasks")
                spec = parse_task(msg.get("task", {}), "task")
                job.replace = msg.get("mode") == "replace"
            except (ValueError, OpspaceError) as exc:
                job.error = str(exc)
                replies.append(self._joined(job, mode, seq))
                continue
            start, p0, R0 = seq.live_start()  # in the scenario's frame (shifted when used)
            args = (spec, len(seq.segments), p0, R0, np.array(q, float), self.limits, self.planner, self.period_s, start)
            if self.lockstep:
                job.plan(*args)
                replies.append(self._joined(job, mode, seq))
            else:
                job.worker = threading.Thread(target=job.plan_in_worker, args=args, daemon=True, name="live-task")
                self._job = job
                job.worker.start()
        return replies

    @staticmethod
    def _joined(job: LiveTask, mode: Mode, seq: TaskSequence) -> dict:
        if job.error is None and mode in (Mode.STOPPING, *ENDED):
            job.error = f"the servo is {mode.name}, not accepting tasks"
        if job.error is not None:
            return {**job.reply, "accepted": False, "message": job.error}
        seg = job.segment
        seq.add(seg, replace=job.replace)
        return {**job.reply, "accepted": True, "message": f"queued as segment {seg.index} ({seg.name}), {seg.duration:.2f} s"}
