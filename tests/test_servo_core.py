"""The compiled servo's pure parts (core/src/servo_law.cpp) against their Python oracles
(tests/oracles/servo, and controller/servo/tasks.py's Segment for the references) on random
inputs: the SO(3) maps, the laws (eq. 9, 20, 32-34), the joint observer with missing and late
frames, active force control, and every segment kind's reference. The cycle around them is
tested by the scenarios (tests/test_scenarios.py, tests/test_lockstep.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import opspace_core as core
from controller.params.quantities import ModelQuantities
from controller.servo.core_params import core_gains, core_segment
from controller.servo.force import ForceSpec
from controller.servo.law import Gains, Reference, exp_so3, log_so3
from controller.servo.planning import Planner
from controller.servo.tasks import Limits, TaskSpec, plan
from robots.description import load_robot
from tests.oracles.servo import estimator as oracle_estimator
from tests.oracles.servo import force as oracle_force
from tests.oracles.servo import law as oracle_law

ROBOT = load_robot()
MQ = ModelQuantities(ROBOT)
RNG = np.random.default_rng(42)


def _rotations(k: int) -> list[np.ndarray]:
    out = [np.eye(3), exp_so3(np.array([math.pi, 0.0, 0.0])), exp_so3(np.array([0.0, math.pi - 1e-5, 0.0]))]
    for _ in range(k):
        axis = RNG.normal(size=3)
        out.append(exp_so3(axis / np.linalg.norm(axis) * RNG.uniform(0, math.pi)))
    return out


def test_the_rotation_maps_are_the_planners():
    for w in [np.zeros(3), np.array([1e-10, 0, 0]), *RNG.normal(size=(200, 3)) * 2.0]:
        np.testing.assert_allclose(core.exp_so3(w), exp_so3(w), rtol=0, atol=1e-14)
    for R in _rotations(200):
        np.testing.assert_allclose(core.log_so3(R), log_so3(R), rtol=0, atol=1e-12)


def _coefficients(q: np.ndarray):
    """The set at q, as the Python API gives it and as the core's laws take it (its own fields)."""
    return MQ.evaluate(q, derivatives=True), MQ.core.evaluate(q, MQ.frame, MQ._policy, True)


def _reference() -> Reference:
    return Reference(RNG.normal(size=3) * 0.3, RNG.normal(size=3), RNG.normal(size=3), _rotations(1)[-1],
                     RNG.normal(size=3), RNG.normal(size=3))


def _core_reference(r: Reference) -> core.Reference:
    out = core.Reference()
    out.p, out.v, out.a, out.R, out.w, out.dw = r.p_m, r.v_m_s, r.a_m_s2, r.R, r.w_rad_s, r.dw_rad_s2
    return out


@pytest.mark.parametrize("m", [6, 3])
def test_the_motion_law_is_eq_32_as_the_oracle_computes_it(m):
    gains = Gains(kvq=13.0)
    for _ in range(30):
        q = RNG.uniform(ROBOT.q_min_rad, ROBOT.q_max_rad)
        c, cc = _coefficients(q)
        qd = RNG.normal(size=6)
        p, R, v, w = RNG.normal(size=3), _rotations(1)[-1], RNG.normal(size=3), RNG.normal(size=3)
        ref = _reference()
        e = oracle_law.orientation_error(R, ref.R)
        f_m = oracle_law.motion_command(p, R, v, w, ref, gains, m, e)
        np.testing.assert_allclose(core.motion_command(p, R, v, w, _core_reference(ref), core_gains(gains), m, e), f_m,
                                   rtol=0, atol=1e-9)
        xdot = np.concatenate([v, w])[:m]
        J, Lam, B, C = (c.J6, c.Lambda6, c.B6, c.C6) if m == 6 else (c.J6[:3], c.Lambda3, c.B3, c.C3)
        law = oracle_law.MotionLaw(J, Lam, c.A, B, C, c.g)
        expected = law.torque(qd, xdot, f_m, gains.kvq, oracle_law.qd_products(qd))
        scale = max(1.0, np.abs(expected).max())
        np.testing.assert_allclose(core.motion_torque(cc, m, qd, xdot, f_m, gains.kvq), expected, rtol=0,
                                   atol=1e-12 * scale * np.linalg.cond(c.A))
        # the general form, with a posture acceleration (N^T A posture, eq. 24)
        posture = RNG.normal(size=6)
        tm = oracle_law.TaskMatrices.motion(m)
        expected = oracle_law.unified_torque(J, Lam, c.A, B, C, c.g, qd, xdot, f_m, gains, tm, posture=posture,
                                             A_inv=c.A_inv)
        got = core.unified_torque(cc, J, Lam, m, qd, xdot, f_m, core_gains(gains), None, None, posture, None)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-11 * max(1.0, np.abs(expected).max()) * np.linalg.cond(c.A))


