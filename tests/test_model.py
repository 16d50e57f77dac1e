"""The PUMA 560 model against an independent computation from the DH table.

``DhArm`` below is a from-scratch recursive Newton-Euler (Luh-Walker-Paul, standard DH, the
recursion roboticstoolbox's ``rne`` uses) written in numpy from ``params.json``; it shares no
code with pinocchio or the URDF generator. M(q), g(q), C(q, qd) qd, the base-frame Jacobian and
the forward kinematics of the two must agree to 1e-9.
"""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest

from robots import urdf_gen
from robots.description import PUMA560_PARAMS, PUMA560_URDF, TOOL_FRAME, WRIST_FRAME, load_robot, with_payload

GRAVITY = np.array([0.0, 0.0, -9.81])


class DhArm:
    def __init__(self, params: dict) -> None:
        self.links = params["links"]
        self.n = len(self.links)
        self.jm_g2 = np.array([l["Jm_kgm2_motor_side"] * l["G_gear_ratio_motor_per_link"] ** 2 for l in self.links])

    def transform(self, j: int, q: float) -> np.ndarray:
        dh = self.links[j]["dh_standard"]
        a, d, al = dh["a_m"], dh["d_m"], dh["alpha_rad"]
        c, s, ca, sa = np.cos(q), np.sin(q), np.cos(al), np.sin(al)
        return np.array([[c, -s * ca, s * sa, a * c], [s, c * ca, -c * sa, a * s], [0, sa, ca, d], [0, 0, 0, 1.0]])

    def fk(self, q: np.ndarray, tool_z: float = 0.0) -> np.ndarray:
        T = np.eye(4)
        for j in range(self.n):
            T = T @ self.transform(j, q[j])
        tool = np.eye(4)
        tool[2, 3] = tool_z
        return T @ tool

    def jacobian(self, q: np.ndarray, tool_z: float = 0.0) -> np.ndarray:
        """Geometric Jacobian [v; w] of the point tool_z along z6, in base axes."""
        T = np.eye(4)
        origins, axes = [], []
        for j in range(self.n):
            origins.append(T[:3, 3].copy())
            axes.append(T[:3, 2].copy())
            T = T @ self.transform(j, q[j])
        p = (T @ np.array([0, 0, tool_z, 1.0]))[:3]
        J = np.zeros((6, self.n))
        for j in range(self.n):
            J[:3, j] = np.cross(axes[j], p - origins[j])
            J[3:, j] = axes[j]
        return J

    def rne(self, q, qd, qdd, gravity=GRAVITY) -> np.ndarray:
        n = self.n
        z0 = np.array([0.0, 0.0, 1.0])
        w = np.zeros(3)
        wd = np.zeros(3)
        vd = -gravity.copy()
        Rs, ps, Fs, Ns = [], [], [], []
        for j in range(n):
            link, dh = self.links[j], self.links[j]["dh_standard"]
            R = self.transform(j, q[j])[:3, :3]
            Rt = R.T
            al, a, d = dh["alpha_rad"], dh["a_m"], dh["d_m"]
            pstar = np.array([a, d * np.sin(al), d * np.cos(al)])
            wd = Rt @ (wd + z0 * qdd[j] + np.cross(w, z0 * qd[j]))
            w = Rt @ (w + z0 * qd[j])
            vd = np.cross(wd, pstar) + np.cross(w, np.cross(w, pstar)) + Rt @ vd
            r = np.array(link["com_m_in_link_frame"])
            vdc = np.cross(wd, r) + np.cross(w, np.cross(w, r)) + vd
            I = np.array(link["inertia_about_com_kgm2_link_frame_axes"])
            m = link["mass_kg"]
            Fs.append(m * vdc)
            Ns.append(I @ wd + np.cross(w, I @ w))
            Rs.append(R)
            ps.append(pstar)
        tau = np.zeros(n)
        f = np.zeros(3)
        nn = np.zeros(3)
        for j in reversed(range(n)):
            r = np.array(self.links[j]["com_m_in_link_frame"])
            if j + 1 < n:
                R1 = Rs[j + 1]
                nn = R1 @ (nn + np.cross(R1.T @ ps[j], f)) + np.cross(ps[j] + r, Fs[j]) + Ns[j]
                f = R1 @ f + Fs[j]
            else:
                nn = np.cross(ps[j] + r, Fs[j]) + Ns[j]
                f = Fs[j].copy()
            tau[j] = nn @ (Rs[j].T @ z0) + self.jm_g2[j] * qdd[j]
        return tau

    def mass_matrix(self, q) -> np.ndarray:
        n = self.n
        return np.column_stack([self.rne(q, np.zeros(n), np.eye(n)[i], np.zeros(3)) for i in range(n)])


@pytest.fixture(scope="module")
def arm() -> DhArm:
    return DhArm(json.loads(PUMA560_PARAMS.read_text()))


@pytest.fixture(scope="module")
def robot():
    return load_robot()


