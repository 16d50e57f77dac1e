"""The servo's task sequence (tests/oracles/servo/sequence.py, the oracle of the core's) on its own: the segment clock, the hold
reference between and after segments, live tasks, and the shift that force tasks leave behind."""

import numpy as np
import pytest

from controller.servo.force import ForceSpec
from controller.servo.law import exp_so3
from tests.oracles.servo.sequence import TaskSequence, still
from controller.servo.tasks import Segment, TaskSpec

P0 = np.array([0.5, 0.1, 0.3])
R0 = exp_so3(np.array([0.1, -0.2, 0.3]))


def hold(index: int, p, duration: float = 1.0, R=R0) -> Segment:
    p = np.asarray(p, float)
    return Segment(TaskSpec("hold", duration_s=duration), index, duration, p, R, p, R)


def press(index: int, p, n=(0.0, 0.0, -1.0), duration: float = 1.0, **kw) -> Segment:
    seg = hold(index, p, duration)
    seg.force = ForceSpec(5.0 * np.asarray(n, float), **kw)
    return seg


def test_the_clock_runs_through_the_segments_and_carries_the_time_beyond_each():
    seq = TaskSequence(still(P0, R0), [hold(0, P0, 0.25), hold(1, P0 + 0.1, 0.5)])
    ticks = []
    while seq.pending:
        if (seg := seq.expired()) is not None:
            ticks.append(("end", seg.index))
            seq.advance()
            continue
        ticks.append(round(seq.tick(0.1), 9))
    # 0.3 s into segment 0 ends it; the 0.05 s past its 0.25 s carry into segment 1
    assert ticks == [0.0, 0.1, 0.2, ("end", 0), 0.05, 0.15, 0.25, 0.35, 0.45, ("end", 1)]
    assert seq.current is None and seq.expired() is None
    np.testing.assert_array_equal(seq.final_ref.p_m, P0 + 0.1)  # the end of the last one is held


def test_before_any_segment_and_with_none_planned_the_hold_reference_is_held():
    seq = TaskSequence(still(P0, R0))
    assert not seq.pending and seq.current is None and seq.following is None
    start, p, R = seq.live_start()
    assert start is None
    np.testing.assert_array_equal(p, P0)
    np.testing.assert_array_equal(R, R0)


def test_a_live_task_starts_at_the_end_of_the_last_segment_or_replaces_all_after_the_current():
    a, b, c = hold(0, P0), hold(1, P0 + 0.1), hold(2, P0 + 0.2)
    seq = TaskSequence(still(P0, R0), [a, b])
    start, p, _ = seq.live_start()
    assert start is b
    np.testing.assert_array_equal(p, b.p1)
    seq.add(c)
    assert seq.segments == [a, b, c]
    d = hold(3, P0 - 0.1)
    seq.add(d, replace=True)  # segment 0 runs: what was queued after it goes
    assert seq.segments == [a, d] and seq.following is d


def test_a_press_shifts_what_follows_along_its_force_by_where_the_contact_left_the_tool():
    seq = TaskSequence(still(P0, R0), [press(0, P0), hold(1, P0 + [0.1, 0.0, 0.0])])
    contact = P0 + [0.003, -0.002, -0.012]  # stopped 12 mm lower, moved a little across
    seq.leave_force(seq.current, contact)
    seq.advance()
    ref = seq.shifted(seq.current.reference(0.0))
    # along the force only: the plan's x and y are kept
    np.testing.assert_allclose(ref.p_m, P0 + [0.1, 0.0, -0.012], atol=1e-15)
    np.testing.assert_array_equal(ref.R, R0)


def test_after_a_complying_press_the_shift_is_across_the_force_too():
    seq = TaskSequence(still(P0, R0), [press(0, P0, comply=True), hold(1, P0)])
    contact = P0 + [0.003, -0.002, -0.012]
    seq.complied()
    seq.leave_force(seq.current, contact)
    seq.advance()
    np.testing.assert_allclose(seq.shifted(seq.current.reference(0.0)).p_m, contact, atol=1e-15)
    # and only for those force segments: the next press shifts along its force again
    seq.add(press(2, P0))
    seq.add(hold(3, P0))
    seq.advance()
    seq.leave_force(seq.current, contact + [0.01, 0.0, -0.001])
    seq.advance()
    np.testing.assert_allclose(seq.shifted(seq.current.reference(0.0)).p_m, contact + [0.0, 0.0, -0.001], atol=1e-15)


def test_an_aligned_face_keeps_its_tilt_and_the_shift_rotates_velocities_too():
    seq = TaskSequence(still(P0, R0), [press(0, P0, align=True), hold(1, P0)])
    tilt = exp_so3(np.array([0.02, -0.01, 0.0]))
    seq.keep_alignment(seq.current, tilt @ R0)
    seq.advance()
    ref = seq.current.reference(0.0)
    moving = ref.__class__(ref.p_m, ref.v_m_s, ref.a_m_s2, ref.R, np.array([0.0, 0.0, 1.0]), np.zeros(3))
    out = seq.shifted(moving)
    np.testing.assert_allclose(out.R, tilt @ R0, atol=1e-15)
    np.testing.assert_allclose(out.w_rad_s, tilt @ [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_array_equal(out.p_m, ref.p_m)  # no press offset was taken


def test_joint_space_references_are_absolute_and_end_the_shift():
    seq = TaskSequence(still(P0, R0), [press(0, P0), hold(1, P0)])
    seq.leave_force(seq.current, P0 + [0.0, 0.0, -0.01])
    seq.advance()
    assert seq.shifted(seq.current.reference(0.0)).p_m[2] == pytest.approx(P0[2] - 0.01)
    seq.absolute()
    ref = seq.current.reference(0.0)
    assert seq.shifted(ref) is ref


def test_restart_runs_from_the_first_segment():
    seq = TaskSequence(still(P0, R0), [hold(0, P0, 0.1), hold(1, P0, 0.1)])
    seq.tick(0.15)
    seq.advance()
    seq.restart()
    assert seq.index == 0 and seq.t_s == 0.0 and seq.current is seq.segments[0]
