"""Pure parts of the emulator: drive state machine, torque path, encoder, physics, sensor, wire."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from bus import codec, ids
from bus.cia402 import EMCY_COMMUNICATION, EMCY_RPDO_TIMEOUT, State, command_of
from bus.errors import ConfigError
from bus.timing import BusTiming
from plant_emulator.config import BrakeConfig, FrictionConfig, FtSensorConfig, HardStopConfig, PlaneContact, PlantConfig
from tests.oracles.plant.drive import Drive, DriveParams
from tests.oracles.plant.dynamics import ArmDynamics, ArmState
from tests.oracles.plant.environment import ContactModel
from tests.oracles.plant.ft_sensor import FtSensor
from tests.oracles.plant.wire import Wire
from robots.description import load_robot

# canopen's own statusword masks (canopen.profiles.p402.State402.SW_MASK) as the reference
from canopen.profiles.p402 import State402


def make_drive(**kw) -> Drive:
    p = dict(node=1, gear_ratio=-62.6111, encoder_cpr=1000, rated_torque_mNm=447, max_torque_permille=2000,
             current_loop_tau_s=0.0003, rpdo_watchdog_periods=3, sync_timeout_s=0.01, quick_stop_option=6,
             quick_stop_damping_Nms=50.0, over_torque_fault=False, position_limit_inc=None, has_brake=True)
    p.update(kw)
    d = Drive(DriveParams(**p))
    d.on_nmt(ids.NmtState.OPERATIONAL)
    d.set_mode(10)
    return d


def canopen_state(sw: int) -> str:
    for name, (mask, value) in State402.SW_MASK.items():
        if sw & mask == value:
            return name
    return "UNKNOWN"


def test_enable_sequence_and_statuswords():
    d = make_drive()
    assert canopen_state(d.statusword) == "SWITCH ON DISABLED" and d.brake_engaged
    for cw, expected in ((0x06, "READY TO SWITCH ON"), (0x07, "SWITCHED ON"), (0x0F, "OPERATION ENABLED")):
        d.on_rpdo(cw, 0)
        assert canopen_state(d.statusword) != expected  # latched, not yet applied
        d.on_sync(0.0)
        assert canopen_state(d.statusword) == expected
    assert not d.brake_engaged and d.statusword & 0x0200  # remote bit in NMT operational
    d.write_controlword(0x02)  # quick stop
    assert d.state == State.QUICK_STOP_ACTIVE and canopen_state(d.statusword) == "QUICK STOP ACTIVE"
    d.write_controlword(0x0F)  # option 6: back to operation enabled (transition 16)
    assert d.state == State.OPERATION_ENABLED
    d.write_controlword(0x07)
    assert d.state == State.SWITCHED_ON  # disable operation (5)
    d.write_controlword(0x00)
    assert d.state == State.SWITCH_ON_DISABLED  # disable voltage (10)


def test_out_of_order_controlwords_are_ignored_and_counted():
    d = make_drive()
    d.write_controlword(0x0F)  # enable from switch on disabled: no such transition
    d.write_controlword(0x07)
    assert d.state == State.SWITCH_ON_DISABLED
    assert d.counters["ignored_controlwords"] == 2
    d.write_controlword(0x00)  # holding "disable voltage" is not a mistake
    assert d.counters["ignored_controlwords"] == 2
    assert command_of(0x86) == "fault_reset" and command_of(0x0B) == "quick_stop"


def test_fault_and_reset_on_rising_edge():
    d = make_drive()
    for cw in (0x06, 0x0F):
        d.write_controlword(cw)
    rec = d.fault(0x1234, 0x01, 1.0, "injected")
    assert rec.error_code == 0x1234 and canopen_state(d.statusword) == "FAULT" and d.brake_engaged
    d.write_controlword(0x00)
    assert d.state == State.FAULT
    d.write_controlword(0x80)  # rising edge of bit 7
    assert d.state == State.SWITCH_ON_DISABLED and d.error_code == 0


def test_torque_path_cst_latch_saturation_and_lag():
    d = make_drive()
    for cw in (0x06, 0x0F):
        d.on_rpdo(cw, 0)
        d.on_sync(0.0)
    d.on_rpdo(0x0F, 500)
    assert d.torque_cmd_link_Nm == 0.0  # received in period k ...
    d.on_sync(0.001)  # ... applied at SYNC k+1
    assert d.torque_cmd_link_Nm == pytest.approx(500 * 447e-6 * -62.6111)  # per mille x rated (N m) x G
    d.on_rpdo(0x0F, 30000)  # above max torque 0x6072 (2000 per mille): saturates, flagged
    d.on_sync(0.002)
    assert d.torque_cmd_link_Nm == pytest.approx(2000 * 447e-6 * -62.6111)
    assert d.statusword & 0x0800 and d.counters["saturated_commands"] == 1


def _enable(node, j: int) -> Drive:
    """Drive ``j`` of ``node`` NMT operational, in CST, enabled over SYNCs 1 and 2 (t = 2 ms)."""
    dr = node.drives[j]
    dr.on_nmt(ids.NmtState.OPERATIONAL)
    dr.set_mode(10)
    for k, cw in enumerate((0x06, 0x0F), start=1):
        dr.on_rpdo(cw, 0)
        node.advance(k * 0.001)
        node.on_sync(k * 0.001)
    return dr


def test_power_stage_current_loop_lag_in_the_node():
    """The node's power stage: torque rises as 1 - exp(-t/tau) after the SYNC that applies it."""
    import can
    from plant_emulator.config import PlantConfig
    from tests.oracles.plant.node import PlantNode
    bus = can.Bus(interface="virtual", channel="lag-test", receive_own_messages=False)
    try:
        node = PlantNode(PlantConfig(), load_robot(), bus, BusTiming(1e6), 0.001, lockstep=True)
        node.boot()
        dr = _enable(node, 5)
        dr.on_rpdo(0x0F, 400)
        node.advance(0.003)
        node.on_sync(0.003)  # applies the command
        target = 400 * dr.rated_torque_mNm * 1e-6 * dr.p.gear_ratio
        assert node.tau_motor[5] == 0.0
        node.advance(0.003 + 0.00025)
        alpha = 1 - math.exp(-0.00025 / 0.0003)
        assert node.tau_motor[5] == pytest.approx(alpha * target, rel=1e-12)
        node.advance(0.004)
        assert node.tau_motor[5] == pytest.approx(target * (1 - math.exp(-0.001 / 0.0003)), rel=1e-12)
        dr.fault(0x1000, 1, 0.004, "injected")
        node.refresh_drives()
        node.advance(0.00425)
        assert node.tau_motor[5] == 0.0  # power stage off in FAULT
    finally:
        bus.shutdown()


