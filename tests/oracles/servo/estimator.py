"""State estimation at the servo level (pure, no I/O).

Joint state: the drives report motor encoder increments at each SYNC. ``q = inc / k`` with
``k = G cpr / 2 pi`` (signed, from the drive's SDO configuration). The velocity comes from a
second-order tracking observer per joint, driven by the model's acceleration::

    a = A^-1 (tau_applied - b(q, qd) - g - tau_friction(qd))       (from the coefficients)
    x_pred = x + dt v + dt^2 a / 2 ;  v_pred = v + dt a
    e = q_meas - x_pred ;  x = x_pred + alpha e ;  v = v_pred + (beta / dt) e

with ``alpha = 2 zeta w dt``, ``beta = (w dt)^2``, zeta = 1 and ``w = 2 pi velocity_filter_hz``.
Without the acceleration input this is a "type 2" loop, lag-free at constant velocity but lagging
by about ``2 zeta a / w`` under an acceleration ``a`` (which the velocity gain would turn into a
tracking error); with it, only the model's error is left to the loop. ``tau_applied`` is the
torque acting over the last period: in cyclic synchronous torque mode the command of cycle k-2.
A frame that did not arrive leaves the observer predicting (``q = x_pred``), and is counted; the
joint's next velocity correction is capped at the gain the loop has for the whole time since its
last sample (``beta / dt`` above, with that time for ``dt``).
A frame that arrives after the cycle's feedback deadline is not lost: it is the sample of the
previous SYNC, so the next cycle first applies it to the state at that SYNC (the correction the
observer would have made had it been on time, one cycle later) and then predicts on. Without
this, a joint whose frames run late for many cycles drifts open loop and snaps back when a frame
is in time again, and the velocity gain turns the snap into a spike (seen at 1 kHz on an
overloaded machine: a 10 rad/s velocity estimate on a wrist holding still).

Operational position estimator (sec. 3 of the paper): between coefficient updates evaluated at
``q_k``, ``p = p(q_k) + J_v(q_k) (q - q_k)`` and ``R = exp(J_w(q_k) (q - q_k)) R(q_k)``, and
``xdot = J(q_k) qd``; so the servo needs no geometric model of its own.

``second_order`` (an option beyond the paper) also uses ``dJ/dq`` from the parameter level:
``J(q) = J_k + sum_i dJ_i dq_i`` and ``x = x_k + J_k dq + 1/2 (sum_i dJ_i dq_i) dq``. The
first-order velocity ``J(q_k) qd`` is wrong to first order in ``dq``; at high speed, with
coefficients 10-20 cycles old, the velocity gain turns that into a tracking error (see
docs/controller.md for the measured figures).
"""

from __future__ import annotations

import math

import numpy as np

from controller.params.quantities import Coefficients, qd_products
from tests.oracles.servo.law import exp_so3


