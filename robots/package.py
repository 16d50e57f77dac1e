"""Robot packages: a URDF, a drive table and a small ``robot.toml``, loaded and validated here.

A package is a directory ``robots/<name>/`` (or any directory a ``[robot] package`` path names)
with ``robot.toml``::

    name = "ur5"
    urdf = "ur5.urdf"                 # relative to robot.toml
    drive_table = "drives.toml"       # or params.json (the PUMA 560's schema); or ideal_drives = true
    fixed_joints = ["finger_joint1"]  # joints locked at 0 (grippers): not driven, not in the model's q

    [frames.tool]                     # frames the stack needs that the URDF lacks: tool (the
    parent = "tool0"                  # operational point), ft_sensor (the wrist sensor; none: no
    xyz_m = [0.0, 0.0, 0.10]          # force tasks), wrist_center (informative)
    rpy_deg = [0.0, 0.0, 0.0]

    [named_configurations_deg]        # (the PUMA's come from its params.json)
    ready = [...]

    [stack]                           # this arm's defaults for the stack configuration (brakes,
    ...                               # quick-stop damping, workspace, initial_q), under the
                                      # scenario's and the command line's
    demo = "../../examples/ur5/motion.toml"   # what `opspace up` runs for this arm

Everything is checked once, here, and an error names the file and the field; nothing falls back
silently (a package without a drive table must say ``ideal_drives = true``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from bus.errors import ConfigError
from bus.settings import from_mapping
from robots.description import (FT_SENSOR_FRAME, TOOL_FRAME, WRIST_FRAME, DriveTable, RobotDescription,
                                ideal_drives, load_robot)

PACKAGES_DIR = Path(__file__).parent
STACK_FRAMES = (TOOL_FRAME, FT_SENSOR_FRAME, WRIST_FRAME)


@dataclass(frozen=True)
class FrameDecl:
    parent: str  # a frame of the URDF (a link or a joint)
    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class PackageFile:
    """``robot.toml``, as written."""

    name: str
    urdf: str
    drive_table: str = ""
    ideal_drives: bool = False
    fixed_joints: tuple[str, ...] = ()
    frames: dict = field(default_factory=dict)
    named_configurations_deg: dict = field(default_factory=dict)
    stack: dict = field(default_factory=dict)
    demo: str = ""  # the scenario `opspace up` runs for this arm by default (relative to robot.toml)


@dataclass(frozen=True)
class DriveFile:
    """A package's ``drives.toml``: per joint, motor side unless the name says link."""

    gear_ratio: tuple[float, ...]
    rotor_inertia_motor_kgm2: tuple[float, ...]
    viscous_motor_Nms: tuple[float, ...]
    coulomb_pos_motor_Nm: tuple[float, ...]
    coulomb_neg_motor_Nm: tuple[float, ...]
    encoder_cpr: tuple[float, ...]
    torque_limit_Nm: tuple[float, ...]


def packaged() -> list[str]:
    """The packages shipped in robots/."""
    return sorted(p.parent.name for p in PACKAGES_DIR.glob("*/robot.toml"))


def package_dir(name: str) -> Path:
    d = PACKAGES_DIR / name
    if not (d / "robot.toml").is_file():
        raise ConfigError(f"robot.package = {name!r}: no package robots/{name}/robot.toml; packaged: "
                          f"{', '.join(packaged())}")
    return d


def _read_toml(path: Path, what: str) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{what} {path}: cannot read it: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {path}: not valid TOML: {exc}") from exc


def read_package(directory: Path) -> PackageFile:
    path = directory / "robot.toml"
    return from_mapping(PackageFile, _read_toml(path, "robot package"), f"robot package {path}:")


def stack_defaults(directory: Path) -> dict[str, Any]:
    """The package's ``[stack]`` table: this arm's defaults for the stack configuration."""
    return dict(read_package(directory).stack)


def demo_scenario(directory: Path) -> Path:
    """The scenario ``opspace up`` runs for the package's arm."""
    pkg = read_package(directory)
    if not pkg.demo:
        raise ConfigError(f"robot package {directory / 'robot.toml'}: demo: none given; run a scenario of this arm "
                          "with --scenario, or --live")
    return (directory / pkg.demo).resolve()


