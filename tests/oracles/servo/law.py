"""The servo level's control laws in numpy: the test oracle of the compiled ones (core/src/servo_law.cpp).

Operational space motion and force, unified (eq. 16-20, redundant form eq. 25 and 32):

    Gamma = J^T [ Lambda (Omega F_m* + Omega~ F_s* + kvq xdot) + Omega~ F_a* ] - kvq A qd + b~ + g
            + N^T A a_0 + Gamma_friction

* ``F_m* = xdd_d - kp (x - x_d) - kv (xdot - xdot_d)`` (eq. 33; its ``+kvq xdot`` term is the
  explicit ``kvq xdot`` inside the bracket, applied in every direction so that, together with
  ``-kvq A qd``, the extra damping is exactly ``-kvq A (I - Jbar J) qd`` of eq. 31: it acts only
  in the null space of J and leaves the end-effector decoupled);
* ``F_s* = -kvf (xdot - xdot_f)``: velocity damping in the force-controlled directions (eq. 17;
  ``xdot_f`` is zero in contact and the approach velocity of a guarded move before it);
* ``F_a*``: the active force command, in the directions selected by ``Omega~ = I - Omega``
  (eq. 18-19; controller/servo/force.py forms it from the wrist sensor). With ``Omega = I``
  (a motion task) both force terms vanish, as they should;
* ``b~ = B~[qd qd] + C~[qd^2]`` (eq. 12) with the servo's current qd and the coefficients of the
  parameter level (eq. 26's B~_r, C~_r for the redundant 3-D task);
* near a singularity ``Lambda`` is the parameter level's singularity-consistent inverse (sec. 6),
  so the singular direction gets no operational force, and ``-kvq A qd`` damps the motion it
  leaves free: the arm is treated as redundant in the non-singular subspace;
* ``N^T = I - J^T Jbar^T`` with ``Jbar = A^-1 J^T Lambda`` (eq. 24): the dynamically consistent
  null-space projector for the task's null-space task ``Gamma_0 = A a_0``
  (:func:`null_space_acceleration`: posture, joint limits, manipulability).

Also: the joint-space laws used by joint-space goto segments and by the baseline comparison
(joint PD + gravity), friction compensation from the model, and torque saturation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.params.quantities import Coefficients, qd_products
from controller.servo.tasks import NullSpacePlan


from controller.servo.law import Gains, Reference, exp_so3, log_so3, orientation_error, skew  # noqa: E402,F401


def motion_command(p: np.ndarray, R: np.ndarray, v: np.ndarray, w: np.ndarray, ref: Reference, gains: Gains,
                   m: int, e_ori: np.ndarray | None = None) -> np.ndarray:
    """F_m* of eq. 33 (without its kvq term), for a 6-D (m=6) or position-only (m=3) task;
    ``e_ori`` = ``orientation_error(R, ref.R)`` when the caller already has it."""
    f_pos = ref.a_m_s2 - gains.kp_pos * (p - ref.p_m) - gains.kv_pos * (v - ref.v_m_s)
    if m == 3:
        return f_pos
    if e_ori is None:
        e_ori = orientation_error(R, ref.R)
    f_ori = ref.dw_rad_s2 - gains.kp_ori * e_ori - gains.kv_ori * (w - ref.w_rad_s)
    return np.concatenate([f_pos, f_ori])


@dataclass(frozen=True)
class TaskMatrices:
    """The generalized position/force specification matrix Omega (eq. 15) and Omega~ (eq. 18)."""

    omega: np.ndarray
    omega_tilde: np.ndarray
    motion_only: bool = False  # Omega = I: the force terms vanish and the products are skipped

    @staticmethod
    def motion(m: int) -> "TaskMatrices":
        return TaskMatrices(np.eye(m), np.zeros((m, m)), True)

    @staticmethod
    def from_selection(S_f: np.ndarray, sigma_f: np.ndarray, S_r: np.ndarray, sigma_r: np.ndarray) -> "TaskMatrices":
        """eq. 14-15, 18-19: Sigma_f/Sigma_r are the diagonal position-control selections in the
        frames R_f/R_r obtained from R_0 by the rotations S_f/S_r."""
        omega = np.zeros((6, 6))
        omega_t = np.zeros((6, 6))
        omega[:3, :3] = S_f.T @ np.diag(sigma_f) @ S_f
        omega[3:, 3:] = S_r.T @ np.diag(sigma_r) @ S_r
        omega_t[:3, :3] = S_f.T @ np.diag(1.0 - np.asarray(sigma_f)) @ S_f
        omega_t[3:, 3:] = S_r.T @ np.diag(1.0 - np.asarray(sigma_r)) @ S_r
        return TaskMatrices(omega, omega_t)


def unified_torque(J: np.ndarray, Lam: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray, g: np.ndarray,
                   qd: np.ndarray, xdot: np.ndarray, f_m: np.ndarray, gains: Gains, tm: TaskMatrices,
                   f_a: np.ndarray | None = None, posture: np.ndarray | None = None,
                   A_inv: np.ndarray | None = None, products: tuple[np.ndarray, np.ndarray] | None = None,
                   xdot_f: np.ndarray | None = None) -> np.ndarray:
    """eq. 32 (eq. 20 when J is square). ``posture`` is a joint-space acceleration for N^T A (.);
    ``products`` = ``qd_products(qd)`` when the caller already has them; ``xdot_f`` the velocity
    that ``F_s*`` damps towards in the force-controlled directions (default zero)."""
    qq, q2 = products if products is not None else qd_products(qd)
    b_tilde = B @ qq + C @ q2
    if tm.motion_only:
        inner = f_m + gains.kvq * xdot
    else:
        v_f = xdot if xdot_f is None else xdot - xdot_f
        inner = tm.omega @ f_m - gains.kvf * (tm.omega_tilde @ v_f) + gains.kvq * xdot
    F = Lam @ inner
    if f_a is not None and not tm.motion_only:
        F = F + tm.omega_tilde @ f_a
    tau = J.T @ F - gains.kvq * (A @ qd) + b_tilde + g
    if posture is not None and A_inv is not None:
        Jbar = A_inv @ J.T @ Lam
        N_T = np.eye(qd.size) - J.T @ Jbar.T
        tau = tau + N_T @ (A @ posture)
    return tau


def null_space_acceleration(plan: NullSpacePlan, q: np.ndarray, grad_log_w6: np.ndarray) -> np.ndarray:
    """eq. 24's Gamma_0 = A a_0 as the joint acceleration a_0 (controller/servo/tasks.py's
    NullSpaceSpec): a posture spring, one-sided springs inside the joint limits, the climb of
    log w6 (Yoshikawa's manipulability), clipped per joint to ``max_accel``."""
    a = np.zeros(q.size)
    if plan.q_posture is not None:
        a += plan.kp_posture * (plan.q_posture - q)
    if plan.kp_limits > 0:
        a += plan.kp_limits * (np.maximum(plan.q_lo - q, 0.0) + np.minimum(plan.q_hi - q, 0.0))
    if plan.kp_singularity > 0:
        a += plan.kp_singularity * grad_log_w6
    return np.clip(a, -plan.max_accel, plan.max_accel)


class MotionLaw:
    """eq. 32 with Omega = I, with everything that depends only on q formed once per coefficient
    update (the paper's point: such terms are paced by configuration changes, not by the servo):
    ``K = J^T Lambda``. Per cycle it is then

        Gamma = K (F_m* + kvq xdot) - kvq A qd + B~[qd qd] + C~[qd^2] + g

    which is :func:`unified_torque` with ``Omega = I`` and no posture term, term for term (see
    tests/test_controller_law.py); the general function remains the reference for Omega != I."""

    def __init__(self, J: np.ndarray, Lam: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray, g: np.ndarray) -> None:
        self.J = J
        self.K = J.T @ Lam
        self.A, self.B, self.C, self.g = A, B, C, g

    def torque(self, qd: np.ndarray, xdot: np.ndarray, f_m: np.ndarray, kvq: float,
               products: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        qq, q2 = products
        return self.K @ (f_m + kvq * xdot) - kvq * (self.A @ qd) + self.B @ qq + self.C @ q2 + self.g


@dataclass(frozen=True)
class LawTerms:
    """What the motion law forms from one coefficient set alone (functions of its q, not of the
    servo's state), once per set: the two task forms' :class:`MotionLaw` and the joint velocity
    a task velocity asks for, ``A^-1 J^T Lambda`` (the dynamically consistent inverse), which the
    friction feedforward maps the reference's velocity with."""

    c: Coefficients
    laws: dict[int, MotionLaw]  # by task dimension: 6 (pose), 3 (position, redundant)
    qd_per_xd: dict[int, np.ndarray]

    @staticmethod
    def of(c: Coefficients) -> "LawTerms":
        return LawTerms(c, {6: MotionLaw(c.J6, c.Lambda6, c.A, c.B6, c.C6, c.g),
                            3: MotionLaw(c.J6[:3], c.Lambda3, c.A, c.B3, c.C3, c.g)},
                        {6: c.A_inv @ c.J6.T @ c.Lambda6, 3: c.A_inv @ c.J6[:3].T @ c.Lambda3})


def joint_computed_torque(A: np.ndarray, Bj: np.ndarray, Cj: np.ndarray, g: np.ndarray, q: np.ndarray, qd: np.ndarray,
                          q_d: np.ndarray, qd_d: np.ndarray, qdd_d: np.ndarray, gains: Gains) -> np.ndarray:
    """Joint-space computed torque: A (qdd_d + kp e + kv edot) + b + g (joint-space goto segments)."""
    qq, q2 = qd_products(qd)
    return A @ (qdd_d + gains.kp_joint * (q_d - q) + gains.kv_joint * (qd_d - qd)) + Bj @ qq + Cj @ q2 + g


def joint_pd_gravity(g: np.ndarray, q: np.ndarray, qd: np.ndarray, q_d: np.ndarray, qd_d: np.ndarray,
                     kp_Nm_rad: np.ndarray, kd_Nms_rad: np.ndarray) -> np.ndarray:
    """The usual alternative: independent joint PD plus gravity compensation (no decoupling)."""
    return g + kp_Nm_rad * (q_d - q) + kd_Nms_rad * (qd_d - qd)


@dataclass(frozen=True)
class FrictionModel:
    """The controller's model of joint friction (link side): viscous + smooth Coulomb."""

    viscous_Nms: np.ndarray
    coulomb_pos_Nm: np.ndarray
    coulomb_neg_Nm: np.ndarray  # magnitudes
    v_eps_rad_s: float = 0.01

    def torque(self, qd: np.ndarray) -> np.ndarray:
        """The torque that cancels the modelled friction at joint velocity ``qd``."""
        s = np.tanh(qd / self.v_eps_rad_s)
        return self.viscous_Nms * qd + np.where(s >= 0.0, self.coulomb_pos_Nm, self.coulomb_neg_Nm) * s


def saturate(tau: np.ndarray, limit: np.ndarray) -> tuple[np.ndarray, bool]:
    """Clip to the drives' peak torque; ``(clipped, any joint was clipped)``."""
    out = np.minimum(np.maximum(tau, -limit), limit)  # np.clip's wrapper costs 3x the two ufuncs
    return out, bool((out != tau).any())
