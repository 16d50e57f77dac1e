"""The parameter-level quantities and the servo laws against independent computations.

References used here share no code path with controller/: B~/C~ are checked against RNEA and a
finite-difference Jdot; Lambda against eq. 5; the decoupling property of eq. 9 / 32 (the end
effector behaves as a unit mass driven by F*) against pinocchio's forward dynamics (ABA).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from bus import messages
from bus.errors import DecodeError
import opspace_core as core
from controller.params.quantities import ModelQuantities, SingularityPolicy, from_message, qd_products, to_message
from tests.oracles.servo.law import (
    Gains, Reference, TaskMatrices, exp_so3, joint_computed_torque, log_so3, motion_command, orientation_error,
    unified_torque,
)
from robots.description import load_robot
from tests.oracles.quantities import PythonQuantities

ROBOT = load_robot()
MQ = ModelQuantities(ROBOT)
REGULAR = [np.array([0.2, 0.8, -2.4, 0.3, 0.6, 0.1]), ROBOT.configuration("qn") + np.array([0.1, 0.1, 0.2, 0.3, 0.2, 0.1]),
           np.array([-0.5, 1.2, -2.0, -0.4, -0.9, 0.5])]


def jacobian(q: np.ndarray) -> np.ndarray:
    return MQ.kinematics(q)[2]


def h_finite_difference(q: np.ndarray, qd: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Jdot qd by central differences of the world-aligned Jacobian along qd."""
    return (jacobian(q + eps * qd) - jacobian(q - eps * qd)) / (2 * eps) @ qd


def b_rnea(q, qd):
    z = np.zeros(6)
    return pin.rnea(ROBOT.model, ROBOT.model.createData(), q, qd, z) - pin.rnea(ROBOT.model, ROBOT.model.createData(), q, z, z)