def load_package(directory: Path) -> RobotDescription:
    """The package's robot description, every part checked (ConfigError naming file and field)."""
    pkg = read_package(directory)
    where = f"robot package {directory / 'robot.toml'}"
    urdf = directory / pkg.urdf
    if not pkg.drive_table and not pkg.ideal_drives:
        raise ConfigError(f"{where}: drive_table: none given; name the drive table, or say ideal_drives = true "
                          "(gear ratio 1, no friction, no rotor inertia)")
    table = directory / pkg.drive_table if pkg.drive_table else None
    puma_schema = table is not None and table.suffix == ".json"  # the PUMA 560's params.json, read by load_robot
    robot = load_robot(urdf, table) if puma_schema else load_robot(urdf)
    model = _with_frames(_with_fixed_joints(robot.model, pkg.fixed_joints, where), pkg.frames, where)
    n = int(model.nq)
    drives = robot.drives if puma_schema else _drives(table, n, where) if table is not None else ideal_drives(model)
    model.armature[:] = drives.armature_kgm2
    named = dict(robot.named_configurations) if puma_schema else {}
    for key, q_deg in pkg.named_configurations_deg.items():
        q = np.radians(np.asarray(q_deg, dtype=float))
        if q.size != n:
            raise ConfigError(f"{where}: named_configurations_deg.{key}: {q.size} values, the arm has {n} joints")
        named[key] = q
    if not named:
        named = {"zero": np.zeros(n)}
    lo, hi = np.array(model.lowerPositionLimit, dtype=float), np.array(model.upperPositionLimit, dtype=float)
    for key, q in named.items():
        bad = np.where((q < lo) | (q > hi))[0]
        if bad.size:
            j = int(bad[0])
            raise ConfigError(f"{where}: named configuration {key}: joint {j + 1} at {math.degrees(q[j]):.1f} deg is "
                              f"outside its limits [{math.degrees(lo[j]):.1f}, {math.degrees(hi[j]):.1f}]")
    if not model.existFrame(TOOL_FRAME):
        raise ConfigError(f"{where}: frames.tool: the URDF {urdf} has no frame 'tool' and the package adds none "
                          "(the operational point)")
    return replace(robot, name=pkg.name, model=model, drives=drives, q_min_rad=lo, q_max_rad=hi,
                   named_configurations=named)


def _with_fixed_joints(model: pin.Model, names: tuple[str, ...], where: str) -> pin.Model:
    if not names:
        return model
    for name in names:
        if not model.existJointName(name):
            raise ConfigError(f"{where}: fixed_joints: the URDF has no joint {name!r}")
    locked = [model.getJointId(name) for name in names]
    return pin.buildReducedModel(model, locked, pin.neutral(model))


def _with_frames(model: pin.Model, frames: dict, where: str) -> pin.Model:
    model = model.copy()
    for name, table in frames.items():
        if name not in STACK_FRAMES:
            raise ConfigError(f"{where}: frames.{name}: not a frame the stack uses; allowed: {', '.join(STACK_FRAMES)}")
        decl = from_mapping(FrameDecl, table, f"{where}: frames.{name}")
        if model.existFrame(name):
            raise ConfigError(f"{where}: frames.{name}: the URDF has a frame {name!r} already")
        if not model.existFrame(decl.parent):
            raise ConfigError(f"{where}: frames.{name}.parent: the URDF has no frame {decl.parent!r}")
        parent = model.frames[model.getFrameId(decl.parent)]
        R = pin.rpy.rpyToMatrix(*np.radians(decl.rpy_deg))
        placement = parent.placement * pin.SE3(R, np.asarray(decl.xyz_m, dtype=float))
        model.addFrame(pin.Frame(name, parent.parentJoint, model.getFrameId(decl.parent), placement,
                                 pin.FrameType.OP_FRAME))
    return model


def _drives(path: Path, n: int, where: str) -> DriveTable:
    what = f"{where}: drive table {path}"
    d = from_mapping(DriveFile, _read_toml(path, "drive table"), f"{what}:")
    for name in DriveFile.__dataclass_fields__:
        values = getattr(d, name)
        if len(values) != n:
            raise ConfigError(f"{what}: {name} has {len(values)} values, the URDF has {n} joints")
    g = np.array(d.gear_ratio, dtype=float)
    checks = (("gear_ratio", np.all(g != 0)), ("rotor_inertia_motor_kgm2", min(d.rotor_inertia_motor_kgm2) >= 0),
              ("viscous_motor_Nms", min(d.viscous_motor_Nms) >= 0),
              ("coulomb_pos_motor_Nm", min(d.coulomb_pos_motor_Nm) >= 0),
              ("coulomb_neg_motor_Nm", max(d.coulomb_neg_motor_Nm) <= 0),
              ("encoder_cpr", min(d.encoder_cpr) > 0), ("torque_limit_Nm", min(d.torque_limit_Nm) > 0))
    for name, ok in checks:
        if not ok:
            raise ConfigError(f"{what}: {name}: " + {"gear_ratio": "must not be 0", "coulomb_neg_motor_Nm": "must be <= 0",
                                                     "encoder_cpr": "must be > 0", "torque_limit_Nm": "must be > 0"}
                              .get(name, "must be >= 0"))
    return DriveTable(gear_ratio=g, rotor_inertia_motor_kgm2=np.array(d.rotor_inertia_motor_kgm2, dtype=float),
                      viscous_link_Nms=np.array(d.viscous_motor_Nms, dtype=float) * g ** 2,
                      coulomb_pos_link_Nm=np.abs(g) * np.array(d.coulomb_pos_motor_Nm, dtype=float),
                      coulomb_neg_link_Nm=np.abs(g) * np.array(d.coulomb_neg_motor_Nm, dtype=float),
                      encoder_cpr=np.array(d.encoder_cpr, dtype=float),
                      torque_limit_Nm=np.array(d.torque_limit_Nm, dtype=float))
