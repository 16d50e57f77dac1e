"""The parameter level's quantities in numpy and pinocchio's Python binding: the test oracle of
the compiled evaluation (``opspace_core``, core/src/model.cpp), equation for equation.

See controller/params/quantities.py for the equations (eq. 4, 5, 10-13, 23, 26 and sec. 6).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from controller.params.quantities import Coefficients, SingularityPolicy, _pairs
from robots.description import TOOL_FRAME, RobotDescription

LWA = pin.LOCAL_WORLD_ALIGNED


def blend(s: np.ndarray, policy: SingularityPolicy, scale: float | np.ndarray) -> np.ndarray:
    """w(s): 1 above s_hi*scale, 0 below s_lo*scale, a smooth (C1) step in between."""
    lo, hi = policy.s_lo * scale, policy.s_hi * scale
    u = np.minimum(np.maximum((s - lo) / (hi - lo), 0.0), 1.0)  # np.clip's wrapper costs 3x the two ufuncs
    return u * u * (3.0 - 2.0 * u)


def largest_eigenvalue_sym3(M: np.ndarray) -> float:
    """The largest eigenvalue of a symmetric 3x3 matrix, in closed form (the trigonometric
    solution of the characteristic cubic): ~3 us against ~15 us for ``np.linalg.eigvalsh``,
    twice per evaluation. Relative error ~1e-15, up to ~1e-8 where the largest eigenvalue is a
    double one (acos near 1): it is used only as a threshold's scale."""
    (a, b, c), (_, d, e), (_, _, f) = M.tolist()
    off = b * b + c * c + e * e
    tr3 = (a + d + f) / 3.0
    da, dd, df = a - tr3, d - tr3, f - tr3
    p2 = da * da + dd * dd + df * df + 2.0 * off
    if p2 <= 1e-300:
        return tr3  # a multiple of the identity
    p = math.sqrt(p2 / 6.0)
    # det((M - tr3 I) / p) / 2, clamped against rounding
    det = da * (dd * df - e * e) - b * (b * df - e * c) + c * (b * e - dd * c)
    r = min(1.0, max(-1.0, det / (2.0 * p * p * p)))
    return tr3 + 2.0 * p * math.cos(math.acos(r) / 3.0)


def _block_scale(L_inv: np.ndarray, b: slice) -> float:
    block = L_inv[b, b]
    lam = largest_eigenvalue_sym3(block) if block.shape == (3, 3) else float(np.linalg.eigvalsh(block)[-1])
    return max(lam, 1e-12)


def inverse_with_singularities(L_inv: np.ndarray, policy: SingularityPolicy, blocks: tuple[slice, ...]
                               ) -> tuple[np.ndarray, np.ndarray, float, int]:
    """(Lambda, P, s_min / s_max, number of attenuated directions) from Lambda^-1."""
    L_inv = 0.5 * (L_inv + L_inv.T)
    s, U = np.linalg.eigh(L_inv)  # ascending
    if not policy.enabled:
        Lam = np.linalg.pinv(L_inv, rcond=1e-15, hermitian=True)  # unhandled: inertia blows up at the singularity
        return 0.5 * (Lam + Lam.T), np.eye(s.size), float(s[0] / max(s[-1], 1e-300)), 0
    # scale per block: an eigenvector's threshold is that of the block it mostly lives in (its
    # weight in a block: the sum of its squared entries over the block's rows). One block that
    # is the whole matrix: its largest eigenvalue, which eigh has just given.
    if len(blocks) == 1 and range(*blocks[0].indices(s.size)) == range(s.size):
        scale = max(float(s[-1]), 1e-12)
    else:
        U2 = U * U
        scale = sum(_block_scale(L_inv, b) * U2[b].sum(axis=0) for b in blocks)
    w = blend(s, policy, scale)
    inv_s = np.where(w > 0.0, w / np.maximum(s, 1e-300), 0.0)
    Lam = (U * inv_s) @ U.T
    P = (U * w) @ U.T
    return 0.5 * (Lam + Lam.T), P, float(s[0] / max(s[-1], 1e-300)), int((w < 1.0 - 1e-12).sum())