def test_free_steps_in_floats_follow_the_general_step():
    """The free-motion steps (Python floats) against the general numpy step on the same node and
    commands, across a timed drive fault at 20.3 ms (the free steps stop for it; the drive's power
    stage goes off and the general step takes over) and 40 ms of motion: the same state to the
    last bits (``math.tanh`` and numpy's may differ there)."""
    import can
    from plant_emulator.config import FaultSpec
    from tests.oracles.plant.node import PlantNode
    cfg = PlantConfig(faults=(FaultSpec("drive_fault", at_s=0.0203, node=5),))
    states = []
    for free in (True, False):
        bus = can.Bus(interface="virtual", channel=f"free-steps-{free}", receive_own_messages=False)
        try:
            node = PlantNode(cfg, load_robot(), bus, BusTiming(1e6), 0.001, lockstep=True)
            node.boot()
            steps_free = []
            if free:
                free_steps = node._free_steps
                node._free_steps = lambda t: steps_free.append(free_steps(t)) or steps_free[-1]
            else:
                node._free = lambda: False
            for dr in node.drives:
                dr.on_nmt(ids.NmtState.OPERATIONAL)
                dr.set_mode(10)
            for k, cw in enumerate((0x06, 0x0F), start=1):  # enabled over SYNCs 1 and 2
                for dr in node.drives:
                    dr.on_rpdo(cw, 0)
                node.advance(k * 0.001)
                node.on_sync(k * 0.001)
            for k in range(3, 43):
                for dr, permille in zip(node.drives, (300, -200, 150, 80, -60, 40)):
                    dr.on_rpdo(0x0F, permille)  # every period: the drives' RPDO watchdog
                node.advance(k * 0.001)
                node.on_sync(k * 0.001)
            states.append((node.state.q_rad.copy(), node.state.qd_rad_s.copy(), node.tau_motor.copy(),
                           [dr.state for dr in node.drives], sum(steps_free)))
        finally:
            bus.shutdown()
    (q_f, qd_f, tau_f, st_f, n_free), (q_g, qd_g, tau_g, st_g, _) = states
    assert n_free > 50  # the free path did run
    assert st_f == st_g and st_f[4] == State.FAULT
    np.testing.assert_allclose(q_f, q_g, rtol=0, atol=1e-12)
    np.testing.assert_allclose(qd_f, qd_g, rtol=0, atol=1e-10)
    np.testing.assert_allclose(tau_f, tau_g, rtol=0, atol=1e-12)
    assert np.abs(qd_f).max() > 0.01  # it moved


def test_a_backlog_of_syncs_gets_every_drive_answer_and_one_whole_ft_sample():
    """After a stall the real-time loop handles several SYNCs before ``after_sync``: every drive
    answers each of them, the sensor only the last, with one whole sample (its two frames in
    order). Samples for all three, queued together, would arbitrate 0x187 0x187 0x187 0x287 ...
    and the master would pair one sample's forces with another's."""
    import can
    from tests.oracles.plant.node import PlantNode
    bus = can.Bus(interface="virtual", channel="ft-backlog-test", receive_own_messages=False)
    master = can.Bus(interface="virtual", channel="ft-backlog-test", receive_own_messages=False)
    try:
        node = PlantNode(PlantConfig(), load_robot(), bus, BusTiming(1e6), 0.001, lockstep=True)
        node.boot()
        node.handle(can.Message(arbitration_id=ids.NMT_ID, data=bytes([0x01, 0]), is_extended_id=False), 0.0)
        node.release(float("inf"))
        while master.recv(0.0) is not None:  # boot-up and configuration traffic
            pass
        for k in (1, 2, 3):
            node.advance(k * 0.001)
            node.on_sync(k * 0.001)
        node.after_sync()
        node.release(float("inf"))
        frames = []
        while (m := master.recv(0.0)) is not None:
            frames.append(m)
        assert [m.arbitration_id for m in frames if m.arbitration_id in (0x187, 0x287)] == [0x187, 0x287]
        assert all(sum(m.arbitration_id == 0x180 + d for m in frames) == 3 for d in range(1, 7))
        assert node.pending_ft is None
    finally:
        bus.shutdown()
        master.shutdown()


