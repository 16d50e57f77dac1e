"""Active force control (sec. 4 of the seed): the force-controlled direction of a task (no I/O).

A force task names ``f_d``, the force the tool applies to its environment (world axes, at the
tool point). Its direction ``n = f_d / |f_d|`` is ``z_f`` of the paper's frame ``R_f``. The
position stays under motion control in the plane orthogonal to ``n`` (``Sigma_f = diag(1, 1, 0)``)
and the orientation about all three axes (``Sigma_r = I``), so (eq. 15, 18)::

    Omega  = blockdiag(I - n n^T, I)        Omega~ = blockdiag(n n^T, 0)

(the rotation ``S_f`` drops out: ``S_f^T Sigma_f S_f`` depends only on ``n``). An *aligning* task
(``align``: a flat tool face pressed on a surface) also controls the moments about the two axes
orthogonal to ``n``, to zero - the paper's free rotations with zero controlled torque, ``Sigma_r``
keeping only the rotation about ``n`` under motion control - once in contact::

    Omega  = blockdiag(I - n n^T, n n^T)    Omega~ = blockdiag(n n^T, I - n n^T)

so the face turns until it lies flush, whatever the orientation it met the surface with (before
the contact the orientation is fully under motion control: there is nothing to align with).

A *complying* task (``comply``: an insertion) sets the translations across ``n`` free as well,
with zero controlled force - the paper's ``Sigma_f`` with the diagonal elements of free motions
zero, here ``Sigma_f = 0``: ``Omega`` loses its translation block, ``Omega~`` has ``I`` there -
once a contact was made, and from then on also while approaching again (a peg that a chamfer
guided over its hole drops in, and its walls guide it further down). With a *free axis* ``a``
(across ``n``) only that translation is free: ``Sigma_f = diag(1, 0, 0)`` in the frame
``(n x a, a, n)``, ``Omega``'s translation block ``I - n n^T - a a^T``, ``Omega~``'s
``n n^T + a a^T`` - a force along ``n``, zero force along ``a``, position along the third axis.

These are the selections of eq. 14-19 this servo runs: force along one axis ``n``; across it
position or zero force per axis; the rotations under position control, or the two across ``n``
under moment control (aligning) to a desired moment ``m_d`` (zero: the face lies flush).

Per cycle, from the wrist sensor's last whole sample (the applied wrench about the tool point,
:func:`applied_wrench_W`), a :class:`ForceControl` is in one of three phases:

* ``APPROACH`` - no contact yet (``f . n < contact_N``): ``F_a* = 0`` and the velocity term of
  eq. 17 becomes a guarded move, ``F_s* = -kvf (xdot - v_a n)``: the tool moves along ``n`` at
  ``approach_speed`` and meets the surface at that speed, whatever the distance to it - up to
  ``approach_limit_m``; beyond it :attr:`ForceControl.no_contact` is set (the servo faults: the
  surface is not where the task said);
* ``RAMP`` - in contact: the force reference goes from the force felt at contact to ``f_d``
  (a smoothstep over ``ramp_s``);
* ``REGULATE`` - the reference is ``f_d``.

In contact, a normal force that drops below half of ``contact_N`` switches to the approach's
guarded move at once (the force law would push into nothing: an edge, a hole); it counts as a
lost contact only if the force stays away ``loss_s``, and the force law resumes if it returns.

In contact ``F_s* = -kvf xdot`` and, along ``n``,

    F_a* = f_ref + kpf (f_ref - f) + kif * integral(f_ref - f) dt

(the paper's force servo of Figure 1 with proportional feedback of the sensed force, and an
integral for what the model leaves out); aligning, about the axes orthogonal to ``n``, with
``m_t = (I - n n^T) m`` the applied moment there and ``e = m_t - m_d``,

    M_a* = m_d - kpm e - kim * integral(e) dt,

and the velocity term damps the tangential rotation towards ``w_a = -kam e`` (at most
``max_align_speed``) instead of zero; complying, across ``n`` (or along the free axis),
``F_a* = -kpf f_t`` and the velocity reference ``v_c = -kac f_t`` (at most
``max_comply_speed``), ``f_t`` the applied force there - the aligning counterpart of the
approach's guarded move:
turning the tool about its tip moves the whole arm, and the joints' Coulomb friction (7-27 N m
on the PUMA's first three) holds it against a moment of a few tenths of a N m unless the
servo's friction feedforward knows which way the joints are meant to go (without it the face
crept 0.4 deg/s on examples/align.toml). With the face's rotational stiffness ``K`` the tilt
decays with the time constant ``1 / (kam K)``.

The integrals run only while regulating - during a ramp the error is the loop's lag, and
integrating it overshoots the force at the ramp's end - are clamped (``integral_limit_N``,
``integral_limit_Nm``), kept across force segments along the same direction (what the model
misses does not change with the force asked) and start from zero at each contact. After the
servo's safe hold (a joint-space hold that lets the force drift) the reference ramps again from
the force measured then. The contact is lost when ``f . n`` stays below half of ``contact_N``
for ``loss_s``: back to ``APPROACH``, counted in :attr:`ForceControl.contacts_lost`.

Before its first sample (a sensor that has not answered) the caller must not call :meth:`step`:
the servo faults instead (a force computed from no measurement).
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass

import numpy as np

from bus import codec
from tests.oracles.servo.law import TaskMatrices, log_so3, skew


from controller.servo.force import ForcePhase, ForceSpec  # noqa: E402,F401


@dataclass(frozen=True)
class ForceGains:
    """From the servo's configuration (``servo.gains.kpf``/``kif``, ``servo.force_integral_limit_N``,
    ``servo.contact_loss_s``; the servo loop builds it)."""

    kpf: float  # proportional force feedback (dimensionless)
    kif: float  # integral of the force error (1/s)
    integral_limit_N: float  # |kif * integral| at most this
    loss_s: float  # below contact_N / 2 this long: the contact is lost
    kpm: float = 0.0  # aligning tasks: proportional moment feedback (dimensionless)
    kim: float = 0.0  # aligning tasks: integral of the moment (1/s)
    integral_limit_Nm: float = 0.0  # |kim * integral| at most this, per axis
    kam: float = 0.0  # aligning tasks: rotation velocity reference per N m of moment (rad/s / N m)
    max_align_speed_rad_s: float = 0.0
    kac: float = 0.0  # complying tasks: velocity reference per N of force across n (m/s / N)
    max_comply_speed_m_s: float = 0.0


def force_task_matrices(n: np.ndarray, align: bool = False, comply: bool = False,
                        free_axis: np.ndarray | None = None) -> TaskMatrices:
    """Omega and Omega~ (eq. 15, 18) for force control along the unit vector ``n``, motion in
    the plane orthogonal to it (``comply``: free, zero controlled force), and orientation control
    about all axes - or, ``align``, only about ``n``, the moments about the other two being
    controlled."""
    nn = np.outer(n, n)
    omega = np.eye(6)
    omega[:3, :3] -= nn
    omega_t = np.zeros((6, 6))
    omega_t[:3, :3] = nn
    if comply:
        omega[:3, :3] = 0.0
        omega_t[:3, :3] = np.eye(3)
    elif free_axis is not None:  # one tangent free: Sigma_f = diag(1, 0, 0) in the frame (position, free, n)
        aa = np.outer(free_axis, free_axis)
        omega[:3, :3] -= aa
        omega_t[:3, :3] += aa
    if align:
        omega[3:, 3:] = nn
        omega_t[3:, 3:] = np.eye(3) - nn
    return TaskMatrices(omega, omega_t)


def applied_force_W(wrench_S: np.ndarray, R_WS: np.ndarray) -> np.ndarray:
    """The force the tool applies to its environment, world axes: the sensor measures what the
    environment exerts on the tool (through the rigid tool), ``F_S``; the tool applies ``-F``."""
    return -(R_WS @ wrench_S[:3])


def applied_moment_W(wrench_S: np.ndarray, R_WS: np.ndarray, r_TS_W: np.ndarray) -> np.ndarray:
    """The moment the tool applies to its environment about the tool point, world axes.
    ``r_TS_W``: from the tool point to the sensor's origin. The sensor's moment about its own
    origin is the environment's moment about the tool point plus ``(p_T - p_S) x f``."""
    f = R_WS @ wrench_S[:3]
    return -(R_WS @ wrench_S[3:] + skew(r_TS_W) @ f)


