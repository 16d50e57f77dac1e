"""Forward dynamics of the PUMA 560: pinocchio ABA plus the arm's passive torques.

``ArmDynamics.step(state, tau_motor, f_ext_W, brakes, dt)`` advances the arm by one fixed
physics step. The model is

    M(q) qdd + b(q, qd) + g(q) = tau_motor + tau_friction + tau_stops + tau_brakes + J^T f_ext

with M including the rotor inertia (pinocchio ``armature`` = Jm G^2) and

* friction (link side): ``-(B qd + Tc(qd))`` with ``Tc(qd) = Tc+ tanh(qd/v)`` for qd >= 0 and
  ``|Tc-| tanh(qd/v)`` below: a smooth Coulomb model (no stick-slip); ``v`` = 0.01 rad/s;
* hard stops: a stiff spring-damper that only pushes, active past a joint limit;
* holding brakes (joints 1-3 on the PUMA 560) while a drive is not "operation enabled": a stiff
  spring-damper anchored where the brake closed, saturating at the holding torque, beyond which
  the brake slips (the anchor follows), i.e. Coulomb friction of the holding torque;
* an external wrench at the tool point, in world axes, entering ABA through ``fext``.

Integrator: semi-implicit (symplectic) Euler, ``qd += dt qdd(q, qd); q += dt qd``, with all
torques evaluated at the start of the step. With friction off it conserves energy to O(dt)
without drift (see tests/test_plant_units.py); the stiff elements are sized so ``dt k / I`` and
``dt c / I`` stay well inside its stability region at the default 0.25 ms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pinocchio as pin

from plant_emulator.config import BrakeConfig, FrictionConfig, HardStopConfig
from robots.description import TOOL_FRAME, RobotDescription


@dataclass
class ArmState:
    """The emulated arm's true state (ground truth: never sent on the bus)."""

    t_s: float
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    brake_anchor_rad: np.ndarray
    brake_engaged: np.ndarray  # bool per joint (False for joints without a brake)

    @staticmethod
    def at_rest(q: np.ndarray) -> "ArmState":
        n = q.size
        return ArmState(0.0, q.astype(float).copy(), np.zeros(n), q.astype(float).copy(), np.zeros(n, dtype=bool))


