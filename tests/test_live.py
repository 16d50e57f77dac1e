"""Live tasks (controller/servo/live.py): validated, planned and joined one at a time, each
answered; in real time planned by a real worker thread. The whole path over zenoh to a running
stack is tests/test_supervisor.py's."""

from __future__ import annotations

import json
import time

import numpy as np

from controller.params.quantities import ModelQuantities
from controller.servo.live import LiveTasks
from controller.servo.modes import Mode
from controller.servo.planning import Planner
from controller.servo.sequence import TaskSequence, still
from controller.servo.tasks import Limits
from robots.description import load_robot

Q = np.array([0.0, 0.7854, 3.1416, 0.0, 0.7854, 0.0])


def live(lockstep: bool) -> tuple[LiveTasks, TaskSequence]:
    mq = ModelQuantities(load_robot())
    p, R, _ = mq.kinematics(Q)
    limits = Limits(0.5, 2.0, 5.0, 50.0, 0.05, 0.9, 0.05, mq.model.jointPlacements[2].translation.copy(),
                    np.full(6, -3.0), np.full(6, 3.5))
    return LiveTasks(limits, Planner(mq), 1e-3, lockstep), TaskSequence(still(p, R))


def task(kind: str, id_: str, **fields) -> bytes:
    return json.dumps({"id": id_, "task": {"kind": kind, **fields}}).encode()


def test_tasks_are_joined_in_order_or_rejected_with_a_reason_in_lockstep():
    tasks, seq = live(lockstep=True)
    tasks.submit(task("goto", "a", offset_m=[0.0, 0.03, 0.0], duration_s=1.0))
    tasks.submit(b"{not json")
    tasks.submit(task("goto", "b", ofset_m=[0.0, 0.03, 0.0]))
    tasks.submit(task("line", "c", offset_m=[0.0, 0.0, 0.05], duration_s=1.0))
    replies = tasks.poll(Mode.RUNNING, seq, Q)
    assert [r.get("id") for r in replies] == ["a", None, "b", "c"]
    assert [r["accepted"] for r in replies] == [True, False, False, True]
    assert replies[0]["message"] == "queued as segment 0 (goto0), 1.00 s"
    assert "ofset_m" in replies[2]["message"]
    assert [s.spec.kind for s in seq.segments] == ["goto", "line"]
    np.testing.assert_allclose(seq.segments[1].p0, seq.segments[0].p1)  # each from where the one before ends
    tasks.submit(task("hold", "d", duration_s=1.0))
    (held,) = tasks.poll(Mode.SAFE_HOLD, seq, Q)
    assert not held["accepted"] and held["message"] == "the servo is SAFE_HOLD, not accepting tasks"
    assert tasks.poll(Mode.RUNNING, seq, Q) == []  # nothing sent: nothing said


def test_in_real_time_a_worker_plans_each_and_the_loop_joins_it_later():
    tasks, seq = live(lockstep=False)
    tasks.submit(task("goto", "a", offset_m=[0.0, 0.03, 0.0], duration_s=1.0))
    tasks.submit(task("goto", "b", offset_m=[0.03, 0.0, 0.0], duration_s=1.0))
    replies: list[dict] = []
    deadline = time.monotonic() + 30.0
    while len(replies) < 2 and time.monotonic() < deadline:
        replies += tasks.poll(Mode.RUNNING, seq, Q)
        time.sleep(0.001)  # the loop's next cycle
    assert [(r["id"], r["accepted"]) for r in replies] == [("a", True), ("b", True)]
    np.testing.assert_allclose(seq.segments[1].p0, seq.segments[0].p1)


def test_a_task_planned_while_the_servo_began_to_stop_is_rejected():
    tasks, seq = live(lockstep=False)
    tasks.submit(task("goto", "a", offset_m=[0.0, 0.03, 0.0], duration_s=1.0))
    assert tasks.poll(Mode.RUNNING, seq, Q) == []  # its worker started
    deadline = time.monotonic() + 30.0
    replies: list[dict] = []
    while not replies and time.monotonic() < deadline:
        replies = tasks.poll(Mode.STOPPING, seq, Q)
        time.sleep(0.001)
    assert replies == [{"id": "a", "accepted": False, "message": "the servo is STOPPING, not accepting tasks"}]
    assert seq.segments == []
