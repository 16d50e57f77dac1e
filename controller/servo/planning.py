"""Kinematic planning for joint-space references (joint_goto end poses, the joint PD baseline).

The servo controls from the parameter level's coefficients and needs no model for that; to
compare against the usual joint-space alternative it must still turn a Cartesian path into joint
references before the segment starts. This does it with damped least-squares differential IK
along the planned reference, on the servo's copy of the robot model (planning only, never in the
loop).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from controller.params.quantities import ModelQuantities
from controller.servo.law import orientation_error


class Planner:
    """``pace``: called at every IK step (real time: a :class:`~bus.proc.DutyCycle`, so that a
    long plan in a helper thread never spins under SCHED_FIFO); None: no pauses (lockstep)."""

    def __init__(self, mq: ModelQuantities, step_s: float = 0.002, damping: float = 1e-4, gain: float = 50.0,
                 pace: Callable[[], None] | None = None) -> None:
        self.mq = mq
        self.step_s = step_s
        self.damping = damping
        self.gain = gain
        self.pace = pace

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p, R, _ = self.mq.kinematics(q)
        return p, R

    def plan(self, segment, q0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, q(t), qd(t)) tracking ``segment``'s reference from q0 (6-D or position-only)."""
        ts = np.arange(0.0, segment.duration + self.step_s, self.step_s)
        q = np.asarray(q0, float).copy()
        qs, qds = [], []
        m = segment.m
        for t in ts:
            if self.pace is not None:
                self.pace()
            r = segment.reference(t)
            p, R, J = self.mq.kinematics(q)
            err = np.concatenate([r.p_m - p, -orientation_error(R, r.R)])[:m]
            xd = np.concatenate([r.v_m_s, r.w_rad_s])[:m] + self.gain * err
            Jm = J[:m]
            qd = Jm.T @ np.linalg.solve(Jm @ Jm.T + self.damping * np.eye(m), xd)
            qs.append(q.copy())
            qds.append(qd)
            q = q + self.step_s * qd
        return ts, np.array(qs), np.array(qds)