def test_the_sensor_wrench_in_free_space_is_the_full_chains_zero_and_a_payload_still_weighs():
    """With nothing on the tool the emulator skips the sensor's kinematics: the shortcut must
    give what the chain gives (zero), and a payload or a contact must still go through it."""
    import can
    from tests.oracles.plant.environment import sensor_wrench_S
    from tests.oracles.plant.node import PlantNode
    robot = load_robot()
    q = robot.configuration("qn") + np.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6])
    bus = can.Bus(interface="virtual", channel="ft-free-test", receive_own_messages=False)
    try:
        node = PlantNode(PlantConfig(), robot, bus, BusTiming(1e6), 0.001, lockstep=True)
        free = node._sensor_wrench(q, np.zeros(6))
        np.testing.assert_array_equal(free, np.zeros(6))
        # the chain itself, at this q (the shortcut did not evaluate the kinematics)
        pin.forwardKinematics(node.arm.model, node.arm.data, q)
        pin.updateFramePlacement(node.arm.model, node.arm.data, node.ft_frame)
        pin.updateFramePlacement(node.arm.model, node.arm.data, node.arm.tool_frame)
        X_WS, X_WT = node.arm.data.oMf[node.ft_frame], node.arm.data.oMf[node.arm.tool_frame]
        np.testing.assert_array_equal(sensor_wrench_S(np.zeros(6), X_WS.rotation, X_WS.translation, X_WT.translation),
                                      free)
        push = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])
        np.testing.assert_allclose(np.linalg.norm(node._sensor_wrench(q, push)[:3]), 5.0, rtol=1e-12)
    finally:
        bus.shutdown()
    bus = can.Bus(interface="virtual", channel="ft-payload-test", receive_own_messages=False)
    try:
        loaded = PlantNode(PlantConfig(payload_kg=2.0), robot, bus, BusTiming(1e6), 0.001, lockstep=True)
        np.testing.assert_allclose(np.linalg.norm(loaded._sensor_wrench(q, np.zeros(6))[:3]), 2.0 * 9.81, rtol=1e-12)
    finally:
        bus.shutdown()


def test_over_torque_fault_when_configured():
    d = make_drive(over_torque_fault=True)
    for cw in (0x06, 0x0F):
        d.on_rpdo(cw, 0)
        d.on_sync(0.0)
    d.on_rpdo(0x0F, 2500)
    rec = d.on_sync(0.001)
    assert rec is not None and rec.error_code == 0x8311 and d.state == State.FAULT


def test_encoder_quantization():
    d = make_drive()
    inc_per_rad = -62.6111 * 1000 / (2 * math.pi)
    for q in (0.0, 0.1234, -1.5, 2.7):
        d.sample(q, 0.0)
        assert d.position_inc == math.floor(q * inc_per_rad)
        assert abs(d.position_inc / inc_per_rad - q) <= 1.0 / abs(inc_per_rad)


def test_rpdo_and_sync_watchdogs():
    d = make_drive()
    for cw in (0x06, 0x0F):
        d.on_rpdo(cw, 0)
        d.on_sync(0.0)
    recs = [d.on_sync(0.001 * k) for k in range(1, 4)]  # three SYNCs, no RPDO
    assert recs[:2] == [None, None] and recs[2].error_code == EMCY_RPDO_TIMEOUT and d.state == State.FAULT
    d2 = make_drive()
    for cw in (0x06, 0x0F):
        d2.on_rpdo(cw, 0)
        d2.on_sync(0.0)
    assert d2.check_watchdogs(0.0099, 0.0) is None
    rec = d2.check_watchdogs(0.0101, 0.0)
    assert rec.error_code == EMCY_COMMUNICATION and d2.brake_engaged


@pytest.fixture(scope="module")
def robot():
    return load_robot()


