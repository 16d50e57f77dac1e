"""The parameter evaluation level's quantities, as pure functions of q (pinocchio, no I/O).

For the operational point E (the tool frame by default), at a joint configuration q:

* ``X_WE``: the geometric model x(q), as position ``p_WE`` and rotation ``R_WE``;
* ``J6``: the basic Jacobian in world axes (linear velocity of E; angular velocity), and
  ``J3`` = its position rows, for the redundant 3-D position task;
* ``A``: the joint-space kinetic energy matrix (eq. 4, rotor inertia included), and its inverse;
* ``Lambda``: the operational-space kinetic energy matrix, ``Lambda = (J A^-1 J^T)^-1``
  (eq. 23; equal to eq. 5's ``J^-T A J^-1`` when J is square and regular);
* ``B~, C~``: the coefficients of eq. 12-13, ``b~(q, qd) = B~(q)[qd qd] + C~(q)[qd^2]``, with
  ``b~ = b - J^T Lambda h`` and ``h = Jdot qd`` (eq. 10-11). ``b~`` is exactly quadratic in qd,
  so ``C~[:, i] = b~(e_i)`` and ``B~[:, (i, j)] = b~(e_i + e_j) - b~(e_i) - b~(e_j)`` (i < j, in the
  order of eq. 13: (1,2), (1,3), ..., (n-1,n)). For the 3-D task the same with ``J3, Lambda3``
  gives eq. 26's ``B~_r, C~_r``;
* ``g``: gravity torques.

Singular configurations (sec. 6): ``Lambda^-1 = J A^-1 J^T`` is always defined; near a
singularity one of its eigenvalues ``s`` goes to zero (infinite inertia in that direction). We
write ``Lambda^-1 = U diag(s) U^T`` and use ``Lambda = U diag(w(s)/s) U^T`` and the projector
``P = U diag(w(s)) U^T`` onto the controllable subspace, where ``w`` blends smoothly from 1
(``s >= s_hi``) to 0 (``s <= s_lo``). Away from singularities this is exactly ``Lambda`` and
``P = I``; at the singularity the singular direction is dropped, ``Lambda`` stays bounded
(``|Lambda| <= 1/s_lo``), and the arm is treated as redundant in the remaining subspace. The
thresholds are relative to the largest eigenvalue of the position (resp. orientation) block, so
the mixed units of the 6-D case do not matter.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from bus.errors import DecodeError
from robots.description import TOOL_FRAME, RobotDescription

LWA = pin.LOCAL_WORLD_ALIGNED


@dataclass(frozen=True)
class SingularityPolicy:
    """Eigenvalue thresholds of Lambda^-1, relative to its largest eigenvalue."""

    s_hi: float = 2e-4
    s_lo: float = 2e-5
    enabled: bool = True  # False: the plain inverse (to show what sec. 6 avoids)


@dataclass(frozen=True)
class Coefficients:
    """Everything the servo needs from one evaluation at ``q`` (see module docstring)."""

    q: np.ndarray
    p_WE: np.ndarray
    R_WE: np.ndarray
    J6: np.ndarray
    Lambda6: np.ndarray
    P6: np.ndarray
    B6: np.ndarray
    C6: np.ndarray
    Lambda3: np.ndarray
    P3: np.ndarray
    B3: np.ndarray
    C3: np.ndarray
    Bj: np.ndarray  # joint-space b = Bj [qd qd] + Cj [qd^2] (for joint-space segments)
    Cj: np.ndarray
    g: np.ndarray
    A: np.ndarray
    A_inv: np.ndarray
    sigma_min6: float  # smallest eigenvalue of Lambda6^-1 relative to the largest
    singular_dims6: int  # directions with w(s) < 1
    dJ: np.ndarray | None = None  # dJ[i] = dJ6/dq_i (n x 6 x n), for the second-order estimator
    dg: np.ndarray | None = None  # dg/dq (n x n): g(q) = g(q_k) + dg (q - q_k) between evaluations

    @property
    def J3(self) -> np.ndarray:
        return self.J6[:3]


@functools.cache
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The (i, j), i < j, of eq. 13's [qd qd] in its order: (1,2), (1,3), ..., (n-1,n) (row-major)."""
    return np.triu_indices(n, 1)