def test_the_joint_space_laws_and_friction_feedforward_are_the_oracles():
    """Joint-space computed torque (joint goto segments), the joint PD + gravity baseline (a
    task's ``controller = "joint_pd"``) and the modelled friction's cancelling torque."""
    gains = Gains()
    for _ in range(30):
        q = RNG.uniform(ROBOT.q_min_rad, ROBOT.q_max_rad)
        c, cc = _coefficients(q)
        qd, q_d, qd_d, qdd_d = RNG.normal(size=(4, 6))
        expected = oracle_law.joint_computed_torque(c.A, c.Bj, c.Cj, c.g, q, qd, q_d, qd_d, qdd_d, gains)
        np.testing.assert_allclose(core.joint_computed_torque(cc, q, qd, q_d, qd_d, qdd_d, core_gains(gains)), expected,
                                   rtol=0, atol=1e-12 * max(1.0, np.abs(expected).max()))
        kp, kd = RNG.uniform(10, 500, size=6), RNG.uniform(1, 50, size=6)
        expected = oracle_law.joint_pd_gravity(c.g, q, qd, q_d, qd_d, kp, kd)
        np.testing.assert_allclose(core.joint_pd_gravity(c.g, q, qd, q_d, qd_d, kp, kd), expected, rtol=0,
                                   atol=1e-12 * max(1.0, np.abs(expected).max()))
    viscous, pos, neg = RNG.uniform(0, 5, size=6), RNG.uniform(0, 3, size=6), RNG.uniform(0, 3, size=6)
    model = oracle_law.FrictionModel(viscous, pos, neg, 0.01)
    for qd in (*RNG.normal(scale=0.05, size=(20, 6)), np.zeros(6)):
        np.testing.assert_allclose(core.friction_torque(viscous, pos, neg, 0.01, qd), model.torque(qd), rtol=0, atol=1e-14)


def test_the_force_law_with_selection_matrices_is_the_oracles():
    gains = Gains()
    for align, comply, free in ((False, False, False), (True, False, False), (False, True, False), (True, True, False),
                                (False, False, True), (True, False, True)):
        n = RNG.normal(size=3)
        n /= np.linalg.norm(n)
        a = np.cross(n, RNG.normal(size=3)) if free else None  # a free axis across n
        a = a / np.linalg.norm(a) if free else None
        tm = oracle_force.force_task_matrices(n, align, comply, a)
        om, omt = core.force_task_matrices(n, align, comply, a)
        np.testing.assert_array_equal(om, tm.omega)
        np.testing.assert_array_equal(omt, tm.omega_tilde)
        q = RNG.uniform(ROBOT.q_min_rad, ROBOT.q_max_rad)
        c, cc = _coefficients(q)
        qd, xdot, f_m, f_a, xdot_f = (RNG.normal(size=6) for _ in range(5))
        expected = oracle_law.unified_torque(c.J6, c.Lambda6, c.A, c.B6, c.C6, c.g, qd, xdot, f_m, gains, tm, f_a=f_a,
                                             xdot_f=xdot_f)
        got = core.unified_torque(cc, c.J6, c.Lambda6, 6, qd, xdot, f_m, core_gains(gains), (om, omt), f_a, None, xdot_f)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-11 * max(1.0, np.abs(expected).max()))
        if not align:  # eq. 25: the redundant 3-D task with the translational selection
            tm3 = oracle_law.TaskMatrices(tm.omega[:3, :3], tm.omega_tilde[:3, :3])
            expected = oracle_law.unified_torque(c.J6[:3], c.Lambda3, c.A, c.B3, c.C3, c.g, qd, xdot[:3], f_m[:3],
                                                 gains, tm3, f_a=f_a[:3], xdot_f=xdot_f[:3])
            got = core.unified_torque(cc, c.J6[:3], c.Lambda3, 3, qd, xdot[:3], f_m[:3], core_gains(gains), (om, omt),
                                      f_a, None, xdot_f)
            np.testing.assert_allclose(got, expected, rtol=0, atol=1e-11 * max(1.0, np.abs(expected).max()))


