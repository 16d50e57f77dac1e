"""The compiled model and coefficient set (core/src/model.cpp) against their Python oracle
(tests/oracles/quantities.py: numpy and pinocchio's Python binding) and pinocchio itself, on
random configurations of the PUMA 560 with and without a payload.

Tolerances are relative and scaled by the conditioning of what is compared: Lambda is the inverse
of J A^-1 J^T, so two correct evaluations that differ by rounding in A^-1 differ by that times the
condition number of Lambda^-1 there (large near the wrist singularity).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import opspace_core as core
from bus import messages
from bus.errors import ConfigError
from controller.params.quantities import ModelQuantities, SingularityPolicy, to_message
from robots.core_model import core_model, model_spec
from robots.description import TOOL_FRAME, load_robot, with_mass_scale, with_payload
from tests.oracles.quantities import PythonQuantities

ROBOTS = {"puma560": load_robot(), "with_payload": with_payload(load_robot(), 2.0, (0.01, 0.02, 0.05)),
          "mass_scaled": with_mass_scale(load_robot(), 1.2)}
FIELDS = ("p_WE", "R_WE", "J6", "Lambda6", "P6", "B6", "C6", "Lambda3", "P3", "B3", "C3", "Bj", "Cj", "g", "A", "A_inv",
          "dJ", "dg")


def _configurations(robot, k: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(robot.q_min_rad, robot.q_max_rad) for _ in range(k)]


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_coefficients_equal_the_python_oracle_on_random_configurations(name):
    robot = ROBOTS[name]
    compiled, oracle = ModelQuantities(robot), PythonQuantities(robot)
    for q in _configurations(robot, 40, seed=hash(name) % 1000):
        a, b = compiled.evaluate(q, derivatives=True), oracle.evaluate(q, derivatives=True)
        L_inv = a.J6 @ a.A_inv @ a.J6.T
        cond = np.linalg.cond(L_inv) * np.linalg.cond(a.A)
        for f in FIELDS:
            x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
            scale = max(1.0, float(np.abs(y).max()))
            tol = 1e-12 * (cond if f in ("Lambda6", "P6", "B6", "C6", "Lambda3", "P3", "B3", "C3") else 1.0)
            assert np.abs(x - y).max() <= tol * scale, (name, f, float(np.abs(x - y).max()), tol * scale)
        assert a.singular_dims6 == b.singular_dims6
        # the oracle differentiates w6 numerically (error ~ eps^2 |d3 log w|), the core exactly
        grad_scale = max(1.0, float(np.abs(b.grad_log_w6).max()))
        assert np.abs(a.grad_log_w6 - b.grad_log_w6).max() <= 1e-6 * grad_scale ** 3, (name, a.grad_log_w6, b.grad_log_w6)
        assert a.sigma_min6 == pytest.approx(b.sigma_min6, rel=1e-9, abs=1e-15)


def test_coefficients_without_derivatives_leave_them_out():
    c = ModelQuantities(ROBOTS["puma560"]).evaluate(np.full(6, 0.3), derivatives=False)
    assert c.dJ is None and c.dg is None


def test_the_message_written_in_the_core_is_the_encoded_sets_to_the_byte():
    """``ModelQuantities.message`` (the set written into the message body by the core) against
    ``to_message`` + ``COEFFICIENTS.encode`` of the same set, with and without the derivatives
    (sent as zeros then); a body that does not fit its fields, or a field the core does not know,
    is refused by name."""
    robot = ROBOTS["puma560"]
    mq = ModelQuantities(robot)
    for i, q in enumerate(_configurations(robot, 10, seed=7)):
        for derivatives in (True, False):
            payload, wall_s, cpu_s = mq.message(q, i + 1, 10 * i, 0.01 * i, derivatives=derivatives)
            d = messages.COEFFICIENTS.decode(payload, expect_n=6)
            assert d["eval_time_s"] == wall_s > 0 and cpu_s >= 0
            expected = messages.COEFFICIENTS.encode(to_message(mq.evaluate(q, derivatives), i + 1, 10 * i, 0.01 * i,
                                                               wall_s), 6)
            assert payload == expected, (i, derivatives)
    fields = [f.name for f in messages.COEFFICIENTS.fields]
    with pytest.raises(ValueError, match="too short"):
        mq.core.evaluate_into(np.zeros(6), mq.frame, mq._policy, False, fields, np.zeros(10))
    with pytest.raises(ValueError, match="longer than its fields"):
        mq.core.evaluate_into(np.zeros(6), mq.frame, mq._policy, False, fields, np.zeros(10_000))
    with pytest.raises(ValueError, match="no field torque_Nm"):
        mq.core.evaluate_into(np.zeros(6), mq.frame, mq._policy, False, ["torque_Nm"], np.zeros(6))


def test_the_servo_reads_of_a_message_what_the_parameter_level_evaluated():
    """A body written by the core, read back as the servo's inbox reads it: every field to the bit,
    the derivatives there when evaluated and absent when sent as zeros; a body of the wrong size
    or a field the core does not know is refused by name."""
    robot = ROBOTS["puma560"]
    mq = ModelQuantities(robot)
    fields = [f.name for f in messages.COEFFICIENTS.fields]
    for derivatives in (True, False):
        q = _configurations(robot, 1, seed=11)[0]
        payload, _, _ = mq.message(q, 1, 1, 0.0, derivatives=derivatives)
        got = core.read_coefficient_body(messages.COEFFICIENTS.body_of(payload), 6, fields)
        expected = mq.core.evaluate(q, mq.frame, mq._policy, derivatives)
        assert got.keys() == expected.keys()
        for k, v in expected.items():
            if v is None:
                assert got[k] is None, k
            else:
                np.testing.assert_array_equal(got[k], v, err_msg=k)
    with pytest.raises(ValueError, match="too short"):
        core.read_coefficient_body(np.zeros(10), 6, fields)
    with pytest.raises(ValueError, match="1 to 8 joints"):
        core.read_coefficient_body(np.zeros(10), 9, fields)
    with pytest.raises(ValueError, match="no field torque_Nm"):
        core.read_coefficient_body(np.zeros(10), 6, ["torque_Nm"])


def test_the_unhandled_inverse_equals_the_oracles_near_the_singularity():
    robot = ROBOTS["puma560"]
    policy = SingularityPolicy(enabled=False)
    q = np.array([0.2, 0.8, -2.4, 0.3, 1e-3, 0.1])
    a = ModelQuantities(robot, TOOL_FRAME, policy).evaluate(q)
    b = PythonQuantities(robot, TOOL_FRAME, policy).evaluate(q)
    cond = np.linalg.cond(a.J6 @ a.A_inv @ a.J6.T)
    assert np.abs(a.Lambda6 - b.Lambda6).max() <= 1e-13 * cond * np.abs(b.Lambda6).max()
    np.testing.assert_array_equal(a.P6, np.eye(6))


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_dynamics_and_kinematics_equal_pinocchios(name):
    robot = ROBOTS[name]
    m = robot.model
    data = m.createData()
    cm = core_model(robot)
    tool = cm.frame(TOOL_FRAME)
    rng = np.random.default_rng(7)
    for q in _configurations(robot, 20, seed=11):
        v, tau = rng.normal(size=6), rng.normal(size=6) * 20
        qdd = pin.aba(m, data, q, v, tau)
        np.testing.assert_allclose(cm.aba(q, v, tau), qdd, rtol=0, atol=1e-12 * max(1.0, np.abs(qdd).max()))
        M = pin.crba(m, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(cm.mass_matrix(q), M, rtol=0, atol=1e-13 * np.abs(M).max())
        pin.computeJointJacobians(m, data, q)
        pin.updateFramePlacement(m, data, tool)
        p, R, J = cm.kinematics(q, tool)
        np.testing.assert_array_equal(p, data.oMf[tool].translation)
        np.testing.assert_array_equal(R, data.oMf[tool].rotation)
        np.testing.assert_array_equal(J, pin.getFrameJacobian(m, data, tool, pin.LOCAL_WORLD_ALIGNED))
        pin.forwardKinematics(m, data, q, v)
        pin.updateFramePlacement(m, data, tool)
        vel = pin.getFrameVelocity(m, data, tool, pin.LOCAL_WORLD_ALIGNED)
        pt, Rt, vt, wt = cm.frame_motion(q, v, tool)
        np.testing.assert_array_equal(pt, data.oMf[tool].translation)
        np.testing.assert_allclose(vt, vel.linear, atol=1e-15)
        np.testing.assert_allclose(wt, vel.angular, atol=1e-15)
        assert cm.potential_energy(q) == pytest.approx(pin.computePotentialEnergy(m, data, q), rel=1e-14)


def test_a_tool_wrench_enters_aba_as_pinocchios_fext():
    """The emulator's contact force at the tool point, world axes, as ABA's external force on
    the tool's joint (expressed in that joint's frame)."""
    robot = ROBOTS["puma560"]
    m = robot.model
    data = m.createData()
    cm = core_model(robot)
    tool = cm.frame(TOOL_FRAME)
    q, v, tau = robot.configuration("qn"), np.full(6, 0.1), np.zeros(6)
    f_W = np.array([3.0, -2.0, 15.0, 0.1, 0.2, -0.3])
    p, _, _, _ = cm.frame_motion(q, v, tool)
    cm.set_frame_wrench(tool, p, f_W)
    pin.forwardKinematics(m, data, q, v)
    j = m.frames[tool].parentJoint
    fext = pin.StdVec_Force()
    for _ in range(m.njoints):
        fext.append(pin.Force.Zero())
    F = pin.Force(np.concatenate([f_W[:3], np.cross(p, f_W[:3]) + f_W[3:]]))
    fext[j] = data.oMi[j].actInv(F)
    np.testing.assert_allclose(cm.aba(q, v, tau), pin.aba(m, data, q, v, tau, fext), atol=1e-12)
    cm.clear_wrench()
    np.testing.assert_allclose(cm.aba(q, v, tau), pin.aba(m, data, q, v, tau), atol=1e-12)


def test_every_frame_keeps_its_index_and_name():
    robot = ROBOTS["puma560"]
    cm = core_model(robot)
    for i, f in enumerate(robot.model.frames):
        if i:
            assert cm.frame(f.name) == robot.model.getFrameId(f.name) == i
    with pytest.raises(ValueError, match="has no frame 'nope'"):
        cm.frame("nope")


def test_a_joint_the_core_does_not_take_is_refused_naming_it():
    model = pin.Model()
    model.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    robot = ROBOTS["puma560"].__class__("ball", None, model, ROBOTS["puma560"].drives, np.zeros(3), np.zeros(3))
    with pytest.raises(ConfigError, match="joint 'ball' is a JointModelSpherical"):
        model_spec(robot)