def smoothstep(u: float) -> float:
    u = min(1.0, max(0.0, u))
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True)
class ForceCommand:
    """One cycle's force-control terms for :func:`controller.servo.law.unified_torque`."""

    f_a: np.ndarray  # F_a*, 6-vector (Omega~ selects the force direction, and aligning the moment axes)
    xdot_f_des: np.ndarray  # the velocity F_s* damps towards, 6-vector (the approach's, or an alignment's)
    f_ref_W: np.ndarray  # the force reference of this cycle, world axes (3)
    phase: ForcePhase


class ForceControl:
    """The state of the force-controlled direction across cycles (and across consecutive force
    segments along the same direction: a press, then a slide, stay in contact)."""

    def __init__(self, spec: ForceSpec, gains: ForceGains) -> None:
        self.spec = spec
        self.gains = gains
        self._set_matrices(spec)
        self.engaged = False  # a contact was made (complying: the translations stay free after)
        self.phase = ForcePhase.APPROACH
        self.t_phase = 0.0  # time in the current phase
        self.f_contact = 0.0  # the normal force felt when the contact was made
        self.integral = 0.0  # of the normal force error, N s
        self.integral_m = np.zeros(3)  # aligning: of the moment about the axes orthogonal to n, N m s
        self.below_s = 0.0  # time the normal force has been below contact_N / 2 (in contact)
        self.contacts_lost = 0
        self.contacts_made = 0
        self.approach_from: float | None = None  # p . n where the current approach began
        self.no_contact = False  # an approach went beyond approach_limit_m
        self._ramp_from_next = False  # ramp_from_measured: take f_contact from the next sample

    def _set_matrices(self, spec: ForceSpec) -> None:
        n = spec.n
        a = spec.free_axis_W
        self._free = force_task_matrices(n)  # the first approach, and tasks that neither align nor comply
        self._contact = force_task_matrices(n, spec.align, spec.comply, a) if spec.align or spec.complies else self._free
        self._reapproach = force_task_matrices(n, comply=spec.comply, free_axis=a) if spec.complies else self._free

    @property
    def tm(self) -> TaskMatrices:
        """Omega and Omega~ of this cycle: an aligning or complying task's once in contact (a
        complying one keeps its translations free while approaching again)."""
        if self.phase != ForcePhase.APPROACH:
            return self._contact
        return self._reapproach if self.engaged else self._free

    def retarget(self, spec: ForceSpec) -> None:
        """The next force segment along the same direction: keep the contact, and ramp from the
        present reference to its force (no ramp if it asks the same force). A segment that starts or
        stops aligning starts the moment integral afresh."""
        if self.phase != ForcePhase.APPROACH and float(np.linalg.norm(spec.f_d_W - self.spec.f_d_W)) > 1e-9:
            self.f_contact = self.reference()
            self.phase, self.t_phase = ForcePhase.RAMP, 0.0
        if spec.align != self.spec.align:
            self.integral_m = np.zeros(3)
        if (spec.align, spec.comply) != (self.spec.align, self.spec.comply) or \
                not _same_axis(spec.free_axis_W, self.spec.free_axis_W):
            self._set_matrices(spec)
        self.spec = spec

    def ramp_from_measured(self) -> None:
        """After the servo's safe hold (a joint-space hold, no force control): in contact, ramp
        again from the force the next sample shows, not from where the reference was."""
        if self.phase != ForcePhase.APPROACH:
            self.phase, self.t_phase, self._ramp_from_next = ForcePhase.RAMP, 0.0, True

    def reference(self) -> float:
        """The normal force reference (N) of the current phase."""
        f_d = float(np.linalg.norm(self.spec.f_d_W))
        if self.phase == ForcePhase.APPROACH:
            return 0.0
        if self.phase == ForcePhase.RAMP:
            ramp = self.spec.ramp_s
            s = smoothstep(self.t_phase / ramp) if ramp > 0 else 1.0
            return self.f_contact + s * (f_d - self.f_contact)
        return f_d

    def step(self, f_applied_W: np.ndarray, p_W: np.ndarray, dt: float,
             m_applied_W: np.ndarray | None = None) -> ForceCommand:
        """One cycle: ``f_applied_W`` (and, aligning, ``m_applied_W`` about the tool point) from
        the sensor's last sample, ``p_W`` the tool's position, ``dt`` since the last step."""
        spec, g = self.spec, self.gains
        if spec.align and m_applied_W is None:
            raise ValueError("an aligning force task needs the applied moment")
        n = spec.n
        f_n = float(f_applied_W @ n)
        self.t_phase += dt
        if self.phase == ForcePhase.APPROACH:
            along = float(p_W @ n)
            if self.approach_from is None:
                self.approach_from = along
            if f_n >= spec.contact_N:
                self.phase, self.t_phase = ForcePhase.RAMP, 0.0
                self.f_contact, self.integral, self.below_s = f_n, 0.0, 0.0
                self.integral_m = np.zeros(3)
                self.contacts_made += 1
                self.engaged = True
                self.approach_from = None
            elif along - self.approach_from > spec.approach_limit_m:
                self.no_contact = True
        else:
            if self._ramp_from_next:
                self.f_contact, self._ramp_from_next = f_n, False
            self.below_s = self.below_s + dt if f_n < 0.5 * spec.contact_N else 0.0
            if self.below_s >= g.loss_s:
                self.phase, self.t_phase, self.integral = ForcePhase.APPROACH, 0.0, 0.0
                self.contacts_lost += 1
            elif self.phase == ForcePhase.RAMP and self.t_phase >= spec.ramp_s:
                self.phase, self.t_phase = ForcePhase.REGULATE, 0.0
        f_a, xdot = np.zeros(6), np.zeros(6)
        if self.phase == ForcePhase.APPROACH or self.below_s > 0.0:
            # approaching - or the force has just vanished (an edge, a hole, a surface giving way):
            # a guarded move at once, never the force law pushing into nothing for loss_s; the
            # contact counts as lost only if the force stays away that long
            f_ref = 0.0 if self.phase == ForcePhase.APPROACH else self.reference()
            xdot[:3] = spec.approach_speed_m_s * n
        else:
            f_ref = self.reference()
            err = f_ref - f_n
            if g.kif > 0.0 and self.phase == ForcePhase.REGULATE:
                lim = g.integral_limit_N / g.kif
                self.integral = min(lim, max(-lim, self.integral + err * dt))
            f_a[:3] = (f_ref + g.kpf * err + g.kif * self.integral) * n
            if spec.align:
                m_d = np.zeros(3) if spec.m_d_W is None else spec.m_d_W
                e = (m_applied_W - float(m_applied_W @ n) * n) - m_d
                if g.kim > 0.0 and self.phase == ForcePhase.REGULATE:
                    lim = g.integral_limit_Nm / g.kim
                    self.integral_m = np.clip(self.integral_m + e * dt, -lim, lim)
                f_a[3:] = m_d - g.kpm * e - g.kim * self.integral_m
                xdot[3:] = _at_most(-g.kam * e, g.max_align_speed_rad_s)
        if spec.complies and self.engaged:
            a = spec.free_axis_W
            f_t = f_applied_W - f_n * n if spec.comply else float(f_applied_W @ a) * a
            f_a[:3] -= g.kpf * f_t
            xdot[:3] += _at_most(-g.kac * f_t, g.max_comply_speed_m_s)
        return ForceCommand(f_a, xdot, f_ref * n, self.phase)