def test_the_joint_observer_is_the_oracles_with_missing_and_late_frames():
    for bandwidth, dt in ((50.0, 1e-3), (50.0, 4e-3), (20.0, 2e-3)):
        n = 6
        a, b = core.JointObserver(n, dt, bandwidth), oracle_estimator.JointObserver(n, dt, bandwidth)
        t, q = 0.0, np.zeros(n)
        previous = q.copy()
        late_pending = np.zeros(n, dtype=bool)
        for k in range(600):
            step = dt * (2 if RNG.random() < 0.05 else 1)  # a skipped deadline now and then
            t += step
            previous = q.copy()
            q = 0.4 * np.sin(3 * t + np.arange(n)) + 0.01 * RNG.normal(size=n) * 0
            valid = RNG.random(n) > 0.1 if k > 3 else np.ones(n, dtype=bool)
            accel = RNG.normal(size=n) if k % 3 else None
            late_q = previous if late_pending.any() else None
            late_valid = late_pending.copy() if late_pending.any() else None
            qa, va = a.update(q, valid.tolist(), accel, step, late_q, None if late_valid is None else late_valid.tolist())
            qb, vb = b.update(q, valid, accel, step, late_q, late_valid)
            np.testing.assert_allclose(qa, qb, rtol=0, atol=1e-12)
            np.testing.assert_allclose(va, vb, rtol=0, atol=1e-9)
            np.testing.assert_allclose(a.since_s, b.since_s, rtol=0, atol=1e-15)
            late_pending = ~valid & (RNG.random(n) < 0.5)  # some missing frames arrive late, next cycle
        assert a.initialised and b.initialised


def _force_specs() -> list[ForceSpec]:
    return [ForceSpec(np.array([0.0, 0.0, -15.0])), ForceSpec(np.array([3.0, -2.0, -12.0]), ramp_s=0.3, align=True),
            ForceSpec(np.array([0.0, 0.0, -10.0]), comply=True, approach_limit_m=0.02),
            ForceSpec(np.array([0.0, 0.0, -10.0]), free_axis_W=np.array([0.6, 0.8, 0.0])),  # one free tangent
            ForceSpec(np.array([0.0, 0.0, -15.0]), align=True, m_d_W=np.array([0.3, -0.2, 0.0]))]  # a desired moment


def _core_force_spec(s: ForceSpec) -> core.ForceSpec:
    out = core.ForceSpec()
    out.f_d_W, out.n = s.f_d_W, s.n
    out.approach_speed_m_s, out.ramp_s, out.contact_N, out.approach_limit_m = (s.approach_speed_m_s, s.ramp_s,
                                                                                s.contact_N, s.approach_limit_m)
    out.align, out.comply = s.align, s.comply
    if s.free_axis_W is not None:
        out.has_free_axis, out.free_axis = True, s.free_axis_W
    if s.m_d_W is not None:
        out.m_d_W = s.m_d_W
    return out


def test_active_force_control_is_the_oracles_through_approach_contact_loss_and_retargeting():
    g = oracle_force.ForceGains(kpf=3.0, kif=20.0, integral_limit_N=10.0, loss_s=0.05, kpm=3.0, kim=20.0,
                                integral_limit_Nm=0.5, kam=0.5, max_align_speed_rad_s=0.5, kac=0.005,
                                max_comply_speed_m_s=0.02)
    cg = core.ForceGains()
    for name in ("kpf", "kif", "integral_limit_N", "loss_s", "kpm", "kim", "integral_limit_Nm", "kam",
                 "max_align_speed_rad_s", "kac", "max_comply_speed_m_s"):
        setattr(cg, name, getattr(g, name))
    for spec in _force_specs():
        a, b = core.ForceControl(_core_force_spec(spec), cg), oracle_force.ForceControl(spec, g)
        p = np.array([0.5, 0.0, 0.3])
        for k in range(800):
            contact = 200 < k < 500 or k > 560  # the surface found, lost, found again
            f = -spec.n * (spec.contact_N * 4 if contact else 0.1) + RNG.normal(size=3) * 0.3
            m = RNG.normal(size=3) * 0.05 if spec.align else None
            p = p + spec.n * 1e-5
            if k == 650:  # the next segment along the same direction asks another force
                nxt = ForceSpec(spec.f_d_W * 1.5, align=spec.align, comply=spec.comply, free_axis_W=spec.free_axis_W,
                                m_d_W=spec.m_d_W)
                a.retarget(_core_force_spec(nxt))
                b.retarget(nxt)
            if k == 700:
                a.ramp_from_measured()
                b.ramp_from_measured()
            fa, xf, fr, phase = a.step(f, p, 1e-3, m)
            cmd = b.step(f, p, 1e-3, m)
            np.testing.assert_allclose(fa, cmd.f_a, rtol=0, atol=1e-12)
            np.testing.assert_allclose(xf, cmd.xdot_f_des, rtol=0, atol=1e-12)
            np.testing.assert_allclose(fr, cmd.f_ref_W, rtol=0, atol=1e-12)
            assert phase == int(cmd.phase)
            om, omt = a.tm()
            np.testing.assert_array_equal(om, b.tm.omega)
        assert (a.contacts_made, a.contacts_lost, a.no_contact) == (b.contacts_made, b.contacts_lost, b.no_contact)