@pytest.mark.parametrize("q", REGULAR)
def test_lambda_is_eq5(q):
    c = MQ.evaluate(q)
    J_inv = np.linalg.inv(c.J6)
    np.testing.assert_allclose(c.Lambda6, J_inv.T @ c.A @ J_inv, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(c.J6.T @ c.Lambda6 @ c.J6, c.A, rtol=1e-8, atol=1e-8)  # eq. 5
    np.testing.assert_allclose(c.P6, np.eye(6), atol=1e-12)
    assert c.singular_dims6 == 0


@pytest.mark.parametrize("q", REGULAR)
def test_btilde_ctilde_against_rnea_and_finite_difference_jdot(q):
    c = MQ.evaluate(q)
    rng = np.random.default_rng(3)
    for _ in range(4):
        qd = rng.uniform(-1.5, 1.5, 6)
        b = b_rnea(q, qd)
        h = h_finite_difference(q, qd)
        qq, q2 = qd_products(qd)
        np.testing.assert_allclose(c.B6 @ qq + c.C6 @ q2, b - c.J6.T @ c.Lambda6 @ h, rtol=1e-6, atol=1e-6)  # eq. 10-12
        np.testing.assert_allclose(c.B3 @ qq + c.C3 @ q2, b - c.J6[:3].T @ c.Lambda3 @ h[:3], rtol=1e-6, atol=1e-6)  # eq. 26
        np.testing.assert_allclose(c.Bj @ qq + c.Cj @ q2, b, rtol=1e-9, atol=1e-9)


def test_qd_products_order_of_eq13():
    qq, q2 = qd_products(np.array([2.0, 3.0, 5.0]))
    assert qq.tolist() == [6.0, 10.0, 15.0] and q2.tolist() == [4.0, 9.0, 25.0]


def end_effector_acceleration(q, qd, tau) -> np.ndarray:
    qdd = pin.aba(ROBOT.model, ROBOT.model.createData(), q, qd, tau)
    return jacobian(q) @ qdd + h_finite_difference(q, qd)


@pytest.mark.parametrize("q", REGULAR)
def test_eq9_decouples_the_end_effector_into_a_unit_mass(q):
    """With Gamma from eq. 9 / 20 (Omega = I), forward dynamics gives xdd = F* exactly."""
    c = MQ.evaluate(q)
    rng = np.random.default_rng(5)
    qd = rng.uniform(-1, 1, 6)
    f_star = rng.uniform(-5, 5, 6)
    gains = Gains(kvq=0.0)
    tau = unified_torque(c.J6, c.Lambda6, c.A, c.B6, c.C6, c.g, qd, c.J6 @ qd, f_star, gains, TaskMatrices.motion(6))
    np.testing.assert_allclose(end_effector_acceleration(q, qd, tau), f_star, rtol=1e-5, atol=1e-5)
    # the null-space damping of eq. 31 changes nothing for a square, regular J
    tau_kvq = unified_torque(c.J6, c.Lambda6, c.A, c.B6, c.C6, c.g, qd, c.J6 @ qd, f_star, Gains(kvq=25.0),
                             TaskMatrices.motion(6))
    np.testing.assert_allclose(tau_kvq, tau, atol=1e-8)


@pytest.mark.parametrize("q", REGULAR)
def test_redundant_position_task_is_dynamically_consistent(q):
    """3-D task on 6 joints (eq. 22-26, 32): xdd = F* whatever kvq and the posture torque."""
    c = MQ.evaluate(q)
    rng = np.random.default_rng(9)
    qd = rng.uniform(-1, 1, 6)
    f_star = rng.uniform(-5, 5, 3)
    J3 = c.J6[:3]
    posture = rng.uniform(-3, 3, 6)
    for gains, post in ((Gains(kvq=0.0), None), (Gains(kvq=30.0), None), (Gains(kvq=30.0), posture)):
        tau = unified_torque(J3, c.Lambda3, c.A, c.B3, c.C3, c.g, qd, J3 @ qd, f_star, gains, TaskMatrices.motion(3),
                             posture=post, A_inv=c.A_inv)
        np.testing.assert_allclose(end_effector_acceleration(q, qd, tau)[:3], f_star, rtol=1e-5, atol=1e-5)
    # and the extra damping is exactly -kvq A (I - Jbar J) qd (eq. 31): dissipative, null space only
    t0 = unified_torque(J3, c.Lambda3, c.A, c.B3, c.C3, c.g, qd, J3 @ qd, f_star, Gains(kvq=0.0), TaskMatrices.motion(3))
    t1 = unified_torque(J3, c.Lambda3, c.A, c.B3, c.C3, c.g, qd, J3 @ qd, f_star, Gains(kvq=30.0), TaskMatrices.motion(3))
    Jbar = c.A_inv @ J3.T @ c.Lambda3
    np.testing.assert_allclose(t1 - t0, -30.0 * c.A @ (np.eye(6) - Jbar @ J3) @ qd, atol=1e-8)
    assert qd @ (t1 - t0) <= 1e-12


@pytest.mark.parametrize("q", REGULAR)
def test_precomputed_motion_law_is_eq32_term_for_term(q):
    """The servo's per-coefficient-update form (K = J^T Lambda formed at the low rate) gives the
    same torque as eq. 32 evaluated in full, for the 6-D and the redundant 3-D task."""
    from tests.oracles.servo.law import MotionLaw
    c = MQ.evaluate(q)
    rng = np.random.default_rng(21)
    for J, Lam, B, C, m in ((c.J6, c.Lambda6, c.B6, c.C6, 6), (c.J6[:3], c.Lambda3, c.B3, c.C3, 3)):
        law = MotionLaw(J, Lam, c.A, B, C, c.g)
        for kvq in (0.0, 17.0):
            qd = rng.uniform(-1, 1, 6)
            f = rng.uniform(-5, 5, m)
            ref = unified_torque(J, Lam, c.A, B, C, c.g, qd, J @ qd, f, Gains(kvq=kvq), TaskMatrices.motion(m))
            np.testing.assert_allclose(law.torque(qd, J @ qd, f, kvq, qd_products(qd)), ref, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("q", REGULAR)
def test_law_terms_of_a_set_are_its_motion_laws_and_a_dynamically_consistent_inverse(q):
    """``LawTerms.of``: formed once per coefficient set (in real time after the SYNC that took it
    in): the laws are eq. 32's for each task form, and ``qd_per_xd`` = A^-1 J^T Lambda is a right
    inverse of J (J A^-1 J^T Lambda = Lambda^-1 Lambda = I away from singularities)."""
    from tests.oracles.servo.law import LawTerms
    c = MQ.evaluate(q)
    t = LawTerms.of(c)
    assert t.c is c
    qd, rng = np.linspace(-0.5, 0.4, 6), np.random.default_rng(5)
    for J, Lam, B, C, m in ((c.J6, c.Lambda6, c.B6, c.C6, 6), (c.J6[:3], c.Lambda3, c.B3, c.C3, 3)):
        np.testing.assert_allclose(J @ t.qd_per_xd[m], np.eye(m), atol=1e-9)
        f = rng.uniform(-5, 5, m)
        ref = unified_torque(J, Lam, c.A, B, C, c.g, qd, J @ qd, f, Gains(kvq=9.0), TaskMatrices.motion(m))
        np.testing.assert_allclose(t.laws[m].torque(qd, J @ qd, f, 9.0, qd_products(qd)), ref, rtol=1e-12, atol=1e-10)


def test_closed_form_largest_eigenvalue_of_a_symmetric_3x3_is_lapacks():
    rng = np.random.default_rng(7)
    cases = [np.zeros((3, 3)), 2.5 * np.eye(3), np.diag([3.0, -1.0, 3.0]), np.diag([1e-9, 2e-9, 0.0])]
    for k in range(3000):
        X = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-8, 4)
        cases.append(X @ X.T if k % 2 else X + X.T)  # positive semi-definite (a Lambda^-1 block) or indefinite
    for M in cases:
        lam = np.linalg.eigvalsh(M)
        size = max(np.abs(lam).max(), 1e-300)
        # the trigonometric solution loses half the digits where the largest root is a double one
        # (acos near 1); elsewhere it is as exact as LAPACK. A threshold's scale needs neither.
        tol = 1e-12 if lam[-1] - lam[-2] > 1e-3 * size else 1e-7
        assert abs(core.largest_eigenvalue_sym3(M) - lam[-1]) <= tol * size


@pytest.mark.parametrize("q5", [0.6, 0.01, 0.0])
def test_singularity_thresholds_scale_with_the_largest_eigenvalue_of_each_block(q5):
    """The blend's per-direction scale, written out with LAPACK's eigenvalues: the weight of each
    eigenvector in each block times that block's largest eigenvalue."""
    q = np.array([0.2, 0.8, -2.4, 0.3, q5, 0.1])
    c = MQ.evaluate(q)
    policy = SingularityPolicy()
    for L_inv, blocks, (Lam, P) in (
            (c.J6 @ c.A_inv @ c.J6.T, (slice(0, 3), slice(3, 6)), (c.Lambda6, c.P6)),
            (c.J6[:3] @ c.A_inv @ c.J6[:3].T, (slice(0, 3),), (c.Lambda3, c.P3))):
        L_inv = 0.5 * (L_inv + L_inv.T)
        s, U = np.linalg.eigh(L_inv)
        scale = np.array([sum(float(U[b, k] @ U[b, k]) * np.linalg.eigvalsh(L_inv[b, b]).max() for b in blocks)
                          for k in range(s.size)])
        u = np.clip((s - policy.s_lo * scale) / ((policy.s_hi - policy.s_lo) * scale), 0.0, 1.0)
        w = u * u * (3.0 - 2.0 * u)
        inv_s = np.where(w > 0, w / s, 0.0)
        np.testing.assert_allclose(Lam, (U * inv_s) @ U.T, rtol=1e-9, atol=1e-9 * np.abs(Lam).max())
        np.testing.assert_allclose(P, (U * w) @ U.T, atol=1e-9)
        got = core.inverse_with_singularities(L_inv, core.SingularityPolicy(policy.s_hi, policy.s_lo, policy.enabled))
        assert got[3] == int((w < 1.0 - 1e-12).sum())


def test_singular_configuration_gives_bounded_finite_torque():
    q = np.array([0.2, 0.8, -2.4, 0.3, 0.0, 0.1])  # q5 = 0: wrist singular
    c = MQ.evaluate(q)
    assert c.singular_dims6 == 1 and c.sigma_min6 < 1e-10
    assert np.all(np.isfinite(c.Lambda6)) and np.abs(c.Lambda6).max() < 1e3
    # the dropped direction is the one the arm cannot move in: Lambda6 annihilates it
    _, _, Vt = np.linalg.svd(c.J6.T)
    u_singular = Vt[-1]
    assert np.linalg.norm(c.Lambda6 @ u_singular) < 1e-6 and abs(u_singular @ c.P6 @ u_singular) < 1e-9
    rng = np.random.default_rng(1)
    for _ in range(20):
        qd = rng.uniform(-1, 1, 6)
        tau = unified_torque(c.J6, c.Lambda6, c.A, c.B6, c.C6, c.g, qd, c.J6 @ qd, rng.uniform(-20, 20, 6), Gains(),
                             TaskMatrices.motion(6))
        assert np.all(np.isfinite(tau)) and np.abs(tau - c.g).max() < 2000
    # approaching the singularity the blend is continuous
    taus = []
    for q5 in np.linspace(0.3, 0.0, 61):
        qq = q.copy()
        qq[4] = q5
        cc = MQ.evaluate(qq)
        taus.append(unified_torque(cc.J6, cc.Lambda6, cc.A, cc.B6, cc.C6, cc.g, np.zeros(6), np.zeros(6),
                                   np.array([1.0, 0, 0, 0, 0, 1.0]), Gains(), TaskMatrices.motion(6)))
    jumps = np.abs(np.diff(np.array(taus), axis=0)).max()
    assert jumps < 2.0


def test_so3_error_exp_log():
    rng = np.random.default_rng(2)
    for _ in range(50):
        w = rng.uniform(-1, 1, 3)
        w *= rng.uniform(0, 3.1) / np.linalg.norm(w)
        np.testing.assert_allclose(log_so3(exp_so3(w)), w, atol=1e-9)
        R_d = exp_so3(rng.uniform(-1, 1, 3))
        R = exp_so3(w) @ R_d
        e = orientation_error(R, R_d)
        np.testing.assert_allclose(e, w, atol=1e-9)
        assert np.linalg.norm(e) == pytest.approx(np.linalg.norm(w), abs=1e-9)
    R_pi = exp_so3(np.array([0.0, 0.0, math.pi - 1e-7]))
    assert np.linalg.norm(log_so3(R_pi)) == pytest.approx(math.pi, abs=1e-5)
    assert np.allclose(orientation_error(R_pi, R_pi), 0.0)
    # against pinocchio's own exp3/log3 (an independent implementation), tiny angles included
    for scale in (0.0, 1e-12, 1e-7, 1e-3, 0.7, 2.5, math.pi - 1e-3):
        for _ in range(20):
            w = rng.normal(size=3)
            w *= scale / np.linalg.norm(w)
            np.testing.assert_allclose(exp_so3(w), pin.exp3(w), rtol=0, atol=1e-14)
            if 0 < scale:
                np.testing.assert_allclose(log_so3(pin.exp3(w)), pin.log3(pin.exp3(w)), rtol=0, atol=1e-9)


def test_motion_command_eq33():
    ref = Reference(np.array([1.0, 0, 0]), np.zeros(3), np.array([0, 0, 2.0]), np.eye(3), np.zeros(3), np.zeros(3))
    g = Gains(kp_pos=100, kv_pos=20, kp_ori=50, kv_ori=10)
    f = motion_command(np.array([1.01, 0, 0]), exp_so3(np.array([0, 0, 0.1])), np.array([0.1, 0, 0]),
                       np.array([0, 0, 1.0]), ref, g, 6)
    np.testing.assert_allclose(f, [-100 * 0.01 - 20 * 0.1, 0, 2.0, 0, 0, -50 * 0.1 - 10 * 1.0])
    assert motion_command(np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), ref, g, 3).shape == (3,)