def test_free_swing_conserves_energy(robot):
    """Friction off, no brakes, no torque, hard stops as undamped springs (the PUMA always swings
    into them): total energy (kinetic + gravity + stop springs) stays within 0.5 % over 3 s at the
    default 0.25 ms step, and the error halves with the step (first order, no drift)."""
    q0 = np.array([0.3, 0.9, -2.2, 0.4, 0.7, 0.2])
    errs = []
    for dt in (0.0005, 0.00025):
        dyn = ArmDynamics(robot, FrictionConfig(enabled=False), BrakeConfig(joints=()), HardStopConfig(damping_Nms_rad=0.0))
        s = ArmState.at_rest(q0)
        e0 = dyn.energy_J(s.q_rad, s.qd_rad_s)
        worst, hit_stop = 0.0, False
        for i in range(int(3.0 / dt)):
            dyn.step(s, np.zeros(6), dt)
            hit_stop |= bool(np.any(s.q_rad < robot.q_min_rad) or np.any(s.q_rad > robot.q_max_rad))
            if i % 20 == 0:
                worst = max(worst, abs(dyn.energy_J(s.q_rad, s.qd_rad_s) - e0))
        assert hit_stop and np.abs(s.qd_rad_s).max() > 0.5  # it really swung, into a stop
        errs.append(worst / e0)
    assert errs[1] < 5e-3
    assert 0.4 < errs[1] / errs[0] < 0.6


def test_brakes_hold_the_arm_and_slip_above_holding_torque(robot):
    dyn = ArmDynamics(robot, FrictionConfig(), BrakeConfig(), HardStopConfig())
    s = ArmState.at_rest(robot.configuration("qn"))
    dyn.set_brakes(s, np.array([True] * 6))
    for _ in range(4000):  # 1 s, no motor torque
        dyn.step(s, np.zeros(6), 0.00025)
    assert np.abs(s.q_rad[:3] - robot.configuration("qn")[:3]).max() < 2e-3
    weak = ArmDynamics(robot, FrictionConfig(), BrakeConfig(holding_torque_Nm=(80.0, 5.0, 90.0)), HardStopConfig())
    s2 = ArmState.at_rest(robot.configuration("qn"))
    weak.set_brakes(s2, np.array([True] * 6))
    for _ in range(4000):
        weak.step(s2, np.zeros(6), 0.00025)
    assert abs(s2.q_rad[1] - robot.configuration("qn")[1]) > 0.05  # 5 N m cannot hold the shoulder


def test_external_wrench_enters_through_fext(robot):
    """A force at the tool point gives the same joint acceleration as tau = J^T f."""
    import pinocchio as pin
    dyn = ArmDynamics(robot, FrictionConfig(enabled=False), BrakeConfig(joints=()), HardStopConfig())
    q = robot.configuration("qn") + 0.1
    f = np.array([3.0, -2.0, 5.0, 0.1, 0.2, -0.1])
    dyn.set_external_wrench(q, f)
    a_fext = pin.aba(dyn.model, dyn.data, q, np.zeros(6), np.zeros(6), dyn.fext)
    pin.computeJointJacobians(dyn.model, dyn.data, q)
    pin.framesForwardKinematics(dyn.model, dyn.data, q)
    J = pin.getFrameJacobian(dyn.model, dyn.data, dyn.tool_frame, pin.LOCAL_WORLD_ALIGNED)
    a_jt = pin.aba(dyn.model, dyn.data, q, np.zeros(6), J.T @ f)
    np.testing.assert_allclose(a_fext, a_jt, atol=1e-9)
    # the wrench about the world origin, written out, is np.cross's arithmetic to the bit (the
    # lockstep traces of the contact scenarios depend on it)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = robot.configuration("qn") + rng.uniform(-1.0, 1.0, 6)
        f = rng.normal(0.0, 20.0, 6)
        dyn.set_external_wrench(q, f)
        p_W = dyn.data.oMf[dyn.tool_frame].translation
        ref = dyn.data.oMi[dyn.tool_joint].actInv(pin.Force(f[:3], np.cross(p_W, f[:3]) + f[3:]))
        np.testing.assert_array_equal(dyn.fext[dyn.tool_joint].vector, ref.vector)


def test_ft_sensor_bias_saturation_and_counter():
    s = FtSensor(FtSensorConfig(noise_N=0.0, noise_Nm=0.0), seed=1)
    counts, status, n = s.measure(np.zeros(6), 0.001)
    assert counts[0] == round(0.4 * 50) and status == 0 and n == 1  # the gauge offset shows until biased
    s.command(codec.FT_CMD_BIAS)
    counts, status, n = s.measure(np.array([10.0, 0, 0, 0, 0, 0.5]), 0.001)
    assert counts == (500, 0, 0, 0, 0, 500) and status == codec.FT_STATUS_BIASED and n == 2
    counts, status, _ = s.measure(np.array([1e4, 0, 0, 0, 0, 0]), 0.001)
    assert counts[0] == 32767 and status & codec.FT_STATUS_SATURATED
    s.sample = 0xFFFF
    assert s.measure(np.zeros(6), 0.001)[2] == 0
    assert not s.command(0x77)


