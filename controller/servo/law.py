"""The servo level's gains, references and rotations, as the Python side uses them: the planner
(controller/servo/tasks.py), the configuration and the report.

The laws themselves - eq. 9, 20 and 32-34 (motion and force, unified; the redundant 3-D form of
eq. 25-26), the joint-space laws, friction feedforward and saturation - run compiled in the servo's
cycle (core/src/servo_law.cpp); their Python form is the test oracle (tests/oracles/servo/law.py),
with the equations written out in its docstring. The rotations here are the planner's and the
report's; the cycle has its own, tested equal to these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Gains:
    kp_pos: float = 900.0  # 1/s^2 (unit-mass end effector: omega_n = 30 rad/s)
    kv_pos: float = 60.0  # 1/s (critical damping)
    kp_ori: float = 900.0
    kv_ori: float = 60.0
    kvq: float = 20.0  # null-space damping, eq. 31-34
    # force tasks (controller/servo/force.py, docs/controller.md): F_s* = -kvf xdot (eq. 17) and
    # F_a* = f_ref + kpf (f_ref - f) + kif * integral. On examples/contact.toml (13 kg of the arm's
    # inertia along the force, a 2e4 N/m table) the contact mode is at 12 Hz, damping ratio 0.43
    # from kvf alone (the table's and the joints' friction add to it)
    kvf: float = 60.0
    kpf: float = 3.0
    kif: float = 20.0  # 1/s
    # aligning force tasks: M_a* = -kpm m_t - kim * integral(m_t) about the axes orthogonal to the
    # force (the tangential rotations are damped by kvf, as the force direction is)
    kpm: float = 3.0
    kim: float = 20.0  # 1/s
    kam: float = 0.5  # rad/s per N m: the tangential rotation's velocity reference (force.py)
    kac: float = 0.005  # m/s per N: complying force tasks, the velocity reference across the force
    kp_joint: float = 400.0  # joint-space segments (1/s^2)
    kv_joint: float = 40.0
    # the operational-space integral term, F_m* - ki integral(x - x_d) dt, for what the model
    # leaves out (integrated in motion tasks, held through force tasks; servo.integral_limit_*)
    ki_pos: float = 0.0  # 1/s^3
    ki_ori: float = 0.0


@dataclass(frozen=True)
class Reference:
    """Desired end-effector motion at one instant (world frame W)."""

    p_m: np.ndarray
    v_m_s: np.ndarray
    a_m_s2: np.ndarray
    R: np.ndarray
    w_rad_s: np.ndarray
    dw_rad_s2: np.ndarray


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: ``I + a K + b K^2`` with ``K = skew(w)``, ``K^2 = w w^T - |w|^2 I``, written out
    in floats (one array built instead of a dozen 3x3 temporaries: 14 -> ~3 us, every servo cycle)."""
    x, y, z = (float(c) for c in w)
    th2 = x * x + y * y + z * z
    if th2 < 1e-18:
        a, b = 1.0, 0.5
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    return np.array([[1.0 - b * (y * y + z * z), bxy - a * z, bxz + a * y],
                     [bxy + a * z, 1.0 - b * (x * x + z * z), byz - a * x],
                     [bxz - a * y, byz + a * x, 1.0 - b * (x * x + y * y)]])


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector of R (angle * axis), robust near 0 and pi."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    c = min(1.0, max(-1.0, (r00 + r11 + r22 - 1.0) / 2.0))
    th = math.acos(c)
    v = np.array([r21 - r12, r02 - r20, r10 - r01])
    if th < 1e-6:
        return 0.5 * v
    if math.pi - th < 1e-4:
        # near pi: the axis from the diagonal of (R + I) / 2
        B = 0.5 * (R + np.eye(3))
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        k = int(np.argmax(axis))
        axis[k] = axis[k] if axis[k] > 0 else 1.0
        for i in range(3):
            if i != k:
                axis[i] = math.copysign(axis[i], B[k, i]) if B[k, i] != 0 else axis[i]
        axis /= np.linalg.norm(axis)
        return th * axis
    return th / (2.0 * math.sin(th)) * v


def orientation_error(R: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """Error on SO(3), world axes: the rotation vector of ``R R_d^T`` (zero iff R = R_d).

    Not a difference of Euler angles: it is defined everywhere and its magnitude is the angle
    between the two orientations."""
    return log_so3(R @ R_d.T)