def qd_products(qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """eq. 13: ([qd qd], [qd^2]) (the index pairs are built once per n: this runs every servo cycle)."""
    i, j = _pairs(qd.size)
    return qd[i] * qd[j], qd * qd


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


class ModelQuantities:
    """Evaluates :class:`Coefficients` for a robot model (the controller's own, possibly wrong)."""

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
                            singular_dims6=sdims6, dJ=dJ, dg=dg)


def to_message(c: Coefficients, seq: int, cycle: int, t_eval_s: float, eval_time_s: float) -> dict:
    """The COEFFICIENTS message fields (bus/messages.py) for ``c``."""
    return {"seq": seq, "cycle": cycle, "t_eval_s": t_eval_s, "eval_time_s": eval_time_s, "q_rad": c.q,
            "p_WE_m": c.p_WE, "R_WE": c.R_WE, "J6": c.J6, "Lambda6": c.Lambda6, "P6": c.P6, "B6": c.B6, "C6": c.C6,
            "Lambda3": c.Lambda3, "P3": c.P3, "B3": c.B3, "C3": c.C3, "Bj": c.Bj, "Cj": c.Cj, "g_Nm": c.g, "A": c.A, "A_inv": c.A_inv,
            "sigma_min6": c.sigma_min6, "singular_dims6": c.singular_dims6,
            "dJ": c.dJ if c.dJ is not None else np.zeros((c.q.size, 6, c.q.size)),
            "dg": c.dg if c.dg is not None else np.zeros((c.q.size, c.q.size))}


def _symmetric(name: str, M: np.ndarray, rel: float = 1e-6) -> None:
    # M - M^T is antisymmetric to the bit (IEEE subtraction is sign-symmetric), so its largest
    # entry is its largest magnitude: one reduction fewer than abs().max()
    if (M - M.T).max() > rel * max(1.0, -M.min(), M.max()):
        raise DecodeError(f"CFS1.{name}", "is not symmetric")


_EYE: dict[int, np.ndarray] = {}


def _eye(n: int) -> np.ndarray:
    eye = _EYE.get(n)
    if eye is None:
        eye = _EYE[n] = np.eye(n)
    return eye


def _is_rotation(R: np.ndarray, tol: float = 1e-6) -> bool:
    """R^T R = I within ``tol`` and det R > 0, in floats: numpy's ``det`` and ``eye`` took ~35 us of
    the ~100 us a servo spent on each coefficient set it took in (in the slack after a SYNC)."""
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    cols = ((a, d, g), (b, e, h), (c, f, i))
    for j, u in enumerate(cols):
        for k in range(j, 3):
            v = cols[k]
            if abs(u[0] * v[0] + u[1] * v[1] + u[2] * v[2] - (1.0 if j == k else 0.0)) > tol:
                return False
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) >= 0.0


def from_message(d: dict) -> Coefficients:
    """The coefficients of a decoded message, after the checks a finite-but-wrong message fails:
    ``R_WE`` a rotation, ``A`` and ``Lambda`` symmetric, ``A`` positive on its diagonal and
    ``A_inv`` its inverse. Raises :class:`DecodeError` naming the field (cost: ~45 us here)."""
    if not _is_rotation(d["R_WE"]):
        raise DecodeError("CFS1.R_WE", "is not a rotation matrix")
    A = d["A"]
    _symmetric("A", A)
    if A.diagonal().min() <= 0:
        raise DecodeError("CFS1.A", "has a non-positive diagonal entry (not a kinetic energy matrix)")
    if np.abs(A @ d["A_inv"] - _eye(A.shape[0])).max() > 1e-6:
        raise DecodeError("CFS1.A_inv", "is not the inverse of A")
    _symmetric("Lambda6", d["Lambda6"])
    _symmetric("Lambda3", d["Lambda3"])
    return Coefficients(q=d["q_rad"], p_WE=d["p_WE_m"], R_WE=d["R_WE"], J6=d["J6"], Lambda6=d["Lambda6"], P6=d["P6"],
                        B6=d["B6"], C6=d["C6"], Lambda3=d["Lambda3"], P3=d["P3"], B3=d["B3"], C3=d["C3"], Bj=d["Bj"],
                        Cj=d["Cj"], g=d["g_Nm"],
                        A=d["A"], A_inv=d["A_inv"], sigma_min6=d["sigma_min6"], singular_dims6=int(d["singular_dims6"]),
                        # all zeros: not evaluated (params.derivatives; no arm has a constant Jacobian)
                        dJ=d["dJ"] if d["dJ"].any() else None, dg=d["dg"] if d["dg"].any() else None)
