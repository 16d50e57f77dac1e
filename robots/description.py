"""Robot descriptions: a pinocchio model plus the drive-side tables the URDF cannot carry.

A description is a URDF (kinematics, link inertias, joint limits) and a parameter table in the
schema of ``robots/puma560/params.json`` (per joint: gear ratio G, rotor inertia Jm, viscous B
and Coulomb Tc friction on the motor side, encoder counts per motor revolution, link-side
torque limits). Both the emulator and the controller build their models here; the controller
may then perturb its copy on purpose (:func:`with_payload`, :func:`with_mass_scale`).

Link-side conversions (G = motor angle / link angle, signed):

* rotor inertia  ``armature = Jm G^2``  (pinocchio ``model.armature``)
* viscous        ``B_link = B G^2``
* Coulomb        ``Tc_link = |G| Tc``   (Tc+ for qd > 0, Tc- for qd < 0)
* encoder        ``increments per link rad = cpr G / (2 pi)``
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from bus.errors import ConfigError

PUMA560_DIR = Path(__file__).with_name("puma560")
PUMA560_URDF = PUMA560_DIR / "puma560.urdf"
PUMA560_PARAMS = PUMA560_DIR / "params.json"

WRIST_FRAME = "wrist_center"
FLANGE_FRAME = "flange"
FT_SENSOR_FRAME = "ft_sensor"
TOOL_FRAME = "tool"


@dataclass(frozen=True)
class DriveTable:
    """Per-joint actuator data, link side unless the name says motor."""

    gear_ratio: np.ndarray  # G, motor rad per link rad (signed)
    rotor_inertia_motor_kgm2: np.ndarray  # Jm
    viscous_link_Nms: np.ndarray  # B G^2
    coulomb_pos_link_Nm: np.ndarray  # |G| Tc+ (>= 0)
    coulomb_neg_link_Nm: np.ndarray  # |G| Tc- (<= 0)
    encoder_cpr: np.ndarray  # counts per motor revolution
    torque_limit_Nm: np.ndarray  # link-side peak torque

    @property
    def armature_kgm2(self) -> np.ndarray:
        return self.rotor_inertia_motor_kgm2 * self.gear_ratio**2

    @property
    def increments_per_rad(self) -> np.ndarray:
        """Signed encoder increments per link radian."""
        return self.encoder_cpr * self.gear_ratio / (2.0 * math.pi)


@dataclass(frozen=True)
class RobotDescription:
    name: str
    urdf_path: Path | None  # None: a model built in code (e.g. tools/analysis/twolink.py)
    model: pin.Model = field(repr=False, compare=False)
    drives: DriveTable = field(repr=False)
    q_min_rad: np.ndarray = field(repr=False)
    q_max_rad: np.ndarray = field(repr=False)
    named_configurations: dict[str, np.ndarray] = field(repr=False, default_factory=dict)

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    def frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            raise ConfigError(f"robot {self.name!r} has no frame {name!r}")
        return int(self.model.getFrameId(name))

    def configuration(self, name: str) -> np.ndarray:
        try:
            return self.named_configurations[name].copy()
        except KeyError:
            raise ConfigError(
                f"robot {self.name!r} has no named configuration {name!r}; "
                f"known: {sorted(self.named_configurations)}"
            ) from None


def _drive_table_from_params(params: dict) -> DriveTable:
    links = params["links"]
    extra = params["not_in_toolbox_model_but_documented_elsewhere"]
    g = np.array([l["G_gear_ratio_motor_per_link"] for l in links], dtype=float)
    tc = np.array([l["Tc_coulomb_Nm_motor_side_[Tc+,Tc-]"] for l in links], dtype=float)
    return DriveTable(
        gear_ratio=g,
        rotor_inertia_motor_kgm2=np.array([l["Jm_kgm2_motor_side"] for l in links], dtype=float),
        viscous_link_Nms=np.array([l["B_viscous_Nms_per_rad_motor_side"] for l in links]) * g**2,
        coulomb_pos_link_Nm=np.abs(g) * tc[:, 0],
        coulomb_neg_link_Nm=np.abs(g) * tc[:, 1],
        encoder_cpr=np.round(np.array(extra["encoder_counts_per_motor_rev_implied"], dtype=float)),
        torque_limit_Nm=np.array(extra["torque_limits_link_side_Nm"], dtype=float),
    )


def ideal_drives(model: pin.Model) -> DriveTable:
    """Gear ratio 1, no friction, no rotor inertia, 2^16 counts, the URDF's effort limits."""
    n = int(model.nq)
    return DriveTable(gear_ratio=np.ones(n), rotor_inertia_motor_kgm2=np.zeros(n), viscous_link_Nms=np.zeros(n),
                      coulomb_pos_link_Nm=np.zeros(n), coulomb_neg_link_Nm=np.zeros(n), encoder_cpr=np.full(n, 2**16),
                      torque_limit_Nm=np.array(model.effortLimit, dtype=float))


def load_robot(urdf: Path | str | None = None, params: Path | str | None = None) -> RobotDescription:
    """Load a robot description; with no arguments, the packaged PUMA 560.

    Raises :class:`ConfigError` naming the file when either input is missing or inconsistent.
    """
    urdf_path = Path(urdf) if urdf is not None else PUMA560_URDF
    params_path = Path(params) if params is not None else (PUMA560_PARAMS if urdf is None else None)
    try:
        model = pin.buildModelFromUrdf(str(urdf_path))
    except (OSError, ValueError, RuntimeError) as exc:
        raise ConfigError(f"cannot load URDF {urdf_path}: {exc}") from exc
    n = int(model.nq)
    if params_path is not None:
        try:
            table = json.loads(params_path.read_text())
            drives = _drive_table_from_params(table)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"cannot read drive table {params_path}: {exc}") from exc
        if drives.gear_ratio.size != n:
            raise ConfigError(
                f"drive table {params_path} has {drives.gear_ratio.size} joints, URDF {urdf_path} has {n}"
            )
        named = {k: np.array(v, dtype=float) for k, v in table.get("named_configurations_rad", {}).items()}
    else:
        drives = ideal_drives(model)
        named = {"zero": np.zeros(n)}
    model.armature[:] = drives.armature_kgm2
    return RobotDescription(
        name=model.name,
        urdf_path=urdf_path,
        model=model,
        drives=drives,
        q_min_rad=np.array(model.lowerPositionLimit, dtype=float),
        q_max_rad=np.array(model.upperPositionLimit, dtype=float),
        named_configurations=named,
    )


def with_payload(
    robot: RobotDescription,
    mass_kg: float,
    com_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    frame: str = TOOL_FRAME,
) -> RobotDescription:
    """A copy of ``robot`` carrying a point-like payload at ``com_m`` in ``frame``."""
    if mass_kg == 0.0:
        return robot
    model = robot.model.copy()
    fid = robot.frame_id(frame)
    f = model.frames[fid]
    placement = f.placement * pin.SE3(np.eye(3), np.asarray(com_m, dtype=float))
    model.appendBodyToJoint(f.parentJoint, pin.Inertia.FromSphere(mass_kg, 0.01), placement)
    return replace(robot, model=model)


def with_mass_scale(robot: RobotDescription, scale: float) -> RobotDescription:
    """A copy of ``robot`` with every link mass and inertia scaled by ``scale``."""
    if scale == 1.0:
        return robot
    model = robot.model.copy()
    for i in range(1, model.njoints):
        inertia = model.inertias[i]
        model.inertias[i] = pin.Inertia(inertia.mass * scale, inertia.lever, inertia.inertia * scale)
    return replace(robot, model=model)