def test_task_matrices_select_complementary_subspaces():
    tm = TaskMatrices.from_selection(np.eye(3), np.array([1, 1, 0]), np.eye(3), np.array([1, 1, 1]))
    np.testing.assert_allclose(tm.omega + tm.omega_tilde, np.eye(6))
    np.testing.assert_allclose(np.diag(tm.omega_tilde), [0, 0, 1, 0, 0, 0])
    R = exp_so3(np.array([0.3, -0.2, 0.5]))
    tm2 = TaskMatrices.from_selection(R, np.array([1, 1, 0]), np.eye(3), np.ones(3))
    np.testing.assert_allclose(tm2.omega_tilde[:3, :3], np.outer(R[2], R[2]), atol=1e-12)  # force along z_f


def test_joint_computed_torque_gives_the_commanded_acceleration():
    q = REGULAR[0]
    c = MQ.evaluate(q)
    qd = np.array([0.3, -0.2, 0.1, 0.4, -0.5, 0.2])
    tau = joint_computed_torque(c.A, c.Bj, c.Cj, c.g, q, qd, q, qd, np.full(6, 0.7), Gains())
    qdd = pin.aba(ROBOT.model, ROBOT.model.createData(), q, qd, tau)
    np.testing.assert_allclose(qdd, 0.7, atol=1e-8)


