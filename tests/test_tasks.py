"""Planning's validation of a whole segment at once (``Segment.motion_at``) against the
references the loop evaluates one cycle at a time (``Segment.reference``)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.servo.law import exp_so3
from controller.servo.tasks import Limits, TaskRejected, parse_task, plan

P0 = np.array([0.45, 0.15, 0.35])
R0 = exp_so3(np.array([0.1, -0.2, 0.3]))
Q0 = np.zeros(6)


def limits(radius: float = 1.5) -> Limits:
    return Limits(max_speed=2.0, max_angular_speed=6.0, max_acceleration=20.0, max_force_N=100.0,
                  max_approach_speed_m_s=0.1, workspace_radius=radius, min_z=-1.0, shoulder=np.zeros(3),
                  q_min=np.full(6, -3.0), q_max=np.full(6, 3.0), force_sensing=True)


def segments() -> dict:
    lim = limits()
    press = plan(parse_task({"kind": "force", "force_N": [0, 0, -10], "duration_s": 1.0}), 0, P0, R0, Q0, lim)
    return {
        "hold": plan(parse_task({"kind": "hold", "duration_s": 1.0}), 0, P0, R0, Q0, lim),
        "goto": plan(parse_task({"kind": "goto", "offset_m": [0.1, -0.05, 0.1], "rotate_deg": [10, 0, 20],
                                 "duration_s": 2.0, "settle_s": 0.3}), 0, P0, R0, Q0, lim),
        "line": plan(parse_task({"kind": "line", "offset_m": [0.0, 0.2, 0.0], "speed_m_s": 0.1}), 0, P0, R0, Q0, lim),
        "circle": plan(parse_task({"kind": "circle", "radius_m": 0.1, "period_s": 4.0, "revolutions": 1.5,
                                   "normal": [0, 0, 1], "center_direction": [-1, 0, 0]}), 0, P0, R0, Q0, lim),
        "press": press,
        "slide": plan(parse_task({"kind": "force", "force_N": [0, 0, -10], "offset_m": [0.05, 0, 0],
                                  "duration_s": 2.0}), 1, P0, R0, Q0, lim, previous=press),
    }


@pytest.mark.parametrize("kind", ["hold", "goto", "line", "circle", "press", "slide"])
def test_a_whole_segment_at_once_is_its_references_one_by_one(kind):
    seg = segments()[kind]
    ts = np.linspace(-0.1, seg.duration + 0.5, 777)  # before, during, after (clipped) and both ends
    p, v, w, a = seg.motion_at(ts)
    refs = [seg.reference(t) for t in ts]
    np.testing.assert_allclose(p, [r.p_m for r in refs], rtol=0, atol=1e-12)
    np.testing.assert_allclose(v, [r.v_m_s for r in refs], rtol=0, atol=1e-12)
    np.testing.assert_allclose(w, [r.w_rad_s for r in refs], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a, [r.a_m_s2 for r in refs], rtol=0, atol=1e-12)
    assert np.abs(v).max() > 0 or kind in ("hold", "press")  # the moving ones move


def test_a_circle_leaving_the_workspace_is_rejected_at_the_first_point_out():
    spec = parse_task({"kind": "circle", "radius_m": 0.2, "period_s": 4.0, "revolutions": 1.0,
                       "normal": [0, 0, 1], "center_direction": [-1, 0, 0]})
    radius = 0.6
    with pytest.raises(TaskRejected) as err:
        plan(spec, 3, P0, R0, Q0, limits(radius))
    # the first point out, one reference at a time (validation samples every 20 ms)
    seg = plan(spec, 3, P0, R0, Q0, limits())
    motion = seg.duration - seg.spec.settle_s
    times = np.linspace(0.0, motion, max(2, int(motion / 0.02) + 1))
    t_out = next(t for t in times if np.linalg.norm(seg.reference(t).p_m) > radius)
    assert f"task 3 (circle3): point at t = {t_out:.2f} s" in str(err.value)
    assert f"the workspace radius is {radius} m" in str(err.value)


def test_too_fast_is_rejected_with_the_peak_speed():
    spec = parse_task({"kind": "line", "offset_m": [0.4, 0.0, 0.0], "duration_s": 0.2})
    seg = plan(parse_task({"kind": "line", "offset_m": [0.4, 0.0, 0.0], "duration_s": 0.2}), 0, P0, R0, Q0,
               Limits(**{**limits().__dict__, "max_speed": 100.0, "max_acceleration": 1e4}))
    peak = max(np.linalg.norm(seg.reference(t).v_m_s) for t in np.linspace(0, seg.duration - seg.spec.settle_s, 11))
    with pytest.raises(TaskRejected, match=f"peak speed {peak:.3f} m/s exceeds 2.0 m/s"):
        plan(spec, 0, P0, R0, Q0, limits())