class ArmDynamics:
    def __init__(self, robot: RobotDescription, friction: FrictionConfig, brakes: BrakeConfig,
                 stops: HardStopConfig) -> None:
        self.robot = robot
        self.model = robot.model
        self.data = self.model.createData()
        n = robot.nq
        self.n = n
        d = robot.drives
        self.viscous = d.viscous_link_Nms.copy() if friction.enabled and friction.viscous else np.zeros(n)
        self.tc_pos = d.coulomb_pos_link_Nm.copy() if friction.enabled else np.zeros(n)
        self.tc_neg = np.abs(d.coulomb_neg_link_Nm) if friction.enabled else np.zeros(n)
        self._viscous_l, self._tc_pos_l, self._tc_neg_l = self.viscous.tolist(), self.tc_pos.tolist(), self.tc_neg.tolist()
        self.v_eps = friction.coulomb_smoothing_rad_s
        self.q_min, self.q_max = robot.q_min_rad, robot.q_max_rad
        self.k_stop, self.c_stop = stops.stiffness_Nm_rad, stops.damping_Nms_rad
        self.has_brake = np.zeros(n, dtype=bool)
        self.hold = np.zeros(n)
        for j, t in zip(brakes.joints, brakes.holding_torque_Nm):
            if 1 <= j <= n:
                self.has_brake[j - 1] = True
                self.hold[j - 1] = t
        self.k_brake, self.c_brake = brakes.stiffness_Nm_rad, brakes.damping_Nms_rad
        self.tool_frame = robot.frame_id(TOOL_FRAME)
        self.tool_joint = self.model.frames[self.tool_frame].parentJoint
        self.fext = pin.StdVec_Force()
        for _ in range(self.model.njoints):
            self.fext.append(pin.Force.Zero())
        self._engaged_idx = np.zeros(0, dtype=int)
        # every point of the tool lies within this of every joint axis (the chain's lengths, the
        # tool's offset): a point moves at most this times sum |qd| (m/s)
        self.chain_length_m = float(sum(np.linalg.norm(self.model.jointPlacements[i].translation)
                                        for i in range(1, self.model.njoints))
                                    + np.linalg.norm(self.model.frames[self.tool_frame].placement.translation))

    # --- passive torques ---------------------------------------------------------------------

    def friction_torque(self, qd: np.ndarray) -> np.ndarray:
        s = np.tanh(qd / self.v_eps)
        return -(self.viscous * qd + np.where(s >= 0.0, self.tc_pos, self.tc_neg) * s)

    def friction_floats(self, qd: list[float]) -> list[float]:
        """:meth:`friction_torque` in Python floats, the same arithmetic joint by joint (the free
        steps' form: eight numpy calls on six numbers cost ~7 us a physics step). ``math.tanh``
        and numpy's may differ in the last bit."""
        eps, tanh = self.v_eps, math.tanh
        out = []
        for c, p, m, w in zip(self._viscous_l, self._tc_pos_l, self._tc_neg_l, qd):
            s = tanh(w / eps)
            out.append(-(c * w + (p if s >= 0.0 else m) * s))
        return out

    def stop_torque(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray | None:
        """Hard-stop torque, or None when every joint is inside its limits (the usual case)."""
        if (q <= self.q_max).all() and (q >= self.q_min).all():
            return None
        over = q - self.q_max
        under = self.q_min - q
        tau = np.zeros(self.n)
        hi = over > 0.0
        lo = under > 0.0
        tau[hi] -= self.k_stop * over[hi] + self.c_stop * np.maximum(qd[hi], 0.0)
        tau[lo] += self.k_stop * under[lo] - self.c_stop * np.minimum(qd[lo], 0.0)
        return tau

    def brake_torque(self, state: ArmState) -> np.ndarray | None:
        """Brake torque of the engaged brakes, or None when none is engaged."""
        idx = self._engaged_idx
        if idx.size == 0:
            return None
        q, qd, anchor, hold = state.q_rad[idx], state.qd_rad_s[idx], state.brake_anchor_rad[idx], self.hold[idx]
        tb = -self.k_brake * (q - anchor) - self.c_brake * qd
        slip = np.abs(tb) > hold
        if slip.any():
            tb = np.where(slip, np.sign(tb) * hold, tb)
            # a slipping brake drags its anchor along: its spring never stores more than the holding torque
            state.brake_anchor_rad[idx[slip]] = q[slip] + tb[slip] / self.k_brake
        tau = np.zeros(self.n)
        tau[idx] = tb
        return tau

    @property
    def brakes_closed(self) -> bool:
        return self._engaged_idx.size > 0

    def set_brakes(self, state: ArmState, engaged: np.ndarray) -> None:
        """Close/open brakes; a brake that closes anchors at the current angle."""
        engaged = engaged & self.has_brake
        closing = engaged & ~state.brake_engaged
        state.brake_anchor_rad[closing] = state.q_rad[closing]
        state.brake_engaged[:] = engaged
        self._engaged_idx = np.flatnonzero(engaged)

    # --- external wrench ---------------------------------------------------------------------

    def set_external_wrench(self, q: np.ndarray, f_ext_W: np.ndarray | None) -> None:
        """Wrench (force, torque) at the tool point in world axes -> ABA's per-joint ``fext``."""
        if f_ext_W is None or not f_ext_W.any():
            self.fext[self.tool_joint] = pin.Force.Zero()
            return
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.tool_frame)
        self.set_tool_wrench(self.data.oMf[self.tool_frame].translation.tolist(), f_ext_W.tolist())

    def set_tool_wrench(self, p_W: Sequence[float], f_ext_W: Sequence[float]) -> None:
        """:meth:`set_external_wrench` from floats, with the kinematics current and ``p_W`` the
        tool point (the contact step has both from :meth:`tool_kinematics`, at every step)."""
        j = self.tool_joint
        fx, fy, fz, tx, ty, tz = f_ext_W
        if not (fx or fy or fz or tx or ty or tz):
            self.fext[j] = pin.Force.Zero()
            return
        px, py, pz = p_W
        # about the world origin: (f, p x f + tau), the cross product written out - np.cross took
        # ~25 us a call, at every physics step in contact (8 a SYNC at 500 Hz), the same arithmetic
        F_world = pin.Force(np.array([fx, fy, fz, (py * fz - pz * fy) + tx, (pz * fx - px * fz) + ty, (px * fy - py * fx) + tz]))
        self.fext[j] = self.data.oMi[j].actInv(F_world)

    # --- integration -------------------------------------------------------------------------

    def step(self, state: ArmState, tau_motor_Nm: np.ndarray, dt: float, inside_stops: bool = False) -> None:
        """Advance ``state`` in place by ``dt`` (call :meth:`set_external_wrench` first if any).
        ``inside_stops``: the caller knows every joint is inside its limits (no stop torque)."""
        q, qd = state.q_rad, state.qd_rad_s
        passive = self.friction_torque(qd)
        stops = None if inside_stops else self.stop_torque(q, qd)
        if stops is not None:
            passive += stops
        brakes = self.brake_torque(state)
        if brakes is not None:
            passive += brakes
        self.integrate(state, tau_motor_Nm + passive, dt)

    def integrate(self, state: ArmState, tau_Nm: np.ndarray | list[float], dt: float) -> None:
        """One semi-implicit Euler step under the joint torques ``tau_Nm`` (every torque included)."""
        q, qd = state.q_rad, state.qd_rad_s
        qdd = pin.aba(self.model, self.data, q, qd, np.asarray(tau_Nm, dtype=float), self.fext)
        qd += dt * qdd
        q += dt * qd
        state.t_s += dt

    def energy_J(self, q: np.ndarray, qd: np.ndarray) -> float:
        """Kinetic (including rotor inertia) + gravitational + hard-stop spring energy."""
        M = pin.crba(self.model, self.data, q)
        M = np.triu(M) + np.triu(M, 1).T
        pen = np.maximum(q - self.q_max, 0.0) + np.maximum(self.q_min - q, 0.0)
        springs = 0.5 * self.k_stop * float(pen @ pen)
        return 0.5 * float(qd @ M @ qd) + float(pin.computePotentialEnergy(self.model, self.data, q)) + springs

    def tool_pose_and_velocity(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(p_W tool, R_WT, v_W tool linear velocity, w_W angular velocity)."""
        X, v = self._tool_motion(q, qd)
        return X.translation.copy(), X.rotation.copy(), v.linear.copy(), v.angular.copy()

    def tool_kinematics(self, q: np.ndarray, qd: np.ndarray) -> tuple[list[float], list[list[float]], list[float], list[float]]:
        """:meth:`tool_pose_and_velocity` as Python floats: the contact model's input at every
        physics step in contact (four array copies and their conversions saved)."""
        X, v = self._tool_motion(q, qd)
        return X.translation.tolist(), X.rotation.tolist(), v.linear.tolist(), v.angular.tolist()

    def _tool_motion(self, q: np.ndarray, qd: np.ndarray) -> tuple[pin.SE3, pin.Motion]:
        pin.forwardKinematics(self.model, self.data, q, qd)
        pin.updateFramePlacement(self.model, self.data, self.tool_frame)
        return self.data.oMf[self.tool_frame], pin.getFrameVelocity(self.model, self.data, self.tool_frame, pin.LOCAL_WORLD_ALIGNED)