def test_ft_sensor_bias_before_the_first_sample_tares_that_sample():
    """The servo tares the sensor at start-up, before the first SYNC: the first sample is the
    bias (a real transducer tares its current reading), not the zeros of an unsampled sensor."""
    s = FtSensor(FtSensorConfig(noise_N=0.0, noise_Nm=0.0), seed=1)
    assert s.command(codec.FT_CMD_BIAS)
    counts, status, _ = s.measure(np.array([0.0, 0, 5.0, 0, 0, 0]), 0.001)  # e.g. a payload's weight
    assert counts == (0,) * 6 and status == codec.FT_STATUS_BIASED
    counts, _, _ = s.measure(np.array([0.0, 0, 7.0, 0, 0, 0]), 0.001)
    assert counts == (0, 0, 100, 0, 0, 0)  # 2 N more than at the tare, at 50 counts/N


def contact_wrench_W(planes, p_W, v_W, R_WT=None, w_W=None, face_radius_m=0.0):
    """The emulator's contact model of these planes and face, evaluated once."""
    return ContactModel(planes, face_radius_m).wrench_W(p_W, v_W, R_WT, w_W)


def test_plane_contact_pushes_and_rubs():
    plane = PlaneContact(point_m=(0, 0, 0.5), normal=(0, 0, 1), stiffness_N_m=1e4, damping_Ns_m=0.0, friction=0.5)
    w = contact_wrench_W((plane,), np.array([0.1, 0, 0.499]), np.array([0.2, 0, 0]))
    assert w[2] == pytest.approx(10.0) and w[0] == pytest.approx(-5.0)
    assert not contact_wrench_W((plane,), np.array([0, 0, 0.6]), np.zeros(3)).any()


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def test_tool_face_flush_is_the_point_and_tilted_turns_back_by_k_r2_theta_over_2():
    plane = PlaneContact(point_m=(0, 0, 0.5), normal=(0, 0, 1), stiffness_N_m=2e4, damping_Ns_m=0.0, friction=0.0)
    p, zero = np.array([0.1, 0.0, 0.499]), np.zeros(3)
    flush = contact_wrench_W((plane,), p, zero, np.eye(3), zero, 0.03)
    assert flush == pytest.approx(contact_wrench_W((plane,), p, zero))  # 20 N, no moment
    theta = 0.01  # about the tool's x axis: the +y point goes down by r sin(theta)
    w = contact_wrench_W((plane,), p, zero, _rot_x(theta), zero, 0.03)
    assert w[2] == pytest.approx(20.0, rel=1e-3)
    # the environment turns the face back (about -x), with the face's rotational stiffness
    assert w[3] == pytest.approx(-2e4 * 0.03 ** 2 * math.sin(theta) * math.cos(theta) / 2, rel=1e-9)
    assert w[4] == pytest.approx(0.0, abs=1e-12) and w[5] == pytest.approx(0.0, abs=1e-12)
    # tilted past the depth, one edge carries the load: the moment is that edge's force times r
    edge = contact_wrench_W((plane,), np.array([0.1, 0.0, 0.5]), zero, _rot_x(0.1), zero, 0.03)
    assert edge[2] > 0 and edge[3] == pytest.approx(-edge[2] * 0.03 * math.cos(0.1), rel=1e-9)


def test_tool_face_damping_follows_each_point_velocity():
    plane = PlaneContact(point_m=(0, 0, 0.5), normal=(0, 0, 1), stiffness_N_m=0.0, damping_Ns_m=400.0, friction=0.0)
    # turning about x at 1 rad/s: the +y point goes up (no pull), the -y point down (pushed, -c r w / 4)
    w = contact_wrench_W((plane,), np.array([0, 0, 0.499]), np.zeros(3), np.eye(3), np.array([1.0, 0, 0]), 0.03)
    assert w[2] == pytest.approx(100.0 * 0.03) and w[3] == pytest.approx(-100.0 * 0.03 * 0.03)


HOLE = PlaneContact(point_m=(0.0, 0.0, 0.45), normal=(0, 0, 1), stiffness_N_m=2e4, damping_Ns_m=0.0, friction=0.0,
                    hole_radius_m=0.0005, hole_chamfer_m=0.002, hole_depth_m=0.02)


@pytest.mark.parametrize("where, p, expected", [
    ("the plane, away from the hole", (0.01, 0.0, 0.4495), (0.0, 0.0, 10.0)),
    ("above the chamfer's cone", (0.0015, 0.0, 0.4495), (0.0, 0.0, 0.0)),
    # 0.2 mm below the cone at rho = 1.5 mm: 0.2 / sqrt 2 deep, pushed up and towards the axis
    ("in the chamfer", (0.0015, 0.0, 0.4488), (-2.0, 0.0, 2.0)),
    ("in the chamfer, along y", (0.0, -0.0015, 0.4488), (0.0, 2.0, 2.0)),
    ("over the bore", (0.0002, 0.0, 0.44), (0.0, 0.0, 0.0)),
    ("in the wall, 0.1 mm", (0.0006, 0.0, 0.44), (-2.0, 0.0, 0.0)),
    ("at the bottom, 0.5 mm in", (0.0002, 0.0, 0.4275), (0.0, 0.0, 10.0)),
])
def test_a_chamfered_hole_guides_the_tool_point_to_its_axis(where, p, expected):
    w = contact_wrench_W((HOLE,), np.array(p), np.zeros(3))
    np.testing.assert_allclose(w[:3], expected, atol=1e-9, err_msg=where)
    np.testing.assert_allclose(w[3:], 0.0, atol=1e-12)  # at the tool point itself