class JointObserver:
    def __init__(self, n: int, dt: float, bandwidth_hz: float) -> None:
        self.w = 2 * math.pi * bandwidth_hz
        self.dt = dt
        self.x = np.zeros(n)
        self.v = np.zeros(n)
        self.initialised = False
        # per joint, the time from the last sample applied to the state's time (0: the state's own
        # sample was applied; > 0: the joint was only predicted since, for this long)
        self.since_s = np.zeros(n)
        self._fresh = True  # every joint's last sample applied: ``since_s`` is all zero
        self._last_dt = dt
        # the corrections' errors, sample - prediction, with the interval each joint was predicted
        # over (for the encoder-jump rule, tests/oracles/servo/watch.py): the last on-time sample's,
        # and the late samples' applied since :meth:`take_late_errors`
        self.error_rad = np.zeros(n)
        self.error_over_s: np.ndarray | float = dt
        self._late_errors: list[tuple[np.ndarray, np.ndarray]] = []

    def correct_late(self, late_q: np.ndarray | None, late_valid: np.ndarray | None) -> None:
        """Apply frames of the last sample that came after its deadline, to the state at that
        sample, for the joints that were only predicted then. Not initialised yet: a whole late
        sample initialises it (at rest, as :meth:`update` does from a whole sample on time)."""
        if late_q is None or late_valid is None:
            return
        if not self.initialised:
            if late_valid.all():
                self.x[:] = late_q
                self.initialised = True
                self.since_s[:] = 0.0
                self._fresh = True
            return
        use = late_valid & (self.since_s > 0.0)
        if use.any():
            dt = self._last_dt
            alpha, beta = self._gains(dt)
            e = np.where(use, late_q - self.x, 0.0)
            self._late_errors.append((e, self.since_s))
            self.x = self.x + alpha * e
            self.v = self.v + self._velocity_gain(beta / dt, self.since_s) * e
            self.since_s = np.where(use, 0.0, self.since_s)  # corrected once: as if the frame had been on time
            self._fresh = not self.since_s.any()

    def take_late_errors(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The late samples' (error, interval) applied since the last call (usually none: then
        the same empty list, nothing allocated in the cycle)."""
        out = self._late_errors
        if out:
            self._late_errors = []
        return out

    def predict(self, accel: np.ndarray | None = None, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The state ``dt`` after the last sample, without committing it (pipelined servo: the law
        runs on this before the sample arrives; :meth:`update` then predicts the same way)."""
        if not self.initialised:
            return self.x.copy(), self.v.copy()
        dt = self.dt if dt is None else dt
        a = accel if accel is not None else 0.0
        return self.x + dt * self.v + 0.5 * dt * dt * a, self.v + dt * a

    def _gains(self, dt: float) -> tuple[float, float]:
        wdt = self.w * dt
        return min(0.95, 2.0 * wdt), min(0.9, wdt * wdt)

    def _velocity_gain(self, one_step: float, T: np.ndarray) -> np.ndarray:
        """The velocity gain for errors that grew over ``T`` (per joint, s): one step's
        ``beta / dt``, but never above what the loop is designed for at that interval,
        ``min(0.9, (w T)^2) / T``. A joint predicted over n steps carries n steps' error; one
        step's gain turns it into n times the velocity correction, which past ``0.9 / T`` makes
        the loop unstable. The cap binds only then: at 250 Hz with the gains at their clamps for
        any gap, at 1 kHz (50 Hz bandwidth) for gaps over 9 cycles; elsewhere the gain is one
        step's, as it always was."""
        return np.minimum(one_step, np.minimum(0.9 / np.maximum(T, 1e-12), self.w * self.w * T))

    def update(self, q_meas: np.ndarray, valid: np.ndarray, accel: np.ndarray | None = None,
               dt: float | None = None, late_q: np.ndarray | None = None,
               late_valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One sample; ``valid[j]`` False means joint j's frame is missing (predict only);
        ``accel`` the model's joint acceleration over the last period, if known; ``dt`` the time
        since the last sample (real time: a skipped deadline makes it longer than the period).
        ``late_q``/``late_valid``: frames of the previous sample that arrived after its deadline;
        used for the joints that were predicted then, before this sample's prediction.

        A joint heard only every few cycles (an overloaded emulator answering late) carries the
        error of all the steps it was predicted over: its velocity gain is capped for that
        interval (:meth:`_velocity_gain`). Uncapped, at 250 Hz with the gains at their clamps, a
        wrist joint heard every fourth cycle had its estimate swing with a growing amplitude, x3
        a sample, to 1e13 rad/s (the servo faulted on it at rest)."""
        if not self.initialised:
            # from a whole sample, at rest (before the drives are enabled); a joint whose frame
            # came after the deadline of the last SYNC counts with it: a pipelined servo whose
            # drives always answer after its feedback deadline would otherwise never start
            if late_q is not None and late_valid is not None:
                q_meas = np.where(valid, q_meas, late_q)
                valid = valid | late_valid
            self.x[:] = q_meas
            self.initialised = bool(valid.all())
            return self.x.copy(), self.v.copy()
        self.correct_late(late_q, late_valid)
        dt = self.dt if dt is None else dt
        alpha, beta = self._gains(dt)
        x_pred, v_pred = self.predict(accel, dt)
        whole = bool(valid.all())  # the usual case: the same arithmetic without the masks
        e = q_meas - x_pred if whole else np.where(valid, q_meas - x_pred, 0.0)
        self.error_rad = e
        self.x = x_pred + alpha * e
        if self._fresh:  # every joint's last sample applied: one step's gain for all
            self.v = v_pred + (beta / dt) * e
            since = None if whole else np.where(valid, 0.0, dt)
            self.error_over_s = dt
        else:
            T = self.since_s + dt
            self.v = v_pred + self._velocity_gain(beta / dt, T) * e
            since = None if whole else np.where(valid, 0.0, T)
            self.error_over_s = T
        if since is None:
            if not self._fresh:
                self.since_s[:] = 0.0
                self._fresh = True
        else:
            self.since_s = since
            self._fresh = not since.any()
        self._last_dt = dt
        q = q_meas.copy() if whole else np.where(valid, q_meas, x_pred)
        return q, self.v.copy()


def model_acceleration(c: Coefficients, tau_acting_Nm: np.ndarray, qd: np.ndarray, tau_friction_Nm: np.ndarray,
                       driven: np.ndarray) -> np.ndarray:
    """The observer's acceleration input, ``A^-1 (tau - b(q, qd) - g - tau_friction)``, for the
    joints whose drive applies torque (``driven``: OPERATION_ENABLED); 0 for the others.

    A drive that is not enabled has its brake closed (or, on an unbraked joint, nothing the
    model knows acts): the model's free fall under gravity is not what the joint does. Fed to the
    observer it biases the prediction, and across a stall before the drives enable the pipelined
    law predicts the arm falling: seen at a demo's start, q2 estimated 18 mrad off after a 20 ms
    stall and 892 Nm commanded as the drives enabled (the arm moved 3.7 mm)."""
    if not driven.any():
        return np.zeros_like(qd)
    qq, q2 = qd_products(qd)
    a = c.A_inv @ (tau_acting_Nm - c.Bj @ qq - c.Cj @ q2 - c.g - tau_friction_Nm)
    return a if driven.all() else np.where(driven, a, 0.0)


class OperationalEstimator:
    def __init__(self, second_order: bool = False) -> None:
        self.c: Coefficients | None = None
        self.second_order = second_order
        self.J: np.ndarray | None = None  # the Jacobian at the last q given to pose()

    def set(self, c: Coefficients) -> None:
        self.c = c
        self.J = c.J6

    def pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pose at the arm's q; :attr:`J` becomes the Jacobian there."""
        p, R, self.J = self._expand(q)
        return p, R

    def pose_of(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pose at another configuration (a joint reference), :attr:`J` left as it is."""
        p, R, _ = self._expand(q)
        return p, R

    def _expand(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.c
        dq = q - c.q
        if self.second_order and c.dJ is not None:
            dJ = np.tensordot(dq, c.dJ, axes=(0, 0))  # sum_i dJ_i dq_i
            J = c.J6 + dJ
            dx = c.J6 @ dq + 0.5 * dJ @ dq
        else:
            J = c.J6
            dx = c.J6 @ dq
        return c.p_WE + dx[:3], exp_so3(dx[3:]) @ c.R_WE, J

    def twist(self, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """End-effector velocity with the Jacobian of the last :meth:`pose` call."""
        xd = self.J @ qd
        return xd[:3], xd[3:]
