"""State estimation at the servo level (pure, no I/O).

Joint state: the drives report motor encoder increments at each SYNC. ``q = inc / k`` with
``k = G cpr / 2 pi`` (signed, from the drive's SDO configuration). The velocity comes from a
second-order tracking observer per joint (a "type 2" loop: no lag at constant velocity)::

    x_pred = x + dt v ;  e = q_meas - x_pred ;  x = x_pred + alpha e ;  v = v + (beta / dt) e

with ``alpha = 2 zeta w dt``, ``beta = (w dt)^2``, zeta = 1 and ``w = 2 pi velocity_filter_hz``.
A frame that did not arrive leaves the observer predicting (``q = x_pred``), and is counted.

Operational position estimator (sec. 3 of the paper): between coefficient updates evaluated at
``q_k``, ``p = p(q_k) + J_v(q_k) (q - q_k)`` and ``R = exp(J_w(q_k) (q - q_k)) R(q_k)``, and
``xdot = J(q_k) qd``; so the servo needs no geometric model of its own.
"""

from __future__ import annotations

import math

import numpy as np

from controller.params.quantities import Coefficients
from controller.servo.law import exp_so3


class JointObserver:
    def __init__(self, n: int, dt: float, bandwidth_hz: float) -> None:
        w = 2 * math.pi * bandwidth_hz
        self.alpha = min(0.95, 2.0 * w * dt)
        self.beta = (w * dt) ** 2
        self.dt = dt
        self.x = np.zeros(n)
        self.v = np.zeros(n)
        self.initialised = False

    def update(self, q_meas: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One sample; ``valid[j]`` False means joint j's frame is missing (predict only)."""
        if not self.initialised:
            self.x[:] = q_meas
            self.initialised = bool(valid.all())
            return self.x.copy(), self.v.copy()
        x_pred = self.x + self.dt * self.v
        e = np.where(valid, q_meas - x_pred, 0.0)
        self.x = x_pred + self.alpha * e
        self.v = self.v + (self.beta / self.dt) * e
        q = np.where(valid, q_meas, x_pred)
        return q, self.v.copy()


class OperationalEstimator:
    def __init__(self) -> None:
        self.c: Coefficients | None = None

    def set(self, c: Coefficients) -> None:
        self.c = c

    def pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.c
        dq = q - c.q
        return c.p_WE + c.J6[:3] @ dq, exp_so3(c.J6[3:] @ dq) @ c.R_WE

    def twist(self, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xd = self.c.J6 @ qd
        return xd[:3], xd[3:]