def test_a_hole_is_validated():
    with pytest.raises(ConfigError, match="needs a hole"):
        PlaneContact(hole_chamfer_m=0.001)
    with pytest.raises(ConfigError, match="hole_depth_m"):
        PlaneContact(hole_radius_m=0.001, hole_depth_m=0.0)


def test_tool_face_radius_is_validated():
    with pytest.raises(ConfigError, match="tool_face_radius_m"):
        PlantConfig(tool_face_radius_m=-0.01)


def test_wire_releases_in_arbitration_order_at_modelled_times():
    timing = BusTiming(1_000_000, fd=False)
    wire = Wire(timing)
    wire.observe_foreign(0.0, 0x080, b"")  # SYNC ended at t = 0
    for node in (3, 1, 2):
        wire.submit(0.0, 0x180 + node, bytes(6))
    assert wire.release(1e-6) == []  # nothing has finished yet
    out = wire.release(1.0)
    assert [cid for cid, _, _ in out] == [0x181, 0x182, 0x183]
    ends = [t for _, _, t in out]
    durations = [timing.duration_s(0x180 + n, bytes(6)) for n in (1, 2, 3)]
    assert ends == pytest.approx(np.cumsum(durations).tolist())


def test_a_displaced_frame_still_waits_for_its_ready_time():
    """A frame queued for later is the wire's next slot while the wire is idle; a master frame
    that comes first displaces it. It must still wait for its own ready time, and a frame of a
    higher id that is ready now goes before it (displaced, it used to be taken as ready at once
    and went first)."""
    timing = BusTiming(1_000_000, fd=False)
    wire = Wire(timing)
    wire.submit(0.005, 0x186, bytes(6))
    d186, d187 = timing.duration_s(0x186, bytes(6)), timing.duration_s(0x187, bytes(8))
    assert wire.next_release_s() == pytest.approx(0.005 + d186)
    wire.observe_foreign(0.001, 0x080, b"")  # a SYNC: on the wire before our frame would start
    wire.submit(0.001, 0x187, bytes(8))
    out = wire.release(1.0)
    assert [cid for cid, _, _ in out] == [0x187, 0x186]
    assert [t for _, _, t in out] == pytest.approx([0.001 + d187, 0.005 + d186])


def test_a_frame_is_handled_at_its_arrival_on_the_loops_clock():
    """The real-time loop's time of a received frame: its receive stamp (host wall clock)
    converted to the loop's clock, never before the physics nor after now; no stamp or a bus
    with its own clock: now."""
    from opspace_core import arrival_s  # the compiled real-time loop's rule (core/include/opspace/plant_host.hpp)
    w2l = -1000.0  # loop time = wall time - 1000 s
    assert arrival_s(1010.25, now_s=10.5, physics_s=10.0, has_w2l=True, w2l=w2l) == pytest.approx(10.25)
    assert arrival_s(1010.25, now_s=10.5, physics_s=10.3, has_w2l=True, w2l=w2l) == 10.3  # physics is past it
    assert arrival_s(1010.25, now_s=10.2, physics_s=10.0, has_w2l=True, w2l=w2l) == 10.2  # stamped "later"
    assert arrival_s(1010.25, now_s=10.5, physics_s=10.0, has_w2l=False, w2l=0.0) == 10.5  # not the host's clock
    assert arrival_s(0.0, 10.5, 10.0, True, w2l) == 10.5


def test_a_delay_fault_holds_each_frame_back_once_by_its_latency():
    """A ``delay`` fault on drive 6's TPDO1 (1.5 SYNC periods): each of its frames leaves the
    wire once, 1.5 ms after the frames it was queued with would have let it, and the fault log
    lists one delay per frame. (Asked again at each release, a delayed frame was delayed again
    and never left while the window was open.) The other drives answer on time, and the ground
    truth is published at every SYNC although a held-back frame is always queued."""
    import can
    from plant_emulator.config import FaultSpec
    from tests.oracles.plant.node import PlantNode, Sinks
    cfg = PlantConfig(faults=(FaultSpec("delay", at_s=0.0, frame="TPDO1", node=6, latency_s=0.0015),))
    bus = can.Bus(interface="virtual", channel="delay-test", receive_own_messages=False)
    master = can.Bus(interface="virtual", channel="delay-test", receive_own_messages=False)
    truth: list[dict] = []
    try:
        node = PlantNode(cfg, load_robot(), bus, BusTiming(1e6, True, 5e6), 0.001, lockstep=True,
                         sinks=Sinks(truth=truth.append))
        node.boot()
        node.handle(can.Message(arbitration_id=ids.NMT_ID, data=bytes([0x01, 0]), is_extended_id=False), 0.0)
        node.release(float("inf"))
        while master.recv(0.0) is not None:  # boot-up and configuration traffic
            pass
        released: dict[int, list[float]] = {}
        t = 0.0
        for k in range(1, 11):
            t_sync = k * 0.001
            node.advance(t_sync)
            node.on_sync(t_sync)
            node.after_sync()
            while (nxt := node.next_release_s()) is not None and nxt < t_sync + 0.001:
                t = nxt
                node.release(t)
                while (m := master.recv(0.0)) is not None:
                    released.setdefault(m.arbitration_id, []).append(t)
                node.background(t)
        delays = [e for e in node.fault_log if e.kind == "delay"]
    finally:
        bus.shutdown()
        master.shutdown()
    late, on_time = released.get(0x186, []), released[0x185]
    assert len(on_time) == 10 and all(0.001 * k < t < 0.001 * k + 0.0005 for k, t in enumerate(on_time, 1))
    # queued at SYNCs 1..10; the last ones still held back at the end of the run
    assert len(late) == 9 and len(delays) == 10 and {e.node for e in delays} == {6}
    for k, t_out in enumerate(late, 1):
        assert 0.001 * k + 0.0015 < t_out < 0.001 * k + 0.0015 + 0.0001  # its own wire time after the hold
    assert node.counters.values["tx_delayed_injected"] == 10
    assert [v["sync_count"] for v in truth] == list(range(1, 11))