class PythonQuantities:
    """Evaluates :class:`Coefficients` in numpy (the oracle of :class:`~controller.params.quantities.ModelQuantities`)."""

    def __init__(self, robot: RobotDescription, frame: str = TOOL_FRAME, policy: SingularityPolicy = SingularityPolicy()):
        self.robot = robot
        self.model = robot.model
        self.data = self.model.createData()
        self.frame = robot.frame_id(frame)
        self.n = robot.nq
        self.policy = policy
        self._eye = np.eye(self.n)
        self._lower = np.tril_indices(self.n, -1)
        self._diag = np.arange(self.n)

    # --- pieces ----------------------------------------------------------------------------------

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m, d = self.model, self.data
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacement(m, d, self.frame)
        X = d.oMf[self.frame]
        J = pin.getFrameJacobian(m, d, self.frame, LWA)
        return X.translation.copy(), X.rotation.copy(), J.copy()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """crba fills the upper triangle; the lower one is copied from it."""
        A = pin.crba(self.model, self.data, q).copy()
        A[self._lower] = A.T[self._lower]
        return A

    def b_and_h(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint-space Coriolis/centrifugal b(q, qd) (eq. 4) and h = Jdot qd of E (eq. 11)."""
        m, d = self.model, self.data
        zero = np.zeros(self.n)
        b = pin.rnea(m, d, q, qd, zero) - pin.rnea(m, d, q, zero, zero)
        pin.forwardKinematics(m, d, q, qd, zero)
        a = pin.getFrameClassicalAcceleration(m, d, self.frame, LWA)
        return b, np.concatenate([a.linear, a.angular])

    # --- evaluation ------------------------------------------------------------------------------

    def unit_products(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """b and h at every e_i and the cross terms of every pair (i, j).

        Both are bilinear in qd: ``b = C(q, qd) qd`` with pinocchio's Coriolis matrix linear in qd,
        and ``h = Jdot(q, qd) qd`` with the Jacobian's time variation linear in qd. So n evaluations
        (C(q, e_k), Jdot(q, e_k)) give everything: ``b(e_i) = C_i[:, i]`` and the pair term
        ``b(e_i + e_j) - b(e_i) - b(e_j) = C_i[:, j] + C_j[:, i]`` (the same for h)."""
        m, d, n = self.model, self.data, self.n
        Cs, Jds = np.empty((n, n, n)), np.empty((n, 6, n))  # [k]: C(q, e_k), Jdot(q, e_k)
        for k in range(n):
            Cs[k] = pin.computeCoriolisMatrix(m, d, q, self._eye[k])
            pin.computeJointJacobiansTimeVariation(m, d, q, self._eye[k])
            Jds[k] = pin.getFrameJacobianTimeVariation(m, d, self.frame, LWA)
        i, j = _pairs(n)
        k = self._diag
        # column i of b_unit is C_i[:, i]; the pair (i, j)'s column is C_i[:, j] + C_j[:, i]
        return Cs[k, :, k].T, Jds[k, :, k].T, (Cs[i, :, j] + Cs[j, :, i]).T, (Jds[i, :, j] + Jds[j, :, i]).T

    def jacobian_derivatives(self, q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
        """dJ6/dq_i by central differences (truncation error ~eps^2 ~ 1e-12)."""
        out = np.empty((self.n, 6, self.n))
        for i in range(self.n):
            e = self._eye[i] * eps
            out[i] = (self.kinematics(q + e)[2] - self.kinematics(q - e)[2]) / (2 * eps)
        return out

    def manipulability_gradient(self, q: np.ndarray, eps: float = 1e-6, floor: float = 1e-8) -> np.ndarray:
        """d log w6 / dq, w6 = sqrt(det(J6 J6^T + floor I)), by central differences of w6 itself
        (independent of the Jacobian's time variation the core differentiates with)."""
        def log_w(q: np.ndarray) -> float:
            J = self.kinematics(q)[2]
            return 0.5 * np.linalg.slogdet(J @ J.T + floor * np.eye(6))[1]
        return np.array([(log_w(q + e) - log_w(q - e)) / (2 * eps) for e in self._eye * eps])

    def evaluate(self, q: np.ndarray, derivatives: bool = True) -> Coefficients:
        """All coefficients at ``q``; ``derivatives=False`` skips dJ/dq and dg/dq (the servo's
        second-order estimator needs them, the performance analysis does not): about half the cost."""
        q = np.asarray(q, dtype=float)
        dJ = self.jacobian_derivatives(q) if derivatives else None
        b_unit, h_unit, b_pair, h_pair = self.unit_products(q)
        p, R, J6 = self.kinematics(q)
        A = self.mass_matrix(q)
        A_inv = np.linalg.inv(A)
        A_inv = 0.5 * (A_inv + A_inv.T)
        g = pin.computeGeneralizedGravity(self.model, self.data, q).copy()
        dg = pin.computeGeneralizedGravityDerivatives(self.model, self.data, q).copy() if derivatives else None
        L6, P6, smin6, sdims6 = inverse_with_singularities(J6 @ A_inv @ J6.T, self.policy, (slice(0, 3), slice(3, 6)))
        J3 = J6[:3]
        L3, P3, _, _ = inverse_with_singularities(J3 @ A_inv @ J3.T, self.policy, (slice(0, 3),))
        JtL6 = J6.T @ L6
        JtL3 = J3.T @ L3
        C6 = b_unit - JtL6 @ h_unit
        B6 = b_pair - JtL6 @ h_pair
        C3 = b_unit - JtL3 @ h_unit[:3]
        B3 = b_pair - JtL3 @ h_pair[:3]
        return Coefficients(q=q.copy(), p_WE=p, R_WE=R, J6=J6, Lambda6=L6, P6=P6, B6=B6, C6=C6, Lambda3=L3, P3=P3,
                            B3=B3, C3=C3, Bj=b_pair, Cj=b_unit, g=g, A=A, A_inv=A_inv, sigma_min6=smin6,
                            singular_dims6=sdims6, grad_log_w6=self.manipulability_gradient(q), dJ=dJ, dg=dg)