def _segments() -> list:
    p0, R0, _ = MQ.kinematics(ROBOT.configuration("qn"))
    limits = Limits(1.5, 3.0, 15.0, 100.0, 0.1, 0.95, 0.05, ROBOT.model.jointPlacements[2].translation.copy(),
                    ROBOT.q_min_rad, ROBOT.q_max_rad, True)
    planner = Planner(MQ)
    q0 = ROBOT.configuration("qn")
    specs = [TaskSpec("hold", duration_s=0.5), TaskSpec("goto", offset_m=(0.05, -0.03, 0.02), rotate_deg=(5, -10, 20),
                                                         duration_s=1.2, settle_s=0.2),
             TaskSpec("line", offset_m=(0.0, 0.1, -0.05), speed_m_s=0.1), TaskSpec("circle", radius_m=0.05, period_s=2.0),
             TaskSpec("joint_goto", q_deg=(10, 40, -170, 5, 30, 10), duration_s=1.5),
             TaskSpec("line", offset_m=(0.05, 0.0, 0.0), duration_s=1.0, controller="joint_pd")]
    segs = [plan(s, i, p0, R0, q0, limits, planner, 1e-3) for i, s in enumerate(specs)]
    press = plan(TaskSpec("force", force_N=(0, 0, -10), duration_s=1.0), 6, p0, R0, q0, limits, planner, 1e-3)
    slide = plan(TaskSpec("force", force_N=(0, 0, -10), offset_m=(0.03, 0.0, 0.0), duration_s=1.0), 7, press.p1,
                 press.R1, q0, limits, planner, 1e-3, press)
    return segs + [press, slide]


def test_every_segment_kinds_reference_is_the_planners():
    for seg in _segments():
        c = core_segment(seg)
        times = np.concatenate([[0.0, seg.duration, seg.duration + 0.3, -0.1], RNG.uniform(0, seg.duration, 300)])
        for t in times:
            p, v, a, R, w, dw = c.reference(float(t))
            r = seg.reference(float(t))
            for got, want in ((p, r.p_m), (v, r.v_m_s), (a, r.a_m_s2), (R, r.R), (w, r.w_rad_s), (dw, r.dw_rad_s2)):
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-12, err_msg=f"{seg.name} t={t}")
            if seg.joint_space or seg.spec.controller == "joint_pd":
                for got, want in zip(c.joint_reference(float(t)), seg.joint_reference(float(t))):
                    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12, err_msg=f"{seg.name} joints t={t}")


def test_the_trapezoid_and_min_jerk_profiles_are_the_planners():
    from controller.servo.tasks import SmoothTrapezoid, min_jerk
    for _ in range(50):
        tp = SmoothTrapezoid(RNG.uniform(0.01, 2.0), RNG.uniform(0.05, 1.0), RNG.uniform(0.05, 1.0))
        c = core.Trapezoid()
        c.distance, c.v, c.t_ramp = tp.distance, tp.v, min(tp.t_ramp, tp.distance / tp.v)
        tp = SmoothTrapezoid(c.distance, c.v, c.t_ramp)
        assert c.duration == tp.duration
        for t in RNG.uniform(-0.1, tp.duration + 0.1, 20):
            np.testing.assert_allclose(c(float(t)), tp(float(t)), rtol=0, atol=1e-13)
    for t in np.linspace(-0.2, 1.2, 141):
        np.testing.assert_allclose(core.min_jerk(float(t)), min_jerk(float(t)), rtol=0, atol=1e-14)