def test_coefficients_message_round_trip_and_rejections():
    c = MQ.evaluate(REGULAR[1])
    payload = messages.COEFFICIENTS.encode(to_message(c, 7, 120, 0.12, 0.0003), 6)
    d = messages.COEFFICIENTS.decode(payload, expect_n=6)
    back = from_message(d)
    np.testing.assert_allclose(back.Lambda6, c.Lambda6)
    assert d["seq"] == 7 and d["cycle"] == 120
    bad = bytearray(payload)
    bad[-8:] = np.float64(np.nan).tobytes()
    with pytest.raises(Exception, match="NaN"):
        messages.COEFFICIENTS.decode(bytes(bad))
    with pytest.raises(Exception, match="expected 3"):
        messages.COEFFICIENTS.decode(payload, expect_n=3)
    with pytest.raises(Exception, match="bytes, expected"):
        messages.COEFFICIENTS.decode(payload[:-8])
    with pytest.raises(Exception, match="tag"):
        messages.JOINT_STATE.decode(payload)


def _servo_host(bus_cfg, lockstep: bool):
    """A compiled servo on a real bus (its cycles never start: only its inbox is used here)."""
    import opspace_core as core
    from bus.core_bus import fd_bus_config
    from bus.factory import open_bus
    from controller.config import ServoConfig
    from controller.servo.core_params import servo_params
    from controller.servo.master import drive_info
    bus = open_bus(bus_cfg)
    drives = [drive_info(j + 1, 1000.0, 0.1, 100.0, 100) for j in range(6)]
    params = servo_params(ServoConfig(), ROBOT, period_s=1e-3, lockstep=lockstep, params_every=10, coefficient_delay=8,
                          has_scenario=False, duration_s=None, drives=drives, ft_present=False, ft_every_sync=False,
                          fd=bus_cfg.fd, host_clock_timestamps=True)
    return bus, core.ServoHost(params, fd_bus_config(bus))


