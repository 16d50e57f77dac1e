"""The null-space task (eq. 24, ``[task.null_space]``): the compiled a_0 against its oracle on
random inputs, dynamically consistent - it leaves the task's acceleration unchanged to rounding -
validated with errors naming the field, and in lockstep (examples/null_space.toml): a posture
reached in the null space of the redundant 3-D task, a joint kept inside its limit margin, the
manipulability climbed, the tool still within its bound."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import opspace_core as core
from controller.params.quantities import ModelQuantities
from controller.servo.law import Gains
from controller.servo.core_params import core_gains
from controller.servo.tasks import Limits, NullSpaceSpec, NullSpacePlan, TaskRejected, TaskSpec, plan
from robots.description import load_robot
from tests.oracles.servo.law import null_space_acceleration
from tests.test_scenarios import run_lockstep, seg, trace_of  # noqa: F401 (the session's lockstep runs, cached)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
ROBOT = load_robot()


def _coeff_dict(c) -> dict:
    return {"q": c.q, "p_WE": c.p_WE, "R_WE": c.R_WE, "J6": c.J6, "Lambda6": c.Lambda6, "P6": c.P6, "B6": c.B6,
            "C6": c.C6, "Lambda3": c.Lambda3, "P3": c.P3, "B3": c.B3, "C3": c.C3, "Bj": c.Bj, "Cj": c.Cj, "g": c.g,
            "A": c.A, "A_inv": c.A_inv, "sigma_min6": c.sigma_min6, "singular_dims6": c.singular_dims6,
            "grad_log_w6": c.grad_log_w6, "dJ": None, "dg": None}


def _core_task(p: NullSpacePlan) -> core.NullSpaceTask:
    t = core.NullSpaceTask()
    t.active, t.has_posture = True, p.q_posture is not None
    if p.q_posture is not None:
        t.q_posture = p.q_posture
    t.kp_posture, t.kp_limits, t.kp_singularity, t.max_accel = p.kp_posture, p.kp_limits, p.kp_singularity, p.max_accel
    t.q_lo, t.q_hi = p.q_lo, p.q_hi
    return t


def test_the_compiled_null_space_acceleration_is_the_oracles():
    rng = np.random.default_rng(11)
    lo, hi = ROBOT.q_min_rad, ROBOT.q_max_rad
    for i in range(200):
        margin = rng.uniform(0.0, 0.3)
        p = NullSpacePlan(rng.uniform(lo, hi) if i % 3 else None, rng.uniform(0, 50), lo + margin, hi - margin,
                          rng.uniform(0, 100) * (i % 2), rng.uniform(0, 5) * (i % 5 != 0), rng.uniform(1, 30))
        q, grad = rng.uniform(lo - 0.2, hi + 0.2), rng.normal(scale=5, size=6)
        assert np.allclose(_core_task(p).acceleration(q, grad), null_space_acceleration(p, q, grad), rtol=1e-14,
                           atol=1e-13)


@pytest.mark.parametrize("m", [3, 6])
def test_the_null_space_torque_leaves_the_task_acceleration_unchanged(m):
    """J A^-1 N^T A a_0 = 0 (eq. 24's dynamic consistency) with the compiled law: the torque with
    a null-space acceleration minus the torque without it accelerates the task by nothing."""
    mq = ModelQuantities(ROBOT)
    rng = np.random.default_rng(12 + m)
    gains = core_gains(Gains())
    checked = 0
    for _ in range(40):
        q = rng.uniform(ROBOT.q_min_rad, ROBOT.q_max_rad)
        c = mq.evaluate(q, derivatives=False)
        if c.singular_dims6:
            continue  # the singular split's Lambda is not the inverse there (sec. 6): N^T J^T is not 0
        J, Lam = (c.J6, c.Lambda6) if m == 6 else (c.J6[:3], c.Lambda3)
        qd, a0 = rng.normal(scale=0.3, size=6), rng.normal(scale=10, size=6)
        args = (_coeff_dict(c), J, Lam, m, qd, J @ qd, rng.normal(size=m), gains, None, None)
        d = core.unified_torque(*args[:10], posture=a0, xdot_f=None) - core.unified_torque(*args[:10], posture=None,
                                                                                           xdot_f=None)
        assert np.abs(d).max() > 1e-3 or m == 6  # it does act (in the 3-D task's null space)
        scale = np.abs(J @ c.A_inv @ (c.A @ a0)).max()
        assert np.abs(J @ c.A_inv @ d).max() <= 1e-12 * max(1.0, scale) * np.linalg.cond(c.A), (m, q)
        checked += 1
    assert checked >= 20


def _limits() -> Limits:
    return Limits(1.0, 2.0, 10.0, 50.0, 0.05, 0.95, 0.15, np.array([0, 0, 0.67]), ROBOT.q_min_rad, ROBOT.q_max_rad,
                  False, dict(ROBOT.named_configurations))


@pytest.mark.parametrize("table, message", [
    ({"posture": "nowhere"}, "null_space.posture = 'nowhere': not a named configuration of the robot; known: ['qn'"),
    ({"posture": [0.0] * 5}, "null_space.posture: 5 values, the arm has 6 joints"),
    ({"posture_deg": [0, 0, 0, 0, 120, 0]}, "null_space.posture: joint 5 at 120.0 deg is outside its limits"),
    ({"kp_limits": -1.0}, "null_space.kp_limits = -1.0: must be >= 0"),
    ({"posture": "qn", "posture_deg": [0.0] * 6}, "give posture or posture_deg, not both"),
    ({"kp_posture": 10.0}, "null_space: no term"),
    ({"kp_limits": 10.0, "limit_margin_deg": 200.0}, "null_space.limit_margin_deg = 200.0: allowed from 0"),
])
def test_a_bad_null_space_task_is_refused_naming_the_field(table, message):
    spec = TaskSpec("hold", "h", duration_s=1.0, space="position", null_space=NullSpaceSpec(**table))
    qn = ROBOT.named_configurations["qn"]
    with pytest.raises(TaskRejected) as info:
        plan(spec, 2, np.array([0.7, -0.15, 0.6]), np.eye(3), qn, _limits())
    assert str(info.value).startswith("task 2 (h): null_space") and message in str(info.value), str(info.value)


def test_a_joint_goto_has_no_null_space():
    spec = TaskSpec("joint_goto", "j", duration_s=1.0, q_deg=(0, 45, -180, 0, 45, 0),
                    null_space=NullSpaceSpec(kp_limits=10.0))
    with pytest.raises(TaskRejected, match="a joint_goto has no null space"):
        plan(spec, 0, np.zeros(3), np.eye(3), ROBOT.named_configurations["qn"], _limits())


def test_the_null_space_chooses_the_configuration_and_the_tool_stays(run_lockstep):
    r = run_lockstep(EXAMPLES / "null_space.toml")
    assert r["ok"], [(s["name"], s["violations"]) for s in r["segments"]]
    posture, limits, wrist = seg(r, "posture"), seg(r, "limit"), seg(r, "away_from_singularity")
    print({s["name"]: (s.get("null_space"), s["pos_err_mm"]) for s in r["segments"]})
    err = posture["null_space"]["posture_err_deg"]
    assert err["final"] < 0.05 * err["start"]  # the posture reached, in the null space
    assert posture["pos_err_mm"]["max"] < 1.0  # the tool did not notice
    # the posture asks for joint 5 beyond the limit margin: the limit's spring keeps it inside
    assert limits["null_space"]["limit_margin_deg"]["min"] > 0.5 * 15.0
    assert limits["pos_err_mm"]["max"] < 1.0
    w = wrist["null_space"]["log_w6"]
    assert w["final"] > w["start"] + math.log(2)  # the manipulability more than doubled
    assert wrist["pos_err_mm"]["max"] < 1.0
    # a line whose dynamically consistent motion takes joint 5 into its limit: without the springs
    # it stops there (and the tool leaves its line); with them it does not, the tool on its line
    trace = trace_of(EXAMPLES / "null_space.toml")
    names = [s["name"] for s in r["segments"]]
    q5_max = {n: math.degrees(trace["q_true_rad"][trace["segment"] == names.index(n), 4].max())
              for n in ("line_unguarded", "line_limited")}
    upper = math.degrees(ROBOT.q_max_rad[4])
    print(f"joint 5 at most {q5_max} deg (limit {upper:.1f})")
    assert q5_max["line_unguarded"] > upper - 0.5 and seg(r, "line_unguarded")["pos_err_mm"]["max"] > 3.0
    assert q5_max["line_limited"] < upper - 2.0 and seg(r, "line_limited")["pos_err_mm"]["max"] < 1.0