def _node(channel: str, cfg: PlantConfig | None = None):
    import can
    from tests.oracles.plant.node import PlantNode
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    node = PlantNode(cfg or PlantConfig(), load_robot(), bus, BusTiming(1e6), 0.001, lockstep=True)
    node.boot()
    return bus, node


def _sdo_download(node, drive: int, index: int, sub: int, value: int, size: int) -> None:
    import can
    cs = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    data = bytes([cs, index & 0xFF, index >> 8, sub]) + value.to_bytes(4, "little")
    node.handle(can.Message(arbitration_id=ids.cob_id(ids.Function.SDO_RX, drive), data=data, is_extended_id=False), node.t)


def _heartbeat_times(steps: list[float], change_period_at: float) -> list[tuple[float, int]]:
    """Heartbeats queued (time, COB-ID) while the node is advanced over ``steps``; drive 1's
    producer time becomes 30 ms by SDO at ``change_period_at``."""
    bus, node = _node(f"hb-{len(steps)}")
    try:
        queued: list[tuple[float, int]] = []
        queue = node._queue
        node._queue = lambda t, cid, data: (queued.append((round(t, 9), cid)) if cid & 0x780 == 0x700 else None,
                                            queue(t, cid, data))
        changed = False
        for t in steps:
            if not changed and t >= change_period_at:
                node.advance(change_period_at)
                _sdo_download(node, 1, 0x1017, 0, 30, 2)
                changed = True
            node.advance(t)
        return queued
    finally:
        bus.shutdown()


def test_heartbeats_are_due_at_their_times_however_finely_the_node_is_advanced():
    """The node remembers when the next heartbeat is due instead of scanning its nodes at every
    frame; the heartbeats must not depend on how often it is advanced, and a producer time
    written by SDO applies from then on."""
    fine = _heartbeat_times([k * 1e-4 for k in range(1, 5006)], 0.2505)
    coarse = _heartbeat_times([0.5005], 0.2505)
    assert sorted(fine) == sorted(coarse)  # (one call queues node by node)
    drive1 = [t for t, cid in fine if cid == 0x701]
    drive2 = [t for t, cid in fine if cid == 0x702]
    assert drive2 == pytest.approx([0.1 * k for k in range(1, 6)])  # 100 ms default
    assert drive1 == pytest.approx([0.1, 0.2, 0.23, 0.26, 0.29, 0.32, 0.35, 0.38, 0.41, 0.44, 0.47, 0.5])


def test_a_heartbeat_consumer_trips_30_ms_after_the_last_master_heartbeat_and_not_before():
    import can
    from bus.cia402 import EMCY_HEARTBEAT
    bus, node = _node("hb-consumer")
    try:
        _sdo_download(node, 2, 0x1016, 1, (ids.MASTER_NODE << 16) | 30, 4)
        hb = can.Message(arbitration_id=0x700 + ids.MASTER_NODE, data=bytes([0x05]), is_extended_id=False)
        for k in range(1, 11):  # a master heartbeat every 20 ms, the node advanced every 0.1 ms
            for j in range(200):
                node.advance((k - 1) * 0.02 + j * 1e-4)
            node.handle(hb, node.t)
        assert not [r for r in node.emcy_log if r.error_code == EMCY_HEARTBEAT]
        last = node.t
        node.advance(last + 0.1)
        trips = [r for r in node.emcy_log if r.error_code == EMCY_HEARTBEAT]
        assert [r.node for r in trips] == [2]
        assert trips[0].t_s == pytest.approx(last + 0.03, abs=2e-9)
    finally:
        bus.shutdown()