def test_derivatives_travel_only_when_evaluated_and_a_second_order_servo_rejects_their_absence(can_config):
    from bus.errors import ConfigError
    from controller.config import ParamsConfig, ServoConfig, params_derivatives
    from controller.servo.inbox import CoefficientFeed
    q = REGULAR[1]
    full = from_message(messages.COEFFICIENTS.decode(messages.COEFFICIENTS.encode(to_message(MQ.evaluate(q), 1, 1, 0, 0), 6)))
    np.testing.assert_allclose(full.dJ, PythonQuantities(ROBOT).jacobian_derivatives(q))
    assert full.dg is not None and full.dg.any()
    lean_payload = messages.COEFFICIENTS.encode(to_message(MQ.evaluate(q, derivatives=False), 2, 2, 0, 0), 6)
    lean = from_message(messages.COEFFICIENTS.decode(lean_payload))
    assert lean.dJ is None and lean.dg is None
    np.testing.assert_allclose(lean.Lambda6, full.Lambda6)
    # the same bytes: taken by a first-order servo, rejected (counted, named) by a second-order one
    bus, host = _servo_host(can_config, lockstep=True)
    try:
        for need, received, rejected, held in (
                (True, 0, {"CFS1.dJ: not evaluated (all zeros), but servo.estimator = 'second_order' needs dJ/dq and "
                           "dg/dq (params.derivatives)": 1}, []),
                (False, 1, {}, [2])):
            feed = CoefficientFeed(host, 6, need_derivatives=need, lockstep=True)
            feed.take(0.0, lean_payload)
            assert (feed.received, feed.rejected) == (received, rejected)
            assert host.coefficients_held()[1] == held
    finally:
        del host
        bus.shutdown()
    # resolved once, from the two tables
    first, second = ServoConfig(), ServoConfig(estimator="second_order")
    assert not params_derivatives(ParamsConfig(), first) and params_derivatives(ParamsConfig(), second)
    assert params_derivatives(ParamsConfig(derivatives="on"), first)
    with pytest.raises(ConfigError, match="params.derivatives = 'off', but servo.estimator = 'second_order'"):
        params_derivatives(ParamsConfig(derivatives="off"), second)


