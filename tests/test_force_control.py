"""Active force control (sec. 4): the selection matrices, the law against forward dynamics, the
force direction's phases, and the validation of force tasks. Pure functions and the planner;
the closed loop against the emulator's contact runs in tests/test_scenarios.py."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from controller.params.quantities import ModelQuantities
from tests.oracles.servo.force import (
    ForceControl, ForceGains, ForcePhase, ForceSpec, applied_force_W, applied_moment_W, force_task_matrices,
)
from tests.oracles.servo.law import Gains, exp_so3, unified_torque
from controller.servo.tasks import Limits, TaskRejected, TaskSpec, plan, plan_all
from tests.oracles.plant.environment import sensor_wrench_S
from robots.description import load_robot

ROBOT = load_robot()
MQ = ModelQuantities(ROBOT)
Q_DOWN = np.array([0.0, 0.785398, -3.141593, 0.0, -0.785398, 0.0])  # examples/contact.toml: the tool points down
GAINS = ForceGains(kpf=3.0, kif=20.0, integral_limit_N=10.0, loss_s=0.05)
DOWN_20N = ForceSpec(np.array([0.0, 0.0, -20.0]), approach_speed_m_s=0.02, ramp_s=0.5, contact_N=2.0)


def test_force_task_matrices_are_eq15_and_eq18():
    n = np.array([0.3, -0.4, 0.5])
    n /= np.linalg.norm(n)
    tm = force_task_matrices(n)
    np.testing.assert_allclose(tm.omega + tm.omega_tilde, np.eye(6), atol=1e-15)
    np.testing.assert_allclose(tm.omega @ tm.omega_tilde, np.zeros((6, 6)), atol=1e-15)  # complementary
    np.testing.assert_allclose(tm.omega_tilde[:3, :3] @ n, n)  # force along n
    np.testing.assert_allclose(tm.omega[:3, :3] @ n, np.zeros(3), atol=1e-15)  # no motion control along n
    np.testing.assert_allclose(tm.omega[3:, 3:], np.eye(3))  # orientation fully under motion control
    assert not tm.motion_only


def test_applied_force_is_the_opposite_of_what_the_sensor_feels():
    """The sensor measures what the environment exerts on the tool, in its own axes: a table
    pushing up (+z world) on a tool whose sensor axes are turned; the tool applies -z."""
    R_WS = exp_so3(np.array([np.pi, 0.0, 0.0]))  # sensor z pointing down
    F_S = np.array([0.0, 0.0, -15.0, 0.0, 0.0, 0.0])  # +15 N along world z, seen in S
    np.testing.assert_allclose(applied_force_W(F_S, R_WS), [0.0, 0.0, -15.0], atol=1e-12)


def test_aligning_task_matrices_control_the_moments_across_the_force():
    """Sigma_r of an aligning task keeps the rotation about n under motion control; the moments
    about the two axes across n are force-controlled (eq. 15, 18 with Sigma_r = diag(0, 0, 1) in
    a frame whose z is n)."""
    n = np.array([0.3, -0.4, 0.5])
    n /= np.linalg.norm(n)
    tm = force_task_matrices(n, align=True)
    np.testing.assert_allclose(tm.omega + tm.omega_tilde, np.eye(6), atol=1e-15)
    np.testing.assert_allclose(tm.omega @ tm.omega_tilde, np.zeros((6, 6)), atol=1e-15)
    np.testing.assert_allclose(tm.omega[:3, :3], force_task_matrices(n).omega[:3, :3])  # forces as before
    np.testing.assert_allclose(tm.omega[3:, 3:] @ n, n)  # rotation about n: motion
    t = np.cross(n, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(tm.omega_tilde[3:, 3:] @ t, t, atol=1e-15)  # across n: moment


def test_applied_moment_inverts_the_emulators_sensor_model():
    """The emulator carries the environment's wrench on the tool point to the sensor
    (plant_emulator/environment.py); the servo's applied_moment_W/applied_force_W recover the
    wrench the tool applies (its opposite) from the sensor's reading: independent code, one
    physics."""
    rng = np.random.default_rng(4)
    R_WS = exp_so3(rng.normal(size=3))
    p_WS, p_WT = rng.normal(size=3), rng.normal(size=3)
    w_env = rng.normal(size=6) * [10, 10, 10, 1, 1, 1]
    F_S = sensor_wrench_S(w_env, R_WS, p_WS, p_WT)
    np.testing.assert_allclose(applied_force_W(F_S, R_WS), -w_env[:3], atol=1e-12)
    np.testing.assert_allclose(applied_moment_W(F_S, R_WS, p_WS - p_WT), -w_env[3:], atol=1e-12)


@pytest.mark.parametrize("seed, align, comply", [(1, False, False), (2, False, False), (3, False, False),
                                                 (1, True, False), (5, True, False), (6, False, True), (7, True, True)])
def test_unified_law_with_force_against_forward_dynamics(seed, align, comply):
    """eq. 20 with Omega != I and an environment wrench F_env on the tool: forward dynamics
    (pinocchio ABA, no code shared with the law) gives the decoupled end effector of sec. 4,

        xdd = Omega F_m* + Omega~ F_s* + Lambda^-1 (Omega~ F_a* + F_env),

    so in steady state (xdd = 0, F_s* = 0) the applied force equals F_a* along n."""
    rng = np.random.default_rng(seed)
    q = Q_DOWN + rng.uniform(-0.1, 0.1, 6)
    c = MQ.evaluate(q)
    qd = rng.uniform(-0.5, 0.5, 6)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    tm = force_task_matrices(n, align, comply)
    f_lin = rng.uniform(-20, 20, 3) if comply else rng.uniform(-20, 20) * n
    f_a = np.concatenate([f_lin, rng.uniform(-1, 1, 3) if align else np.zeros(3)])
    f_m, F_env = rng.uniform(-5, 5, 6), rng.uniform(-10, 10, 6)
    xdot = c.J6 @ qd
    v_lin = rng.uniform(-0.02, 0.02, 3) if comply else 0.02 * n
    xdot_f = np.concatenate([v_lin, rng.uniform(-0.2, 0.2, 3) if align else np.zeros(3)])
    gains = Gains(kvq=0.0, kvf=40.0)
    tau = unified_torque(c.J6, c.Lambda6, c.A, c.B6, c.C6, c.g, qd, xdot, f_m, gains, tm, f_a=f_a, xdot_f=xdot_f)
    qdd = pin.aba(ROBOT.model, ROBOT.model.createData(), q, qd, tau + c.J6.T @ F_env)
    eps = 1e-6
    Jdot_qd = (MQ.kinematics(q + eps * qd)[2] - MQ.kinematics(q - eps * qd)[2]) / (2 * eps) @ qd
    xdd = c.J6 @ qdd + Jdot_qd
    f_s = -gains.kvf * (xdot - xdot_f)
    expected = tm.omega @ f_m + tm.omega_tilde @ f_s + np.linalg.solve(c.Lambda6, tm.omega_tilde @ f_a + F_env)
    np.testing.assert_allclose(xdd, expected, rtol=1e-5, atol=1e-5)


P_TOOL = np.array([0.6, -0.15, 0.46])


def step_n(fc: ForceControl, f_n: float, cycles: int, dt: float = 0.001, p: np.ndarray = P_TOOL):
    cmd = None
    for _ in range(cycles):
        cmd = fc.step(np.array([0.0, 0.0, -f_n]), p, dt)
    return cmd


ALIGN_GAINS = ForceGains(kpf=3.0, kif=20.0, integral_limit_N=10.0, loss_s=0.05, kpm=3.0, kim=20.0,
                         integral_limit_Nm=0.5, kam=0.5, max_align_speed_rad_s=0.5)
DOWN_ALIGNED = ForceSpec(np.array([0.0, 0.0, -20.0]), ramp_s=0.5, align=True)


def test_an_aligning_task_turns_against_the_moment_across_the_force_once_in_contact():
    fc = ForceControl(DOWN_ALIGNED, ALIGN_GAINS)
    m = np.array([0.4, -0.1, 0.3])  # about x and y: across the force; about z: along it (not controlled)
    cmd = fc.step(np.zeros(3), P_TOOL, 0.001, m)
    assert cmd.phase == ForcePhase.APPROACH and not cmd.f_a[3:].any() and not cmd.xdot_f_des[3:].any()
    np.testing.assert_allclose(fc.tm.omega[3:, 3:], np.eye(3))  # nothing to align with in the air
    cmd = fc.step(np.array([0.0, 0.0, -5.0]), P_TOOL, 0.001, m)  # contact
    assert cmd.phase == ForcePhase.RAMP
    np.testing.assert_allclose(fc.tm.omega_tilde[3:, 3:], np.diag([1.0, 1.0, 0.0]))
    np.testing.assert_allclose(cmd.f_a[3:], [-1.2, 0.3, 0.0])  # -kpm m_t, no integral while ramping
    np.testing.assert_allclose(cmd.xdot_f_des[3:], [-0.2, 0.05, 0.0])  # -kam m_t
    cmd = fc.step(np.array([0.0, 0.0, -5.0]), P_TOOL, 0.001, np.array([4.0, 0.0, 0.0]))
    np.testing.assert_allclose(cmd.xdot_f_des[3:], [-0.5, 0.0, 0.0])  # at most max_align_speed_rad_s
    for _ in range(600):
        cmd = fc.step(np.array([0.0, 0.0, -20.0]), P_TOOL, 0.001, np.array([0.01, 0.0, 0.0]))
    assert cmd.phase == ForcePhase.REGULATE and fc.integral_m[0] > 0.0
    assert cmd.f_a[3] == pytest.approx(-3.0 * 0.01 - 20.0 * fc.integral_m[0])
    for _ in range(5000):  # a moment that stays: the integral term is clamped
        cmd = fc.step(np.array([0.0, 0.0, -20.0]), P_TOOL, 0.001, np.array([1.0, 0.0, 0.0]))
    assert cmd.f_a[3] == pytest.approx(-3.0 - 0.5)
    fc.retarget(DOWN_20N)  # the same force, no longer aligning: the orientation back under motion control
    assert fc.phase == ForcePhase.REGULATE and not fc.integral_m.any()
    np.testing.assert_allclose(fc.tm.omega[3:, 3:], np.eye(3))
    with pytest.raises(ValueError, match="needs the applied moment"):
        ForceControl(DOWN_ALIGNED, ALIGN_GAINS).step(np.zeros(3), P_TOOL, 0.001)


COMPLY_GAINS = ForceGains(kpf=3.0, kif=20.0, integral_limit_N=10.0, loss_s=0.05, kac=0.005, max_comply_speed_m_s=0.02)
DOWN_COMPLYING = ForceSpec(np.array([0.0, 0.0, -10.0]), ramp_s=0.5, comply=True)


def test_a_complying_task_frees_the_translations_across_the_force_after_its_first_contact():
    """Sigma_f = 0 (the paper's free motions with zero controlled force): once touched, the
    force across n is servoed to zero and the tool moves away from it (-kac f_t, at most
    max_comply_speed); after losing the contact (a peg dropping into its hole) it stays free
    across n while the guarded approach goes on along n."""
    fc = ForceControl(DOWN_COMPLYING, COMPLY_GAINS)
    side = np.array([1.0, 0.0, 0.0])  # the tool pushes +x on the chamfer (the chamfer pushes it -x)
    cmd = fc.step(side, P_TOOL, 0.001)
    assert cmd.phase == ForcePhase.APPROACH and not cmd.f_a.any()
    np.testing.assert_allclose(fc.tm.omega[:3, :3], np.diag([1.0, 1.0, 0.0]))  # not touched yet: held across
    cmd = fc.step(np.array([1.0, 0.0, -3.0]), P_TOOL, 0.001)
    assert cmd.phase == ForcePhase.RAMP and fc.engaged
    np.testing.assert_allclose(fc.tm.omega[:3, :3], np.zeros((3, 3)))
    np.testing.assert_allclose(fc.tm.omega_tilde[:3, :3], np.eye(3))
    np.testing.assert_allclose(cmd.f_a[:2], [-3.0, 0.0])  # -kpf f_t
    np.testing.assert_allclose(cmd.xdot_f_des[:3], [-0.005, 0.0, 0.0])  # -kac f_t, nothing along n in contact
    cmd = fc.step(np.array([8.0, 0.0, -3.0]), P_TOOL, 0.001)
    np.testing.assert_allclose(cmd.xdot_f_des[:3], [-0.02, 0.0, 0.0])  # at most max_comply_speed_m_s
    for _ in range(60):  # the force gone for longer than loss_s: back to the approach, still free across
        cmd = fc.step(np.zeros(3), P_TOOL, 0.001)
    assert cmd.phase == ForcePhase.APPROACH and fc.contacts_lost == 1
    np.testing.assert_allclose(fc.tm.omega[:3, :3], np.zeros((3, 3)))
    cmd = fc.step(np.array([0.4, 0.0, 0.0]), P_TOOL, 0.001)  # a wall of the bore
    np.testing.assert_allclose(cmd.xdot_f_des[:3], [-0.002, 0.0, -0.02])
    np.testing.assert_allclose(cmd.f_a[:3], [-1.2, 0.0, 0.0])


def test_a_force_that_vanishes_gets_the_guarded_move_at_once():
    """In contact, a normal force under half of contact_N: the approach's guarded move from that
    very cycle (the force law would push into nothing for loss_s - at a hole, 163 N at its
    bottom); the force law resumes if the force returns before the contact counts as lost."""
    fc = ForceControl(DOWN_20N, GAINS)
    step_n(fc, 20.0, 700)
    assert fc.phase == ForcePhase.REGULATE
    cmd = step_n(fc, 0.5, 10)
    assert cmd.phase == ForcePhase.REGULATE and fc.contacts_lost == 0
    np.testing.assert_allclose(cmd.f_a, np.zeros(6))
    np.testing.assert_allclose(cmd.xdot_f_des, [0, 0, -0.02, 0, 0, 0])
    cmd = step_n(fc, 19.0, 1)
    assert cmd.phase == ForcePhase.REGULATE and -cmd.f_a[2] > 20.0 and not cmd.xdot_f_des.any()


def test_approach_is_a_guarded_move_until_contact():
    fc = ForceControl(DOWN_20N, GAINS)
    cmd = step_n(fc, 0.0, 100)
    assert cmd.phase == ForcePhase.APPROACH
    np.testing.assert_allclose(cmd.f_a, np.zeros(6))  # no force command in the air
    np.testing.assert_allclose(cmd.xdot_f_des, [0, 0, -0.02, 0, 0, 0])  # towards the surface at approach speed
    cmd = step_n(fc, 1.9, 5)
    assert cmd.phase == ForcePhase.APPROACH  # below contact_N
    cmd = fc.step(np.array([0.0, 0.0, -2.5]), P_TOOL, 0.001)
    assert cmd.phase == ForcePhase.RAMP and fc.contacts_made == 1 and fc.f_contact == pytest.approx(2.5)
    np.testing.assert_allclose(cmd.xdot_f_des, np.zeros(6))


def test_ramp_then_regulate_with_proportional_and_integral_feedback():
    fc = ForceControl(DOWN_20N, GAINS)
    fc.step(np.array([0.0, 0.0, -2.0]), P_TOOL, 0.001)  # contact at 2 N
    cmd = step_n(fc, 2.0, 250)  # half-way through the 0.5 s ramp, the force not following
    assert cmd.phase == ForcePhase.RAMP
    f_ref = 2.0 + 0.5 * 18.0  # smoothstep(0.5) = 0.5
    assert -cmd.f_ref_W[2] == pytest.approx(f_ref, abs=0.05)
    assert -cmd.f_a[2] == pytest.approx(f_ref + 3.0 * (f_ref - 2.0), abs=0.2)  # no integral during a ramp
    assert fc.integral == 0.0
    cmd = step_n(fc, 19.0, 300)
    assert cmd.phase == ForcePhase.REGULATE and -cmd.f_ref_W[2] == pytest.approx(20.0)
    # 1 N short: proportional 3 N plus kif times the integral of 1 N over the regulated cycles
    # (the cycle that entered REGULATE integrates too; t_phase starts from 0 after it)
    t_reg = fc.t_phase + 0.001
    assert -cmd.f_a[2] == pytest.approx(20.0 + 3.0 + 20.0 * 1.0 * t_reg, rel=1e-9)
    cmd = step_n(fc, 10.0, 2000)  # a large error for long: the integral term is clamped
    assert -cmd.f_a[2] == pytest.approx(20.0 + 3.0 * 10.0 + GAINS.integral_limit_N)


def test_an_approach_that_finds_no_surface_says_so():
    fc = ForceControl(DOWN_20N, GAINS)  # approach_limit_m 0.05
    step_n(fc, 0.0, 10, p=P_TOOL)
    step_n(fc, 0.0, 10, p=P_TOOL - [0.0, 0.0, 0.049])
    assert not fc.no_contact
    step_n(fc, 0.0, 1, p=P_TOOL - [0.0, 0.0, 0.051])
    assert fc.no_contact and fc.phase == ForcePhase.APPROACH


def test_contact_lost_returns_to_the_approach_and_is_counted():
    fc = ForceControl(DOWN_20N, GAINS)
    step_n(fc, 20.0, 700)
    assert fc.phase == ForcePhase.REGULATE
    step_n(fc, 0.5, 49)  # below half of contact_N, not yet long enough
    assert fc.phase == ForcePhase.REGULATE
    cmd = step_n(fc, 0.5, 2)
    assert cmd.phase == ForcePhase.APPROACH and fc.contacts_lost == 1 and fc.integral == 0.0


def test_retarget_keeps_the_contact_and_ramps_only_to_a_new_force():
    fc = ForceControl(DOWN_20N, GAINS)
    step_n(fc, 20.0, 700)
    integral = fc.integral
    fc.retarget(ForceSpec(np.array([0.0, 0.0, -20.0])))  # the same force: a slide after the press
    assert fc.phase == ForcePhase.REGULATE and fc.integral == integral
    fc.retarget(ForceSpec(np.array([0.0, 0.0, -3.0]), ramp_s=0.3))
    assert fc.phase == ForcePhase.RAMP and fc.f_contact == pytest.approx(20.0)
    cmd = step_n(fc, 3.0, 400)
    assert cmd.phase == ForcePhase.REGULATE and -cmd.f_ref_W[2] == pytest.approx(3.0)


LIMITS = Limits(1.5, 3.0, 15.0, 100.0, 0.1, 0.95, 0.15, np.array([0.0, 0.0, 0.67]), ROBOT.q_min_rad, ROBOT.q_max_rad,
                force_sensing=True)
P0, R0 = np.array([0.6, -0.15, 0.46]), exp_so3(np.array([np.pi, 0.0, 0.0]))


def force(**kw) -> TaskSpec:
    return TaskSpec(kind="force", force_N=kw.pop("force_N", (0.0, 0.0, -20.0)), **kw)


@pytest.mark.parametrize("spec, limits, message", [
    (force(duration_s=1.0), Limits(**{**LIMITS.__dict__, "force_sensing": False}), "needs the wrist F/T sensor"),
    (force(force_N=(0.0, 0.0, -150.0), duration_s=1.0), LIMITS, "allowed above 0 and up to 100.0 N"),
    (force(approach_speed_m_s=0.5, duration_s=1.0), LIMITS, "approach_speed_m_s 0.5"),
    (force(contact_N=25.0, duration_s=1.0), LIMITS, "below the force"),
    (force(), LIMITS, "needs duration_s > 0"),
    (force(duration_s=1.0, space="position", align=True), LIMITS, "does not control the orientation"),
    (force(duration_s=1.0, controller="joint_pd"), LIMITS, "an operational space task"),
    (force(duration_s=1.0, moment_Nm=(0.2, 0.0, 0.0)), LIMITS, "moment_Nm needs align = true"),
    (force(duration_s=1.0, align=True, moment_Nm=(0.2, 0.0, 0.1)), LIMITS, "0.100 N m about the force direction"),
    (force(duration_s=1.0, align=True, moment_Nm=(8.0, 0.0, 0.0)), LIMITS, "allowed up to 5.0 N m"),
    (force(duration_s=1.0, free_axis=(0.0, 1.0, 1.0)), LIMITS, "free_axis is 45.0 deg from the force direction"),
    (force(duration_s=1.0, free_axis=(1.0, 0.0, 0.0), comply=True), LIMITS, "comply .* or free_axis .*, not both"),
    (force(duration_s=1.0, free_axis=(0.0, 0.0, 0.0)), LIMITS, "free_axis: must be a non-zero vector"),
    (force(duration_s=1.0, rotate_deg=(0.0, 0.0, 10.0)), LIMITS, "keeps its orientation"),
    (TaskSpec(kind="force", duration_s=1.0), LIMITS, "needs force_N"),
    (force(duration_s=1.0, approach_limit_m=0.5), LIMITS, "approach_limit_m 0.5"),
    (force(duration_s=1.0, approach_limit_m=0.2), Limits(**{**LIMITS.__dict__, "min_z": 0.3}),
     "the farthest the approach may go, .* below the floor limit 0.3 m"),
    (TaskSpec(kind="hold", duration_s=1.0, align=True), LIMITS, "align, comply, free_axis, moment_Nm and frame_rpy_deg are for force"),
    (TaskSpec(kind="goto", duration_s=1.0, comply=True), LIMITS, "align, comply, free_axis, moment_Nm and frame_rpy_deg are for force"),
])
def test_force_tasks_are_validated(spec, limits, message):
    with pytest.raises(TaskRejected, match=message):
        plan(spec, 0, P0, R0, Q_DOWN, limits)


def test_a_moving_force_task_follows_a_press_and_moves_only_across_the_force():
    press = force(duration_s=1.0)
    slide = force(offset_m=(0.1, 0.0, 0.0), speed_m_s=0.05)
    with pytest.raises(TaskRejected, match="must follow a force task along the same direction"):
        plan_all((slide,), P0, R0, Q_DOWN, LIMITS)
    with pytest.raises(TaskRejected, match="must follow a force task along the same direction"):
        plan_all((force(force_N=(20.0, 0.0, 0.0), duration_s=1.0), slide), P0, R0, Q_DOWN, LIMITS)
    with pytest.raises(TaskRejected, match="mm along the force direction"):
        plan_all((press, force(offset_m=(0.1, 0.0, -0.01), speed_m_s=0.05)), P0, R0, Q_DOWN, LIMITS)
    with pytest.raises(TaskRejected, match="does not move"):
        plan_all((press, force(offset_m=(0.1, 0.0, 0.0), speed_m_s=0.05, comply=True)), P0, R0, Q_DOWN, LIMITS)
    with pytest.raises(TaskRejected, match="cannot follow a complying one"):
        plan_all((force(duration_s=1.0, comply=True), slide), P0, R0, Q_DOWN, LIMITS)
    segs = plan_all((press, slide), P0, R0, Q_DOWN, LIMITS)
    assert segs[0].duration == 1.0 and segs[0].force is not None
    np.testing.assert_allclose(segs[1].p1, P0 + [0.1, 0.0, 0.0])
    mid = segs[1].reference(segs[1].duration / 2)
    assert mid.p_m[2] == pytest.approx(P0[2]) and mid.v_m_s[0] == pytest.approx(0.05)
    np.testing.assert_allclose(mid.R, R0)


def test_after_a_safe_hold_the_force_ramps_again_from_what_is_measured():
    """The servo's safe hold (stale coefficients, real time) holds the joints and lets the force
    drift; on resume the reference ramps from the force then measured, not a step back to f_d."""
    fc = ForceControl(DOWN_20N, GAINS)
    step_n(fc, 20.0, 700)
    assert fc.phase == ForcePhase.REGULATE
    fc.ramp_from_measured()
    cmd = step_n(fc, 6.0, 1)
    assert cmd.phase == ForcePhase.RAMP and fc.f_contact == pytest.approx(6.0)
    assert -cmd.f_ref_W[2] == pytest.approx(6.0, abs=0.01)
    cmd = step_n(fc, 20.0, 600)
    assert cmd.phase == ForcePhase.REGULATE and -cmd.f_ref_W[2] == pytest.approx(20.0)
    approaching = ForceControl(DOWN_20N, GAINS)
    approaching.ramp_from_measured()  # nothing to ramp from before contact
    assert step_n(approaching, 0.0, 1).phase == ForcePhase.APPROACH


def test_a_force_tasks_rules_name_what_went_wrong():
    """The servo's rules for a force task (pure; the scenarios trip them through the emulator)."""
    from bus import codec
    from tests.oracles.servo.force import alignment_fault, compliance_fault, sensor_fault
    w = np.zeros(6)
    assert sensor_fault(20, 1e-3, 0.02, w, 0) is None  # silent exactly as long as allowed: the sample held
    assert sensor_fault(21, 1e-3, 0.02, w, 0) == ("force task: no F/T sample for 21 cycles "
                                                 "(more than servo.ft_silence_fault_s = 0.02 s)")
    assert sensor_fault(0, 1e-3, 0.02, np.full(6, np.nan), 0).startswith("force task: no F/T sample")
    assert sensor_fault(0, 1e-3, 0.02, w, codec.FT_STATUS_SATURATED) == \
        f"force task: the F/T sensor reports status 0x{codec.FT_STATUS_SATURATED:04X} (saturated or faulty)"
    n = np.array([0.0, 0.0, -1.0])
    ref = np.array([0.4, 0.1, 0.2])
    along = ref + np.array([0.0, 0.0, -0.05])  # along the force: the force's to decide, never a fault
    assert compliance_fault("insert", along, ref, n, 0.001) is None
    across = ref + np.array([0.0012, 0.0, -0.05])
    assert compliance_fault("insert", across, ref, n, 0.001) == (
        "force task insert: complying moved the tool 1.2 mm across the force from its reference "
        "(more than servo.max_comply_m = 1.0 mm)")
    R_ref = exp_so3(np.array([0.1, 0.2, 0.3]))
    assert alignment_fault("press", exp_so3(np.radians([0.0, 1.9, 0.0])) @ R_ref, R_ref, 2.0) is None
    assert alignment_fault("press", exp_so3(np.radians([0.0, 3.0, 0.0])) @ R_ref, R_ref, 2.0) == (
        "force task press: aligning turned the tool 3.0 deg from its reference orientation "
        "(more than servo.max_align_angle_deg = 2.0)")
