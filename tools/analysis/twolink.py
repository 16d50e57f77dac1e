"""The planar two-link arm of the paper's sec. 10 (Figures 2 and 3), built as a pinocchio model.

Both joints revolute about parallel axes (y here), the links along x, so the arm moves in the
x-z plane with gravity (-z) in that plane, as the paper states. ``l`` link length, ``m`` mass,
``r`` distance from the joint to the link's centre of mass (along the link), ``I`` the link's
inertia about its centre of mass (the captions' "inertia at the center of mass"), ``peak`` the
symmetric peak torque at zero velocity and ``at_speed`` the bound at the maximum operating
joint velocity (2 rad/s; 70 % of the peak in both published designs). The operational point is
the tip of link 2 (frame ``tool``); the task is the planar position (x, z).

The default workspace is q1 in [-pi, pi) and q2 in (0, pi): by the mirror symmetry of the arm
and gravity about the vertical, the other elbow half gives the same averages.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import pinocchio as pin

from controller.params.quantities import ModelQuantities, SingularityPolicy
from robots.description import TOOL_FRAME, DriveTable, RobotDescription
from tools.analysis.performance import PLANAR_XZ, Actuators
from tools.analysis.workspace import JointRange, Measure, Workspace

GRAVITY_M_S2 = 9.81
QD_MAX_RAD_S = 2.0


@dataclass(frozen=True)
class TwoLinkDesign:
    l_m: tuple[float, float]
    m_kg: tuple[float, float]
    r_m: tuple[float, float]
    I_kgm2: tuple[float, float]
    peak_Nm: tuple[float, float]
    at_speed_Nm: tuple[float, float]
    inertia_about: str = "com"  # "com" (the captions) or "joint" (a sensitivity variant)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


# Figure 2 (initial design) and Figure 3 (optimized design) of the paper
INITIAL = TwoLinkDesign((0.5, 0.5), (12.5, 9.5), (0.25, 0.25), (1.602, 0.664), (500.0, 200.0), (350.0, 140.0))
OPTIMIZED = TwoLinkDesign((0.60, 0.4), (16.92, 6.09), (0.20, 0.21), (1.93, 0.39), (612.0, 130.0), (428.0, 91.0))
DESIGNS = {"initial": INITIAL, "optimized": OPTIMIZED}
PAPER = {"initial": {"a0_bar": 38.3, "av_bar": 19.0}, "optimized": {"a0_bar": 59.7, "av_bar": 35.1}}

# sec. 10: "actuators are located at the joints", their masses "linearly proportional to the peak
# torque" - the constant is in [Khatib and Burdick 1985], not in the paper. Assumed: 0.02 kg per
# N m of peak torque (a geared servo actuator of 50 N m/kg), the elbow's actuator a point mass at
# the end of link 1 (the shoulder's sits on the base and moves nothing)
ACTUATOR_KG_PER_NM = 0.02


def with_elbow_actuator(d: TwoLinkDesign, kg_per_Nm: float = ACTUATOR_KG_PER_NM) -> TwoLinkDesign:
    """``d`` with the elbow actuator's mass ``kg_per_Nm * peak_2`` added to link 1 at the elbow
    (link 1's mass, centre of mass and inertia about it combined with the point mass)."""
    ma, m1, r1, l1 = kg_per_Nm * d.peak_Nm[1], d.m_kg[0], d.r_m[0], d.l_m[0]
    m = m1 + ma
    r = (m1 * r1 + ma * l1) / m
    inertia = d.I_kgm2[0] + m1 * (r1 - r) ** 2 + ma * (l1 - r) ** 2
    return TwoLinkDesign(d.l_m, (m, d.m_kg[1]), (r, d.r_m[1]), (inertia, d.I_kgm2[1]), d.peak_Nm, d.at_speed_Nm,
                         d.inertia_about)


# the analysis wants Lambda exact up to the singularity itself (the servo blends earlier)
ANALYSIS_POLICY = SingularityPolicy(s_hi=1e-10, s_lo=1e-11)


def robot(d: TwoLinkDesign, gravity: bool = True) -> RobotDescription:
    model = pin.Model()
    model.name = "twolink"
    parent, placement = 0, pin.SE3.Identity()
    for i in range(2):
        jid = model.addJoint(parent, pin.JointModelRY(), placement, f"joint{i + 1}")
        I_com = d.I_kgm2[i] - (d.m_kg[i] * d.r_m[i] ** 2 if d.inertia_about == "joint" else 0.0)
        if I_com <= 0:
            raise ValueError(f"link {i + 1}: inertia {d.I_kgm2[i]} about the joint is less than m r^2")
        model.appendBodyToJoint(jid, pin.Inertia(d.m_kg[i], np.array([d.r_m[i], 0.0, 0.0]), np.diag([I_com] * 3)),
                                pin.SE3.Identity())
        parent, placement = jid, pin.SE3(np.eye(3), np.array([d.l_m[i], 0.0, 0.0]))
    model.addFrame(pin.Frame(TOOL_FRAME, parent, 0, placement, pin.FrameType.OP_FRAME))
    model.gravity.linear = np.array([0.0, 0.0, -GRAVITY_M_S2 if gravity else 0.0])
    model.lowerPositionLimit[:] = -math.pi
    model.upperPositionLimit[:] = math.pi
    model.effortLimit[:] = d.peak_Nm
    ones = np.ones(2)
    drives = DriveTable(gear_ratio=ones, rotor_inertia_motor_kgm2=np.zeros(2), viscous_link_Nms=np.zeros(2),
                        coulomb_pos_link_Nm=np.zeros(2), coulomb_neg_link_Nm=np.zeros(2),
                        encoder_cpr=np.full(2, 2**16), torque_limit_Nm=np.array(d.peak_Nm))
    return RobotDescription("twolink", None, model, drives, -math.pi * ones, math.pi * ones, {"zero": np.zeros(2)})


def quantities(d: TwoLinkDesign, gravity: bool = True) -> ModelQuantities:
    return ModelQuantities(robot(d, gravity), TOOL_FRAME, ANALYSIS_POLICY)


def actuators(d: TwoLinkDesign, qd_max_rad_s: float = QD_MAX_RAD_S) -> Actuators:
    peak, v = np.array(d.peak_Nm), np.array(d.at_speed_Nm)
    return Actuators(-peak, peak, -v, v, np.full(2, qd_max_rad_s))


def workspace(n1: int = 96, n2: int = 48, measure: Measure = "cartesian", singular_margin: float = 0.0) -> Workspace:
    return Workspace((JointRange(0, -math.pi, math.pi, n1), JointRange(1, 0.0, math.pi, n2)), np.zeros(2), measure,
                     singular_margin)


TASK = PLANAR_XZ
