"""End-effector acceleration performance at one configuration (paper sec. 7-8, eq. 37-49).

Inputs: the controller's own :class:`~controller.params.quantities.ModelQuantities` (so J, A,
g and the task's B~, C~ are those the servo uses, not a second implementation), the actuator
bounds, and the task space. Outputs, per configuration q:

* ``E = J A^-1`` (eq. 37; equal to ``[J^T Lambda]^-1`` for a non-redundant arm, and the matrix of
  ``xdd = E (Gamma - b~ - g)`` for a redundant one);
* ``gamma0`` (eq. 40) and ``gammav`` (eq. 46-47), the joint force amplitudes available for
  acceleration at zero and at the maximum operating joint velocity, ``N0 = diag(gamma0)``,
  ``Nv = diag(gammav)``;
* ``E0 = W E N0``, ``Ev = W E Nv`` (eq. 45, 49) and the radii of the largest balls inscribed in
  ``D_a0 = E0 D_f`` and ``D_av = Ev D_f`` (the isotropic accelerations), ``||E0||``, ``kappa(E0)``
  and the same at velocity; Yoshikawa's measure of ``E`` beside them;
* ``f0``, the isotropic force the tool can apply at rest (eq. 35, ``F = J^-T (Gamma - g)``, with
  the same available amplitudes ``gamma0``; :func:`~tools.analysis.geometry.isotropic_force`).

Two cases the paper's formulas leave open, taken here as physically meaningful: when a bound
interval no longer contains the gravity (plus centrifugal) load - the actuator cannot even hold
the arm - the available amplitude is 0, not the ``|.|`` of a negative margin; the same when the
worst-case Coriolis term ``nu_i`` exceeds the margin ``|sigma_i|`` (eq. 46 would return
``nu_i - |sigma_i| > 0``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from controller.params.quantities import ModelQuantities
from tools.analysis.geometry import inscribed_radius, isotropic_force, norm_and_condition, yoshikawa_measure


VelocityTerms = Literal["paper", "box"]


@dataclass(frozen=True)
class Actuators:
    """Joint torque bounds at zero velocity and at the maximum operating joint velocity qd_max."""

    tau0_min_Nm: np.ndarray
    tau0_max_Nm: np.ndarray
    tauv_min_Nm: np.ndarray
    tauv_max_Nm: np.ndarray
    qd_max_rad_s: np.ndarray

    @classmethod
    def symmetric(cls, peak_Nm, at_velocity: float | np.ndarray = 0.7, qd_max_rad_s: float | np.ndarray = 2.0
                  ) -> "Actuators":
        """Symmetric peak torques; at ``qd_max`` the bounds drop to ``at_velocity`` of them (sec. 10)."""
        peak = np.asarray(peak_Nm, dtype=float)
        v = peak * at_velocity
        return cls(-peak, peak.copy(), -v, v, np.broadcast_to(np.asarray(qd_max_rad_s, dtype=float), peak.shape).copy())


@dataclass(frozen=True)
class TaskSpace:
    """Rows of the basic Jacobian (0-2 linear, 3-5 angular, world axes) and eq. 43's weight w.

    A position task (rows within 0-2) uses the controller's 3-D position coefficients (B3, C3:
    eq. 26); a planar arm's plane is a subset of those rows and the row normal to the plane is
    identically zero, which the position task's Lambda treats as a singular direction and drops,
    so B3, C3 are exactly the planar task's. The 6-D task (all rows) uses B6, C6."""

    rows: tuple[int, ...] = (0, 1, 2)
    w: float = 1.0
    name: str = "position"

    def __post_init__(self) -> None:
        if not (set(self.rows) <= {0, 1, 2} or tuple(self.rows) == tuple(range(6))):
            raise ValueError(f"task rows {self.rows}: a subset of the position rows 0-2, or all six")

    @property
    def is_position(self) -> bool:
        return set(self.rows) <= {0, 1, 2}

    @property
    def weights(self) -> np.ndarray:
        return np.array([1.0 if r < 3 else self.w for r in self.rows])


POSITION = TaskSpace()
PLANAR_XZ = TaskSpace((0, 2), name="planar x-z")


def available_at_rest(g: np.ndarray, act: Actuators) -> np.ndarray:
    """eq. 40: gamma0_i = min(|tau0_min_i - g_i|, |tau0_max_i - g_i|), 0 if g_i is out of bounds."""
    lo, hi = act.tau0_min_Nm - g, act.tau0_max_Nm - g
    return np.where((lo < 0) & (hi > 0), np.minimum(-lo, hi), 0.0)


def available_at_speed(g: np.ndarray, B: np.ndarray, C: np.ndarray, act: Actuators,
                       velocity_terms: VelocityTerms = "paper") -> np.ndarray:
    """eq. 46-47 with sigma = tauv - g - C~[qd_max^2] and nu = |B~| [qd_max qd_max].

    ``velocity_terms="box"`` (a sensitivity variant): the worst case over every velocity with
    ``|qd_i| <= qd_max_i`` rather than at ``qd_max`` itself - the centrifugal term then ranges
    over ``[sum_j min(0, C~_ij) qd_j^2, sum_j max(0, C~_ij) qd_j^2]`` and each bound takes its
    worst end; the Coriolis term is worst at the corners, as in eq. 47."""
    qd = act.qd_max_rad_s
    i, j = np.triu_indices(qd.size, 1)
    nu = np.abs(B) @ (qd[i] * qd[j])
    if velocity_terms == "paper":
        c_lo = c_hi = C @ (qd * qd)
    else:
        c_lo, c_hi = np.minimum(C, 0.0) @ (qd * qd), np.maximum(C, 0.0) @ (qd * qd)
    up = act.tauv_max_Nm - g - c_hi  # room to accelerate in + (worst centrifugal load)
    down = g + c_lo - act.tauv_min_Nm  # room in -
    return np.where((up > 0) & (down > 0), np.maximum(np.minimum(up, down) - nu, 0.0), 0.0)


@dataclass(frozen=True)
class PointPerformance:
    q: np.ndarray
    E: np.ndarray
    gamma0: np.ndarray
    gammav: np.ndarray
    E0: np.ndarray
    Ev: np.ndarray
    a0: float  # isotropic acceleration at zero velocity (inscribed radius of D_a0)
    av: float  # ... at the maximum operating velocity
    norm0: float
    kappa0: float
    normv: float
    kappav: float
    yoshikawa: float
    f0: float  # isotropic applied force at zero velocity (eq. 35), N


def evaluate(mq: ModelQuantities, q: np.ndarray, act: Actuators, task: TaskSpace = POSITION,
             velocity_terms: VelocityTerms = "paper") -> PointPerformance:
    c = mq.evaluate(q, derivatives=False)
    rows = list(task.rows)
    E = c.J6[rows] @ c.A_inv
    B, C = (c.B3, c.C3) if task.is_position else (c.B6, c.C6)
    gamma0 = available_at_rest(c.g, act)
    gammav = available_at_speed(c.g, B, C, act, velocity_terms)
    WE = task.weights[:, None] * E
    E0, Ev = WE * gamma0, WE * gammav
    n0, k0 = norm_and_condition(E0)
    nv, kv = norm_and_condition(Ev)
    return PointPerformance(q=np.asarray(q, dtype=float).copy(), E=E, gamma0=gamma0, gammav=gammav, E0=E0, Ev=Ev,
                            a0=inscribed_radius(E0), av=inscribed_radius(Ev), norm0=n0, kappa0=k0, normv=nv,
                            kappav=kv, yoshikawa=yoshikawa_measure(E), f0=isotropic_force(c.J6[rows], gamma0))
