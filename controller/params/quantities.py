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
  gives ``B3, C3``: ``b - J3^T Lambda3 h``, the whole joint-space ``b`` - not eq. 26's ``b~_r``
  (``J^T Jbar^T b - J^T Lambda_r h``), from which it differs by ``N^T b``, a null-space torque
  that leaves the task's motion unchanged and keeps ``b`` from driving the self-motion
  (docs/controller.md, the equations' table);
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
import time
from dataclasses import dataclass

import numpy as np

import opspace_core as core
from bus import messages
from bus.errors import DecodeError
from robots.core_model import core_model
from robots.description import TOOL_FRAME, RobotDescription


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
    # d log w6 / dq, w6 = sqrt(det(J6 J6^T + 1e-8 I)) (Yoshikawa's kinematic manipulability): what
    # the null-space task that keeps away from singularities climbs
    grad_log_w6: np.ndarray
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


FIELDS = [f.name for f in messages.COEFFICIENTS.fields]  # a message body's, in order (the core reads and writes them)


class ModelQuantities:
    """Evaluates :class:`Coefficients` for a robot model (the controller's own, possibly wrong) in
    the compiled core (``opspace_core``: pinocchio's C++, ~10x the numpy path's speed). The same
    equations in numpy and pinocchio's Python binding are its test oracle
    (tests/oracles/quantities.py)."""

    def __init__(self, robot: RobotDescription, frame: str = TOOL_FRAME, policy: SingularityPolicy = SingularityPolicy()):
        self.robot = robot
        self.model = robot.model
        self.n = robot.nq
        self.policy = policy
        self.core = core_model(robot)
        self.frame = self.core.frame(frame)
        self._policy = core.SingularityPolicy(policy.s_hi, policy.s_lo, policy.enabled)
        self._body: np.ndarray | None = None  # message(): the body it fills, and where its scalars go
        self._scalars: list[int] = []

    def set_payload(self, mass_kg: float, com_m=(0.0, 0.0, 0.0)) -> None:
        """The model carries a point-like payload at ``com_m`` in the tool frame (replacing the last
        one set; 0 kg: none): a configured belief (params.model_payload_kg) or what the servo
        identified (as robots/description.py's with_payload, tested equal)."""
        self.core.set_payload(self.core.frame(TOOL_FRAME), float(mass_kg), np.asarray(com_m, dtype=float))

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(p_WE, R_WE, J6)`` at ``q``."""
        return self.core.kinematics(np.asarray(q, dtype=float), self.frame)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        return self.core.mass_matrix(np.asarray(q, dtype=float))

    def message(self, q: np.ndarray, seq: int, cycle: int, t_eval_s: float, derivatives: bool = True
                ) -> tuple[bytes, float, float]:
        """The COEFFICIENTS message (bus/messages.py) of the set at ``q``, evaluated and written
        into the message in the core - the bytes ``COEFFICIENTS.encode(to_message(evaluate(q), ...))``
        makes, without the arrays in between - and the evaluation's wall and CPU time (s)."""
        if self._body is None:
            self._body = messages.COEFFICIENTS.body(self.n)
            self._scalars = [messages.COEFFICIENTS.offset(k, self.n) for k in ("seq", "cycle", "t_eval_s", "eval_time_s")]
        body = self._body
        t, cpu = time.perf_counter(), time.thread_time()
        self.core.evaluate_into(np.asarray(q, dtype=float), self.frame, self._policy, derivatives, FIELDS, body)
        wall, cpu = time.perf_counter() - t, time.thread_time() - cpu
        for at, value in zip(self._scalars, (seq, cycle, t_eval_s, wall)):
            body[at] = value
        return messages.COEFFICIENTS.encode_body(body, self.n), wall, cpu

    def evaluate(self, q: np.ndarray, derivatives: bool = True) -> Coefficients:
        """All coefficients at ``q``; ``derivatives=False`` skips dJ/dq and dg/dq (the servo's
        second-order estimator needs them, the performance analysis does not): about half the cost."""
        d = self.core.evaluate(np.asarray(q, dtype=float), self.frame, self._policy, derivatives)
        return Coefficients(q=d["q"], p_WE=d["p_WE"], R_WE=d["R_WE"], J6=d["J6"], Lambda6=d["Lambda6"], P6=d["P6"],
                            B6=d["B6"], C6=d["C6"], Lambda3=d["Lambda3"], P3=d["P3"], B3=d["B3"], C3=d["C3"],
                            Bj=d["Bj"], Cj=d["Cj"], g=d["g"], A=d["A"], A_inv=d["A_inv"], sigma_min6=d["sigma_min6"],
                            singular_dims6=d["singular_dims6"], grad_log_w6=d["grad_log_w6"], dJ=d["dJ"], dg=d["dg"])


def to_message(c: Coefficients, seq: int, cycle: int, t_eval_s: float, eval_time_s: float) -> dict:
    """The COEFFICIENTS message fields (bus/messages.py) for ``c``."""
    return {"seq": seq, "cycle": cycle, "t_eval_s": t_eval_s, "eval_time_s": eval_time_s, "q_rad": c.q,
            "p_WE_m": c.p_WE, "R_WE": c.R_WE, "J6": c.J6, "Lambda6": c.Lambda6, "P6": c.P6, "B6": c.B6, "C6": c.C6,
            "Lambda3": c.Lambda3, "P3": c.P3, "B3": c.B3, "C3": c.C3, "Bj": c.Bj, "Cj": c.Cj, "g_Nm": c.g, "A": c.A, "A_inv": c.A_inv,
            "sigma_min6": c.sigma_min6, "singular_dims6": c.singular_dims6, "grad_log_w6": c.grad_log_w6,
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
    """The coefficients of a decoded message, after :func:`check_message`."""
    check_message(d)
    return Coefficients(q=d["q_rad"], p_WE=d["p_WE_m"], R_WE=d["R_WE"], J6=d["J6"], Lambda6=d["Lambda6"], P6=d["P6"],
                        B6=d["B6"], C6=d["C6"], Lambda3=d["Lambda3"], P3=d["P3"], B3=d["B3"], C3=d["C3"], Bj=d["Bj"],
                        Cj=d["Cj"], g=d["g_Nm"],
                        A=d["A"], A_inv=d["A_inv"], sigma_min6=d["sigma_min6"], singular_dims6=int(d["singular_dims6"]),
                        grad_log_w6=d["grad_log_w6"],
                        # all zeros: not evaluated (params.derivatives; no arm has a constant Jacobian)
                        dJ=d["dJ"] if d["dJ"].any() else None, dg=d["dg"] if d["dg"].any() else None)


def check_message(d: dict) -> None:
    """The checks a decoded, finite-but-wrong coefficient message fails: ``R_WE`` a rotation,
    ``A`` and ``Lambda`` symmetric, ``A`` positive on its diagonal and ``A_inv`` its inverse.
    Raises :class:`DecodeError` naming the field."""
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
