"""Live tasks (controller/servo/live.py): each message planned from the compiled core's snapshot
of the moment it polled, handed over as a segment or a reason, and the accepted ones kept as the
sequence's mirror. The whole path over zenoh to a running stack is tests/test_supervisor.py's.

The host here records what the core would receive (a pure-function harness: what is handed
over is compared, not executed)."""

from __future__ import annotations

import json
import time

import numpy as np

from controller.params.quantities import ModelQuantities
from controller.servo.live import LiveTasks
from controller.servo.planning import Planner
from controller.servo.tasks import Limits
from robots.description import load_robot

Q = np.array([0.0, 0.7854, 3.1416, 0.0, 0.7854, 0.0])


class _Host:
    def __init__(self) -> None:
        self.waiting = False
        self.jobs: list[tuple] = []

    def set_live_waiting(self, v: bool) -> None:
        self.waiting = v

    def deliver_live(self, reply_id: str, replace: bool, segment, error: str) -> None:
        self.jobs.append((json.loads(reply_id), replace, segment, error))


def live(lockstep: bool) -> tuple[LiveTasks, _Host, np.ndarray, np.ndarray]:
    mq = ModelQuantities(load_robot())
    p, R, _ = mq.kinematics(Q)
    limits = Limits(0.5, 2.0, 5.0, 50.0, 0.05, 0.9, 0.05, mq.model.jointPlacements[2].translation.copy(),
                    np.full(6, -3.0), np.full(6, 3.5))
    host = _Host()
    return LiveTasks(limits, Planner(mq), 1e-3, lockstep, host), host, p, R


def task(kind: str, id_: str, **fields) -> bytes:
    return json.dumps({"id": id_, "task": {"kind": kind, **fields}}).encode()


def snap(tasks: LiveTasks, mode: str, p, R) -> dict:
    """The core's snapshot: where a task sent now starts (the last segment's end, or the pose held)."""
    segs = tasks.segments
    if segs:
        return {"mode": mode, "q": Q, "n_segments": len(segs), "index": 0, "pending": True, "last": len(segs) - 1,
                "p0": segs[-1].p1, "R0": segs[-1].R1}
    return {"mode": mode, "q": Q, "n_segments": 0, "index": 0, "pending": False, "last": -1, "p0": p, "R0": R}


def test_tasks_are_planned_in_order_or_refused_with_a_reason_in_lockstep():
    tasks, host, p, R = live(lockstep=True)
    for raw in (task("goto", "a", offset_m=[0.0, 0.03, 0.0], duration_s=1.0), b"{not json",
                task("goto", "b", ofset_m=[0.0, 0.03, 0.0]), task("line", "c", offset_m=[0.0, 0.0, 0.05], duration_s=1.0)):
        tasks.submit(raw)
    assert host.waiting
    while host.waiting:
        tasks.serve(snap(tasks, "RUNNING", p, R))
        reply_id, _, seg, error = host.jobs[-1]
        tasks.replied({"id": reply_id, "accepted": seg is not None})  # the core joins it
    assert [j[0] for j in host.jobs] == ["a", None, "b", "c"]
    assert [j[2] is not None for j in host.jobs] == [True, False, False, True]
    assert "ofset_m" in host.jobs[2][3]
    assert [s.spec.kind for s in tasks.segments] == ["goto", "line"]
    np.testing.assert_allclose(tasks.segments[1].p0, tasks.segments[0].p1)  # each from where the one before ends
    assert host.jobs[0][2].name == "goto0" and host.jobs[3][2].p0.tolist() == tasks.segments[0].p1.tolist()
    tasks.submit(task("hold", "d", duration_s=1.0))
    tasks.serve(snap(tasks, "SAFE_HOLD", p, R))
    assert host.jobs[-1] == ("d", False, None, "the servo is SAFE_HOLD, not accepting tasks")


def test_in_real_time_a_worker_plans_each_and_hands_it_over_later():
    tasks, host, p, R = live(lockstep=False)
    tasks.submit(task("goto", "a", offset_m=[0.0, 0.03, 0.0], duration_s=1.0))
    tasks.serve(snap(tasks, "RUNNING", p, R))
    deadline = time.monotonic() + 30.0
    while not host.jobs and time.monotonic() < deadline:
        time.sleep(0.001)
    (reply_id, replace, seg, error), = host.jobs
    assert (reply_id, replace, error) == ("a", False, "") and seg.kind.name == "goto"
    tasks.replied({"id": "a", "accepted": False, "message": "the servo is STOPPING, not accepting tasks"})
    assert tasks.segments == []  # refused by the core as it joined it: not in the mirror


def test_a_replacing_task_drops_what_was_queued_after_the_running_segment():
    tasks, host, p, R = live(lockstep=True)
    for name in ("a", "b"):
        tasks.submit(task("goto", name, offset_m=[0.0, 0.02, 0.0], duration_s=1.0))
        tasks.serve(snap(tasks, "RUNNING", p, R))
        tasks.replied({"id": name, "accepted": True})
    tasks.submit(json.dumps({"id": "c", "mode": "replace", "task": {"kind": "hold", "duration_s": 1.0}}).encode())
    tasks.serve(snap(tasks, "RUNNING", p, R))
    assert host.jobs[-1][1] is True
    tasks.replied({"id": "c", "accepted": True})
    assert [s.spec.kind for s in tasks.segments] == ["goto", "hold"]


def test_a_live_task_takes_a_null_space_task_and_a_selection_as_a_scenario_does():
    """The new fields arrive in a live message's JSON as in a scenario's TOML: a null-space task
    (its posture resolved into the core's segment) and a force task's free axis in the tool's
    axes - and a bad one is refused naming the field."""
    tasks, host, p, R = live(lockstep=True)
    tasks.limits = Limits(**{**tasks.limits.__dict__, "force_sensing": True, "named_q": {"home": Q}})
    for raw in (task("hold", "ns", duration_s=1.0, space="position", null_space={"posture": "home", "kp_limits": 100.0}),
                task("force", "sel", duration_s=1.0, force_N=[0.0, 0.0, 20.0], frame="tool", free_axis=[1.0, 0.0, 0.0]),
                task("hold", "bad", duration_s=1.0, space="position", null_space={"posture": "nowhere"})):
        tasks.submit(raw)
    while host.waiting:
        tasks.serve(snap(tasks, "RUNNING", p, R))
        reply_id, _, seg, error = host.jobs[-1]
        tasks.replied({"id": reply_id, "accepted": seg is not None})
    (_, _, ns, _), (_, _, sel, _), (_, _, bad, why) = host.jobs
    assert ns.null_space.active and np.allclose(ns.null_space.q_posture, Q) and ns.null_space.kp_limits == 100.0
    assert sel.has_force and sel.force.has_free_axis and np.allclose(sel.force.free_axis, R[:, 0])
    assert bad is None and "null_space.posture = 'nowhere': not a named configuration" in why
