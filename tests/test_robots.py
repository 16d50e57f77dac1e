"""Robot packages (robots/<name>/robot.toml): the PUMA 560's is the description the stack always
had, the UR5's is built from example-robot-data's URDF with the frames its package adds, and a
broken package is refused in one line naming the file and the field, before anything starts."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from bus.errors import ConfigError
from robots.description import FT_SENSOR_FRAME, TOOL_FRAME, load_robot
from robots.package import demo_scenario, load_package, package_dir, packaged
from tests.harness import REPO
from tools.config import resolve
from tests.test_scenarios import run_lockstep, seg  # noqa: F401 (the session's lockstep runs, cached)

UR5 = package_dir("ur5")


def test_the_packaged_arms():
    assert {"puma560", "ur5"} <= set(packaged())
    assert demo_scenario(package_dir("puma560")) == REPO / "examples" / "demo.toml"
    assert demo_scenario(UR5) == REPO / "examples" / "ur5" / "motion.toml"


def test_the_puma_package_is_the_description_the_stack_had():
    a, b = load_package(package_dir("puma560")), load_robot()
    assert a.name == "puma560" and a.nq == b.nq == 6
    for i in range(a.model.njoints):
        assert np.array_equal(a.model.inertias[i].toDynamicParameters(), b.model.inertias[i].toDynamicParameters())
        assert np.array_equal(a.model.jointPlacements[i].homogeneous, b.model.jointPlacements[i].homogeneous)
    assert [f.name for f in a.model.frames] == [f.name for f in b.model.frames]
    assert np.array_equal(a.model.armature, b.model.armature)
    for f in a.drives.__dataclass_fields__:
        assert np.array_equal(getattr(a.drives, f), getattr(b.drives, f)), f
    assert a.named_configurations.keys() == b.named_configurations.keys()


def test_the_ur5_package_adds_its_frames_and_converts_its_drive_table():
    r = load_package(UR5)
    assert r.name == "ur5" and r.nq == 6 and r.urdf_path == UR5 / "ur5.urdf"
    m, d = r.model, r.model.createData()
    q = r.named_configurations["ready"]
    pin.framesForwardKinematics(m, d, q)
    flange, tool, sensor = (d.oMf[m.getFrameId(n)] for n in ("tool0", TOOL_FRAME, FT_SENSOR_FRAME))
    assert np.allclose(tool.translation, flange.translation + 0.10 * flange.rotation[:, 2], atol=1e-12)
    assert np.allclose(sensor.homogeneous, flange.homogeneous, atol=1e-12)
    assert np.allclose(r.drives.armature_kgm2, np.array([6.6e-5] * 3 + [1.3e-5] * 3) * 101.0 ** 2)
    assert np.allclose(m.armature, r.drives.armature_kgm2)
    assert np.allclose(r.drives.coulomb_neg_link_Nm, -np.array([0.08, 0.08, 0.06, 0.015, 0.015, 0.015]) * 101.0)
    stack = resolve(None, {"robot": {"package": "ur5"}})
    assert stack.plant.brakes.joints == (1, 2, 3, 4, 5, 6) and stack.plant.initial_q == "ready"
    assert stack.topics.robot == "ur5"
    # the scenario's and the command line's tables stay above the package's defaults
    assert resolve(None, {"robot": {"package": "ur5"}, "plant": {"initial_q": "zero"}}).plant.initial_q == "zero"


def _broken(tmp_path: Path, robot_toml: str | None = None, drives: str | None = None) -> Path:
    d = tmp_path / "arm"
    shutil.copytree(UR5, d)
    if robot_toml is not None:
        (d / "robot.toml").write_text(robot_toml)
    if drives is not None:
        (d / "drives.toml").write_text(drives)
    return d


ROBOT_TOML = (UR5 / "robot.toml").read_text()
DRIVES_TOML = (UR5 / "drives.toml").read_text()


@pytest.mark.parametrize("robot_toml, drives, message", [
    (ROBOT_TOML.replace('parent = "tool0"\nxyz_m = [0.0, 0.0, 0.10]', 'parent = "flange9"\nxyz_m = [0.0, 0.0, 0.10]'), None,
     "robot.toml: frames.tool.parent: the URDF has no frame 'flange9'"),
    (ROBOT_TOML.replace("[frames.tool]", "[frames.tol]"), None, "robot.toml: frames.tol: not a frame the stack uses"),
    (None, DRIVES_TOML.replace("gear_ratio = [101.0, 101.0, 101.0, 101.0, 101.0, 101.0]", "gear_ratio = [101.0, 101.0]"),
     "drives.toml: gear_ratio has 2 values, the URDF has 6 joints"),
    (None, DRIVES_TOML.replace("torque_limit_Nm = [150.0,", "torque_limit_Nm = [-150.0,"), "torque_limit_Nm: must be > 0"),
    (ROBOT_TOML.replace('drive_table = "drives.toml"', ""), None, "robot.toml: drive_table: none given"),
    (ROBOT_TOML.replace("ready = [0.0, -100.0, 100.0, -90.0, -90.0, 0.0]", "ready = [0.0, -100.0]"), None,
     "robot.toml: named_configurations_deg.ready: 2 values, the arm has 6 joints"),
    (ROBOT_TOML.replace('urdf = "ur5.urdf"', 'urdf = "ur6.urdf"'), None, "cannot load URDF"),
    (ROBOT_TOML.replace('name = "ur5"', 'name = "ur5"\nfixed_joints = ["gripper"]'), None, "robot.toml: fixed_joints: the URDF has no joint 'gripper'"),
])
def test_a_broken_package_is_refused_naming_the_file_and_the_field(tmp_path, robot_toml, drives, message):
    d = _broken(tmp_path, robot_toml, drives)
    with pytest.raises(ConfigError) as info:
        load_package(d)
    assert message in str(info.value), str(info.value)


def test_an_unknown_package_and_a_broken_one_stop_opspace_run_before_anything_starts(tmp_path):
    d = _broken(tmp_path, None, DRIVES_TOML.replace("encoder_cpr = [16384, 16384, 16384, 16384, 16384, 16384]",
                                                    "encoder_cpr = [16384]"))
    for robot, message in (("ur6", "error: robot.package = 'ur6': no package robots/ur6/robot.toml; packaged: panda, puma560, ur5"),
                           (str(d), "drives.toml: encoder_cpr has 1 values, the URDF has 6 joints")):
        out = tmp_path / f"out-{Path(robot).name}"
        proc = subprocess.run([sys.executable, "-m", "tools.cli", "run", str(REPO / "examples" / "goto.toml"), "--lockstep",
                               "--robot", robot, "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stdout + proc.stderr
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and message in lines[0], proc.stderr
        assert not (out / "servo.log").exists()


def test_the_panda_package_locks_its_fingers_and_puts_the_tool_at_the_hands_centre_point():
    r = load_package(package_dir("panda"))
    assert r.name == "panda" and r.nq == 7
    assert [r.model.names[i] for i in range(1, 8)] == [f"panda_joint{i}" for i in range(1, 8)]
    m, d = r.model, r.model.createData()
    pin.framesForwardKinematics(m, d, r.named_configurations["ready"])
    assert np.allclose(d.oMf[m.getFrameId(TOOL_FRAME)].homogeneous, d.oMf[m.getFrameId("panda_hand_tcp")].homogeneous)
    assert np.allclose(r.drives.torque_limit_Nm, [87.0] * 4 + [12.0] * 3)


def test_a_null_space_posture_change_on_the_panda_leaves_the_tool_where_it_is(run_lockstep):
    """The Panda's seventh joint: the 6-D task leaves one motion free, a posture swings the elbow
    through it while the tool holds its pose (examples/panda/null_space.toml)."""
    r = run_lockstep(REPO / "examples" / "panda" / "null_space.toml")
    posture = seg(r, "posture")
    err = posture["null_space"]["posture_err_deg"]
    print(f"posture error {err}, tool {posture['pos_err_mm']} mm, {posture['ori_err_deg']} deg")
    assert err["start"] - err["final"] > 10.0  # the configuration moved, in the null space
    assert posture["pos_err_mm"]["max"] <= 0.5 and posture["ori_err_deg"]["max"] <= 0.1


def test_the_seven_joint_bus_puts_the_sensor_after_the_last_drive():
    from bus import budget, ids
    assert ids.drive_nodes(7) == (1, 2, 3, 4, 5, 6, 7) and ids.ft_node(7) == 8 and ids.FT_NODE == ids.ft_node(6) == 7
    cobs = [cid for cid, _ in budget.cycle_frames(7)]
    assert 0x188 in cobs and 0x288 in cobs and 0x187 in cobs  # drive 7's TPDO1, the sensor's two


def test_bench_bus_gives_each_arms_highest_rate_on_each_bus():
    from tools.bench import bus_rates
    r = bus_rates()
    assert r["puma560"]["CAN FD 1/5 Mbit/s"]["highest_hz"] == 1451  # one cycle's 15 frames: 689 us
    assert r["panda"]["drives"] == 7 and r["panda"]["CAN FD 1/5 Mbit/s"]["highest_hz"] < 1451
    for v in r.values():
        for bus in ("classic 1 Mbit/s", "CAN FD 1/5 Mbit/s"):
            assert v[bus]["highest_hz_with_drive_velocity"] < v[bus]["highest_hz"]