def configurations(robot):
    rng = np.random.default_rng(560)
    qs = [robot.configuration(k) for k in ("qz", "qr", "qs", "qn")]
    qs += [rng.uniform(robot.q_min_rad, robot.q_max_rad) for _ in range(6)]
    return qs


def test_shipped_urdf_is_the_generated_one():
    assert PUMA560_URDF.read_text() == urdf_gen.build_urdf(json.loads(PUMA560_PARAMS.read_text()))


def test_drive_table_link_side_values(robot):
    d = robot.drives
    np.testing.assert_allclose(d.torque_limit_Nm, [56, 97, 52, 10, 10, 10])
    np.testing.assert_allclose(robot.model.armature, d.rotor_inertia_motor_kgm2 * d.gear_ratio**2)
    np.testing.assert_allclose(d.armature_kgm2[0], 0.784029968642, rtol=1e-12)
    np.testing.assert_allclose(d.viscous_link_Nms[1], 9.496868641825001, rtol=1e-12)
    np.testing.assert_allclose(d.coulomb_pos_link_Nm[0], 24.7313845, rtol=1e-12)
    np.testing.assert_allclose(d.coulomb_neg_link_Nm[0], -27.2358285, rtol=1e-12)
    np.testing.assert_allclose(d.encoder_cpr, [1000, 800, 1000, 1000, 1000, 500])
    np.testing.assert_allclose(np.rad2deg(robot.q_max_rad), [160, 225, 45, 170, 100, 266])


def test_forward_kinematics_and_jacobian(robot, arm):
    model, data = robot.model, robot.model.createData()
    tool_z = 0.19
    for q in configurations(robot):
        pin.computeJointJacobians(model, data, q)
        pin.framesForwardKinematics(model, data, q)
        np.testing.assert_allclose(data.oMf[robot.frame_id(WRIST_FRAME)].homogeneous, arm.fk(q), atol=1e-9)
        np.testing.assert_allclose(data.oMf[robot.frame_id(TOOL_FRAME)].homogeneous, arm.fk(q, tool_z), atol=1e-9)
        J = pin.getFrameJacobian(model, data, robot.frame_id(TOOL_FRAME), pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(J, arm.jacobian(q, tool_z), atol=1e-9)


def test_q_zero_is_the_tables_pose(robot, arm):
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, np.zeros(6))
    p = data.oMf[robot.frame_id(WRIST_FRAME)].translation
    # q = 0 ("L" pose): upper arm along x0 (a2 + a3), shoulder offset d3 along z1 = -y0
    # (alpha1 = +90 deg), forearm up along z0 (d1 + d4).
    np.testing.assert_allclose(p, [0.4318 + 0.0203, -0.15005, 0.67183 + 0.4318], atol=1e-12)
    np.testing.assert_allclose(p, arm.fk(np.zeros(6))[:3, 3], atol=1e-12)


def test_dynamics_match_independent_rne(robot, arm):
    model, data = robot.model, robot.model.createData()
    rng = np.random.default_rng(7)
    for q in configurations(robot):
        qd = rng.uniform(-2, 2, 6)
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(M, arm.mass_matrix(q), atol=1e-9)
        g = pin.computeGeneralizedGravity(model, data, q)
        np.testing.assert_allclose(g, arm.rne(q, np.zeros(6), np.zeros(6)), atol=1e-9)
        c = pin.nonLinearEffects(model, data, q, qd) - g
        np.testing.assert_allclose(c, arm.rne(q, qd, np.zeros(6), np.zeros(3)), atol=1e-9)
        qdd = rng.uniform(-3, 3, 6)
        np.testing.assert_allclose(pin.rnea(model, data, q, qd, qdd), arm.rne(q, qd, qdd), atol=1e-9)


def test_mass_matrix_symmetric_positive_definite_and_aba_matches_crba(robot):
    model, data = robot.model, robot.model.createData()
    rng = np.random.default_rng(11)
    for q in configurations(robot):
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(M, M.T, atol=0)
        assert np.linalg.eigvalsh(M).min() > 0.0
        qd, tau = rng.uniform(-2, 2, 6), rng.uniform(-20, 20, 6)
        a_aba = pin.aba(model, data, q, qd, tau)
        a_crba = np.linalg.solve(M, tau - pin.nonLinearEffects(model, data, q, qd))
        np.testing.assert_allclose(a_aba, a_crba, atol=1e-9)


def test_payload_adds_gravity_load(robot):
    heavy = with_payload(robot, 2.0)
    q = robot.configuration("qn")
    g0 = pin.computeGeneralizedGravity(robot.model, robot.model.createData(), q)
    g1 = pin.computeGeneralizedGravity(heavy.model, heavy.model.createData(), q)
    assert abs(g1[1] - g0[1]) > 1.0  # a 2 kg payload loads the shoulder
    np.testing.assert_allclose(g1[0], g0[0], atol=1e-9)  # but not joint 1 (vertical axis)