def test_the_position_limit_fault_comes_at_the_first_step_past_the_limit():
    """The node tests six joints against one box inside the stops and the limits at every step
    and only looks at the increments when the arm leaves it: the drive still faults (EMCY
    0x8612) at the first physics step that starts past its limit, and the hard stop pushes."""
    from bus.cia402 import EMCY_POSITION_LIMIT
    from plant_emulator.config import DriveConfig
    bus, node = _node("limit", PlantConfig(drive=DriveConfig(position_limit_fault=True)))
    try:
        dr = _enable(node, 3)  # joint 4: no brake, light
        lo, hi = sorted(dr.p.position_limit_inc)
        node.state.q_rad[3] = (hi - 3) / dr.p.increments_per_rad if dr.p.increments_per_rad > 0 else (lo + 3) / dr.p.increments_per_rad
        node.state.qd_rad_s[3] = 0.5 * np.sign(node.robot.q_max_rad[3] - node.robot.q_min_rad[3])
        first_out = None
        while not [r for r in node.emcy_log if r.error_code == EMCY_POSITION_LIMIT] and node.t < 0.2:
            t = node.t
            inc = node.state.q_rad[3] * dr.p.increments_per_rad
            if first_out is None and not lo <= inc <= hi:
                first_out = t
            node.advance(t + node.dt)
            if node.sync_count and t - node.last_sync_s > 0.004:
                node.on_sync(node.t)  # keep the SYNC watchdog fed
        faults = [r for r in node.emcy_log if r.error_code == EMCY_POSITION_LIMIT]
        assert faults and faults[0].node == 4
        assert first_out is not None and faults[0].t_s == pytest.approx(first_out, abs=1e-12)
    finally:
        bus.shutdown()


def test_acceptance_filters_pass_exactly_what_each_end_consumes():
    """The emulator's acceptance filters let through every id its node handles and nothing
    else; the master's every frame a slave node sends, and none of another master's frames
    but the SYNC id it shares with EMCY and node 127's heartbeat (its own echoes, dropped)."""
    import can
    bus, node = _node("acceptance")
    probe = can.Bus(interface="virtual", channel="acceptance-probe", can_filters=ids.slave_acceptance(node.node_ids()))
    master = can.Bus(interface="virtual", channel="acceptance-probe", can_filters=ids.MASTER_ACCEPTANCE)
    try:
        for cid in range(0x800):
            msg = can.Message(arbitration_id=cid, is_extended_id=False)
            assert probe._matches_filters(msg) == (node._kind(cid) is not None), hex(cid)
            if ids.sent_by_node(cid):
                assert master._matches_filters(msg), hex(cid)
            elif ids.sent_by_master(cid) and cid not in (ids.SYNC_ID, 0x700 + ids.MASTER_NODE):
                assert not master._matches_filters(msg), hex(cid)
        assert not probe._matches_filters(can.Message(arbitration_id=0x080, is_extended_id=True))
    finally:
        for b in (bus, probe, master):
            b.shutdown()


def test_contact_evaluation_skipped_only_while_provably_clear():
    """The node skips the contact kinematics while the tool is provably clear of the plane; the
    arm (drives off, the wrist set swinging at 2 rad/s) then moves, touches and presses exactly
    as with the wrench evaluated at every step, bit for bit."""
    import can
    from tests.oracles.plant.node import PlantNode
    robot = load_robot()

    def node_with(contacts, evaluate_always: bool):
        bus = can.Bus(interface="virtual", channel=f"clear-{evaluate_always}-{len(contacts)}", receive_own_messages=False)
        node = PlantNode(PlantConfig(contacts=contacts), robot, bus, BusTiming(1e6), 0.001, lockstep=True)
        if evaluate_always:
            node.contact.clearance_m = lambda p: 0.0
        node.state.qd_rad_s[4] = 2.0  # joint 5 has no brake
        calls = [0]
        pose = node.arm.tool_kinematics
        node.arm.tool_kinematics = lambda q, qd: (calls.__setitem__(0, calls[0] + 1), pose(q, qd))[1]
        return bus, node, calls

    bus, free, _ = node_with((), False)
    p0 = free.arm.tool_pose_and_velocity(free.state.q_rad, free.state.qd_rad_s)[0]
    free.advance(0.3)
    d = free.arm.tool_pose_and_velocity(free.state.q_rad, free.state.qd_rad_s)[0] - p0
    bus.shutdown()
    assert np.linalg.norm(d) > 0.01  # the wrist swings
    plane = PlaneContact(point_m=tuple(p0 + 0.3 * d), normal=tuple(-d / np.linalg.norm(d)), stiffness_N_m=2e4)
    runs = []
    for always in (False, True):
        bus, node, calls = node_with((plane,), always)
        states, wrenches = [], []
        for k in range(1, 501):
            node.advance(k * 0.001)
            states.append(np.concatenate([node.state.q_rad, node.state.qd_rad_s]))
            wrenches.append(node.f_ext_W.copy())
        bus.shutdown()
        runs.append((np.array(states), np.array(wrenches), calls[0]))
    (s_skip, w_skip, n_skip), (s_all, w_all, n_all) = runs
    assert np.abs(w_all[:, :3]).max() > 1.0  # it touched and pressed
    assert np.array_equal(s_skip, s_all) and np.array_equal(w_skip, w_all)
    assert n_all == 2000 and n_skip < n_all  # 4 steps a millisecond; skipped while clear