def test_the_real_time_inbox_keeps_only_the_latest_coefficients(can_config):
    """Real time uses the latest coefficients only: every set is checked where it arrives (a
    malformed one counted, never handed over), an older one never replaces a newer, and the
    inbox holds one set (kept by cycle for the whole run they were ~5 kB each: 1.8 GB an hour
    at 100 Hz). Lockstep keeps them by the cycle of their q until the core has passed that cycle."""
    from controller.servo.inbox import CoefficientFeed
    q = REGULAR[1]
    payloads = [messages.COEFFICIENTS.encode(to_message(MQ.evaluate(q, derivatives=False), k, k, float(k), 0), 6)
                for k in range(1, 201)]
    bus, host = _servo_host(can_config, lockstep=True)
    try:
        lockstep = CoefficientFeed(host, 6, lockstep=True)
        for b in payloads:
            lockstep.take(0.0, b)
        assert lockstep.received == 200 and host.coefficients_held()[1] == list(range(1, 201))
    finally:
        del host
        bus.shutdown()
    bus, host = _servo_host(can_config, lockstep=False)
    try:
        live = CoefficientFeed(host, 6, lockstep=False)
        bad = bytearray(payloads[98])
        bad[-8:] = np.array([np.nan]).tobytes()
        for b in [payloads[99], *payloads[:98], bytes(bad)]:  # #100 first (the newest), then the older, #99 malformed
            live.take(0.0, b)
        assert live.received == 99 and sum(live.rejected.values()) == 1  # every one checked
        latest, cycles = host.coefficients_held()
        assert latest == 100.0 and cycles == []  # the older never replaced the newest; none kept by cycle
    finally:
        del host
        bus.shutdown()


@pytest.mark.parametrize("field, corrupt, reason", [
    ("R_WE", lambda m: m * 1.01, "not a rotation matrix"),
    ("R_WE", lambda m: -m, "not a rotation matrix"),
    ("R_WE", lambda m: m[[1, 0, 2]], "not a rotation matrix"),  # orthonormal, a reflection
    ("R_WE", lambda m: m + np.diag([0.0, 2e-6, 0.0]), "not a rotation matrix"),  # just past the tolerance
    ("A", lambda m: m + np.triu(np.ones_like(m), 1), "not symmetric"),
    ("A", lambda m: m - np.triu(np.full_like(m, 1e-3), 1), "not symmetric"),  # the lower triangle the larger
    ("A", lambda m: m - 2 * np.diag(np.diag(m)), "non-positive diagonal"),
    ("A_inv", lambda m: 1.1 * m, "not the inverse of A"),
    ("Lambda6", lambda m: m + np.triu(np.full_like(m, 0.1), 1), "not symmetric"),
    ("Lambda3", lambda m: m + np.triu(np.full_like(m, 0.1), 1), "not symmetric"),
])
def test_finite_but_wrong_coefficients_are_rejected_by_field(field, corrupt, reason):
    d = messages.COEFFICIENTS.decode(messages.COEFFICIENTS.encode(to_message(MQ.evaluate(REGULAR[0]), 1, 1, 0, 0), 6))
    from_message(d)  # the genuine message passes
    d[field] = corrupt(d[field].copy())
    with pytest.raises(DecodeError, match=reason) as info:
        from_message(d)
    assert f"CFS1.{field}" in str(info.value)


def test_observer_applies_late_frames_as_the_sample_of_their_own_sync():
    """A frame past its deadline, applied in the next cycle, leaves the observer exactly where an
    on-time frame would have; dropping it instead leaves it predicting open loop."""
    from tests.oracles.servo.estimator import JointObserver

    dt, n = 1e-3, 2
    t = np.arange(200) * dt
    q = np.stack([0.3 + 0.8 * t + 2.0 * t**2, -0.1 + np.sin(5 * t)], axis=1)  # accelerating joints
    on_time, late, dropped = (JointObserver(n, dt, 40.0) for _ in range(3))
    all_in = np.ones(n, dtype=bool)
    late_mask = np.array([True, False])  # joint 1's frames miss every other deadline
    for k in range(len(t)):
        qo, vo = on_time.update(q[k], all_in)
        missing = k % 2 == 1 and k > 0
        prev_late = k % 2 == 0 and k > 1  # the frame that missed cycle k - 1 arrives now
        valid = ~late_mask if missing else all_in
        ql, vl = late.update(q[k], valid, late_q=q[k - 1] if prev_late else None,
                             late_valid=late_mask if prev_late else None)
        dropped.update(q[k], valid)
        if not missing:
            np.testing.assert_allclose(vl, vo, rtol=0, atol=1e-9)
            np.testing.assert_allclose(ql, qo, rtol=0, atol=1e-12)
    assert abs(dropped.v[0] - late.v[0]) > 1e-4  # the dropped frames are a real loss
    # a late frame is used only for a joint that was predicted: an on-time joint is left alone
    obs = JointObserver(n, dt, 40.0)
    obs.update(q[0], all_in)
    obs.update(q[1], all_in)
    obs.update(q[2], all_in, late_q=q[1] + 1.0, late_valid=all_in)
    ref = JointObserver(n, dt, 40.0)
    for k in range(3):
        ref.update(q[k], all_in)
    np.testing.assert_array_equal(obs.x, ref.x)
    np.testing.assert_array_equal(obs.v, ref.v)
    # once applied, a late frame is spent: the same frame again (read twice) changes nothing
    twice = JointObserver(n, dt, 40.0)
    twice.update(q[0], all_in)
    twice.update(q[1], ~late_mask)
    twice.correct_late(q[1], late_mask)
    x, v = twice.x.copy(), twice.v.copy()
    twice.correct_late(q[1] + 0.5, late_mask)
    np.testing.assert_array_equal(twice.x, x)
    np.testing.assert_array_equal(twice.v, v)


