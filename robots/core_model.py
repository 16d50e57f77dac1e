"""The compiled core's robot model, built from a :class:`RobotDescription`'s pinocchio model.

The core (``opspace_core``, C++) rebuilds the model from its numbers - joint types and axes,
placements, the inertias of the bodies on each joint (payloads appended included), the
armature and gravity, and every frame - so the emulator's ABA and the parameter level's
quantities run on exactly the model the Python side describes (one source: the description).
A joint type the core does not know is a :class:`ConfigError` naming it.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

import opspace_core as core
from bus.errors import ConfigError
from robots.description import RobotDescription

_TYPES = {"JointModelRX": core.JointSpec.Type.RX, "JointModelRY": core.JointSpec.Type.RY,
          "JointModelRZ": core.JointSpec.Type.RZ, "JointModelRevoluteUnaligned": core.JointSpec.Type.REVOLUTE_UNALIGNED,
          "JointModelPX": core.JointSpec.Type.PX, "JointModelPY": core.JointSpec.Type.PY,
          "JointModelPZ": core.JointSpec.Type.PZ}


def model_spec(robot: RobotDescription) -> core.ModelSpec:
    """The numbers of ``robot.model`` the core builds its model from."""
    m = robot.model
    spec = core.ModelSpec()
    spec.name = robot.name
    joints = []
    for i in range(1, m.njoints):
        jm = m.joints[i]
        kind = jm.shortname()
        if kind not in _TYPES:
            raise ConfigError(f"robot {robot.name!r}: joint {m.names[i]!r} is a {kind}; the core takes revolute and "
                              f"prismatic joints ({', '.join(sorted(_TYPES))})")
        j = core.JointSpec()
        j.type = _TYPES[kind]
        if kind == "JointModelRevoluteUnaligned":
            j.axis = np.asarray(jm.extract().axis, float)
        j.parent = int(m.parents[i])
        X = m.jointPlacements[i]
        j.R, j.p = X.rotation.copy(), X.translation.copy()
        inertia = m.inertias[i]
        j.mass, j.lever, j.inertia = float(inertia.mass), inertia.lever.copy(), inertia.inertia.copy()
        j.name = m.names[i]
        joints.append(j)
    spec.joints = joints
    frames = []
    for f in m.frames:
        if f.type == pin.FrameType.FIXED_JOINT and f.name == "universe":
            continue
        fs = core.FrameSpec()
        fs.name, fs.parent_joint = f.name, int(f.parentJoint)
        fs.R, fs.p = f.placement.rotation.copy(), f.placement.translation.copy()
        frames.append(fs)
    spec.frames = frames
    spec.armature = np.asarray(m.armature, float).copy()
    spec.gravity = np.asarray(m.gravity.linear, float).copy()
    return spec


def core_model(robot: RobotDescription) -> core.RobotModel:
    """A compiled model of ``robot`` (each user makes its own: it holds its own workspace)."""
    return core.RobotModel(model_spec(robot))