def _same_axis(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and bool(np.array_equal(a, b)))


def _at_most(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` scaled down to the norm ``limit`` if longer."""
    norm = float(np.linalg.norm(v))
    return v * (limit / norm) if norm > limit else v


# --- a force task's declared rules (the servo faults on the reason returned) ----------------------

def sensor_fault(silent_cycles: int, period_s: float, silence_limit_s: float, wrench_S: np.ndarray,
                 status: int) -> str | None:
    """The wrist sensor cannot serve a force task: silent for longer than ``silence_limit_s``
    (its last sample is held until then, and counted), a sample that is not finite, or a sensor
    saying it is saturated or faulty (``codec.FT_STATUS_*``)."""
    if silent_cycles * period_s > silence_limit_s or not np.isfinite(wrench_S).all():
        return (f"force task: no F/T sample for {silent_cycles} cycles "
                f"(more than servo.ft_silence_fault_s = {silence_limit_s} s)")
    if status & (codec.FT_STATUS_SATURATED | codec.FT_STATUS_FAULT):
        return f"force task: the F/T sensor reports status 0x{status:04X} (saturated or faulty)"
    return None


def compliance_fault(name: str, p_W: np.ndarray, p_ref_W: np.ndarray, n: np.ndarray, limit_m: float) -> str | None:
    """A complying task let the tool move farther than ``limit_m`` across its force ``n`` from
    the reference (the insertion found no hole where it should be)."""
    d = p_W - p_ref_W
    across = float(np.linalg.norm(d - float(d @ n) * n))
    if across <= limit_m:
        return None
    return (f"force task {name}: complying moved the tool {1e3 * across:.1f} mm across the force from its "
            f"reference (more than servo.max_comply_m = {1e3 * limit_m:.1f} mm)")


def alignment_fault(name: str, R_WE: np.ndarray, R_ref_WE: np.ndarray, limit_deg: float) -> str | None:
    """An aligning task turned the tool farther than ``limit_deg`` from its reference orientation
    (the surface is not the one the task expects)."""
    turned = math.degrees(float(np.linalg.norm(log_so3(R_WE @ R_ref_WE.T))))
    if turned <= limit_deg:
        return None
    return (f"force task {name}: aligning turned the tool {turned:.1f} deg from its reference "
            f"orientation (more than servo.max_align_angle_deg = {limit_deg})")