@pytest.mark.parametrize("every", [2, 3, 4, 6])
@pytest.mark.parametrize("how", ["on_time", "late"])
def test_observer_converges_on_a_joint_heard_only_every_few_cycles(every, how):
    """250 Hz with a 50 Hz observer (the gains at their clamps, as in the supervisor tests): a
    joint whose frames come only every ``every``-th cycle - on time, or after the deadline and
    applied the cycle after - must still converge on the joint's true motion. Its error grows
    over all the cycles it is predicted; corrected with the gains of one step, the velocity
    over-corrected by that many times and the estimate swung with a growing amplitude (seen in
    a stack on an overloaded host: a wrist at rest estimated at 1e13 rad/s). Joint 1, heard every
    cycle, is the reference: its result is the usual one-step observer's, to the bit."""
    from tests.oracles.servo.estimator import JointObserver
    dt, n = 1 / 250, 2
    t = np.arange(400) * dt
    q = np.stack([0.3 + 0.5 * t, 0.78 - 0.2 * t], axis=1)  # constant velocities
    obs, ref = JointObserver(n, dt, 50.0), JointObserver(n, dt, 50.0)
    obs.update(q[0], np.ones(n, dtype=bool))
    ref.update(q[0], np.ones(n, dtype=bool))
    worst = 0.0
    for k in range(1, len(t)):
        heard = k % every == 0
        if how == "on_time":
            obs.update(q[k], np.array([True, heard]))
        else:  # joint 2's sample of SYNC k - 1 arrives during cycle k
            late = (k - 1) % every == 0 and k > 1
            obs.update(q[k], np.array([True, False]), late_q=q[k - 1] if late else None,
                       late_valid=np.array([False, True]) if late else None)
        ref.update(q[k], np.ones(n, dtype=bool))
        assert obs.x[0] == ref.x[0] and obs.v[0] == ref.v[0]
        worst = max(worst, abs(obs.v[1] + 0.2))
    assert worst < 1.0, f"the estimate swung to {worst:.3g} rad/s off"  # it starts 0.2 rad/s off
    assert abs(obs.v[1] + 0.2) < 1e-6 and abs(obs.x[1] - q[-1, 1]) < 0.2 * every * dt


def test_observer_keeps_one_steps_gains_where_they_are_stable():
    """At 1 kHz (50 Hz bandwidth) one step's gains are stable for gaps of up to 9 cycles, and the
    cap leaves them alone there: a joint heard every 5th cycle follows the textbook one-step
    alpha-beta recursion written out here, to the bit. A gap of 12 cycles is capped."""
    from tests.oracles.servo.estimator import JointObserver
    dt, w = 1e-3, 2 * math.pi * 50.0
    alpha, beta = min(0.95, 2 * w * dt), min(0.9, (w * dt) ** 2)
    t = np.arange(300) * dt
    q = 0.4 + 0.3 * t + 0.5 * np.sin(3 * t)
    for every, capped in ((5, False), (12, True)):
        obs = JointObserver(1, dt, 50.0)
        obs.update(q[:1], np.ones(1, dtype=bool))
        x, v = q[0], 0.0
        for k in range(1, len(t)):
            heard = k % every == 0
            obs.update(q[k:k + 1], np.array([heard]))
            x, v = x + dt * v, v  # predicted
            if heard:
                e = q[k] - x
                x, v = x + alpha * e, v + (beta / dt) * e
        if capped:
            assert abs(obs.v[0] - v) > 1e-6
        else:
            assert obs.x[0] == x and obs.v[0] == v


def test_observer_starts_from_frames_that_come_after_their_deadline():
    """A pipelined servo whose drives always answer after its feedback deadline sees each
    sample only as late frames, at the next cycle: the observer starts from such a whole sample
    (and from one split between on time and late), and then tracks as if the frames had come in
    time. It used to wait for a whole sample on time: the servo never published a joint state,
    the parameter level never evaluated, and the servo waited for coefficients for ever."""
    from tests.oracles.servo.estimator import JointObserver
    dt, n = 1e-3, 3
    t = np.arange(100) * dt
    q = np.stack([0.2 + 0.0 * t, -0.4 + 0.0 * t, 0.7 + 0.0 * t], axis=1)  # at rest, as before enabling
    none, all_in = np.zeros(n, dtype=bool), np.ones(n, dtype=bool)
    late_only, ref = JointObserver(n, dt, 40.0), JointObserver(n, dt, 40.0)
    late_only.update(q[0], none)  # nothing on time: not started
    assert not late_only.initialised
    late_only.correct_late(q[0], all_in)  # the cycle after: that sample's frames, late
    assert late_only.initialised
    np.testing.assert_array_equal(late_only.x, q[0])
    ref.update(q[0], all_in)
    for k in range(1, len(t)):
        late_only.update(q[k], none)
        late_only.correct_late(q[k], all_in)
        ref.update(q[k], all_in)
    np.testing.assert_allclose(late_only.x, ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(late_only.v, ref.v, rtol=0, atol=1e-12)
    # split: joint 1 on time, joints 2 and 3 late from the SYNC before
    split = JointObserver(n, dt, 40.0)
    split.update(q[1], np.array([True, False, False]), late_q=q[0], late_valid=np.array([False, True, True]))
    assert split.initialised
    np.testing.assert_array_equal(split.x, q[1])
    # a partial late sample starts nothing
    part = JointObserver(n, dt, 40.0)
    part.update(q[0], none)
    part.correct_late(q[0], np.array([True, True, False]))
    assert not part.initialised


def test_model_acceleration_is_the_dynamics_for_driven_joints_and_zero_for_held_ones():
    """The observer's acceleration input against pinocchio's ABA at the same state (an
    independent computation: qdd = A^-1 (tau - b - g)); a joint whose drive is not enabled (its
    brake closed) gets none, whatever the model's free fall says."""
    from tests.oracles.servo.estimator import model_acceleration
    robot = load_robot()
    mq = ModelQuantities(robot)
    q = np.array([0.2, -0.7, 0.9, 0.3, 0.6, -0.4])
    qd = np.array([0.3, -0.2, 0.4, 0.5, -0.6, 0.7])
    tau = np.array([5.0, 40.0, 10.0, 0.5, 0.3, 0.1])
    friction = np.array([-0.4, 0.3, -0.5, -0.05, 0.04, -0.03])
    c = mq.evaluate(q, derivatives=False)
    expected = pin.aba(robot.model, robot.model.createData(), q, qd, tau + friction)
    everyone = np.ones(6, dtype=bool)
    np.testing.assert_allclose(model_acceleration(c, tau, qd, -friction, everyone), expected, rtol=1e-9, atol=1e-9)
    assert not model_acceleration(c, tau, qd, -friction, ~everyone).any()  # all brakes closed: held
    wrist_only = np.array([False, False, False, True, True, True])
    a = model_acceleration(c, tau, qd, -friction, wrist_only)
    assert not a[:3].any()
    np.testing.assert_allclose(a[3:], expected[3:], rtol=1e-9, atol=1e-9)


def test_pipelined_predicts_across_skipped_deadlines_but_not_across_a_stall():
    from opspace_core import predict_across  # the compiled schedule's rule (core/include/opspace/servo.hpp)
    assert predict_across(0.001, 0.001) and predict_across(0.002, 0.001)  # one skipped deadline at 1 kHz
    assert predict_across(0.010, 0.001) and not predict_across(0.0101, 0.001)
    assert predict_across(0.006, 0.004) and not predict_across(0.080, 0.004)  # the 80 ms stall at 250 Hz
    assert predict_across(0.030, 0.020) and not predict_across(0.031, 0.020)  # slow rates: 1.5 periods
