"""Workspace averages of the acceleration performance (the a0-bar, av-bar of sec. 10, eq. 50).

``avg f = sum_k f(q_k) w(q_k) mu(q_k) / sum_k w(q_k) mu(q_k)`` on a midpoint grid over the
joints that move (the others held at ``q_fixed``), where ``mu`` is the averaging measure and
``w`` the relaxation weight of eq. 50:

* ``measure="cartesian"`` (default): ``mu = |det J|`` of the task rows, so the average is uniform
  over the Cartesian workspace (each point once per arm configuration that reaches it). The area
  element vanishes at the singular boundary of the workspace, which is exactly the relaxation eq.
  50 asks of w(q): so w = 1. Square task Jacobians only.
* ``measure="joint"``: ``mu = 1``, uniform over the joint ranges; then ``w`` is 0 where the task
  Jacobian's singular-value ratio is below ``singular_margin`` (the paper's relaxation near
  singularities), 1 elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from controller.params.quantities import ModelQuantities
from tools.analysis.performance import POSITION, Actuators, PointPerformance, TaskSpace, VelocityTerms, evaluate

Measure = Literal["cartesian", "joint"]


@dataclass(frozen=True)
class JointRange:
    joint: int  # index in q
    lo_rad: float
    hi_rad: float
    count: int

    def midpoints(self) -> np.ndarray:
        h = (self.hi_rad - self.lo_rad) / self.count
        return self.lo_rad + h * (np.arange(self.count) + 0.5)


@dataclass(frozen=True)
class Workspace:
    ranges: tuple[JointRange, ...]
    q_fixed: np.ndarray = field(default_factory=lambda: np.zeros(0))
    measure: Measure = "cartesian"
    singular_margin: float = 0.0  # joint measure only: drop points with sigma_min/sigma_max(J) below this

    def configurations(self, n: int) -> np.ndarray:
        base = np.zeros(n) if self.q_fixed.size == 0 else np.asarray(self.q_fixed, dtype=float)
        axes = np.meshgrid(*[r.midpoints() for r in self.ranges], indexing="ij")
        qs = np.repeat(base[None, :], axes[0].size, axis=0)
        for r, a in zip(self.ranges, axes):
            qs[:, r.joint] = a.ravel()
        return qs

    def shape(self) -> tuple[int, ...]:
        return tuple(r.count for r in self.ranges)

    def refined(self, factor: float) -> "Workspace":
        return Workspace(tuple(JointRange(r.joint, r.lo_rad, r.hi_rad, max(1, round(r.count * factor))) for r in self.ranges),
                         self.q_fixed, self.measure, self.singular_margin)


@dataclass(frozen=True)
class WorkspaceResult:
    workspace: Workspace
    points: list[PointPerformance]
    weights: np.ndarray  # w(q) mu(q) per point

    def average(self, attribute: str) -> float:
        return self.average_of(lambda p: getattr(p, attribute))

    def average_of(self, fn) -> float:
        """The weighted workspace average of ``fn(point)`` (non-finite values skipped)."""
        v = np.array([fn(p) for p in self.points], dtype=float)
        ok = np.isfinite(v) & (self.weights > 0)
        return float((v[ok] * self.weights[ok]).sum() / self.weights[ok].sum())

    def grid(self, attribute: str) -> np.ndarray:
        return np.array([getattr(p, attribute) for p in self.points]).reshape(self.workspace.shape())

    def summary(self) -> dict:
        keep = self.weights > 0
        a0 = np.array([p.a0 for p in self.points])[keep]
        av = np.array([p.av for p in self.points])[keep]
        return {"a0_bar": self.average("a0"), "av_bar": self.average("av"), "a0_min": float(a0.min()),
                "a0_max": float(a0.max()), "av_min": float(av.min()), "av_max": float(av.max()),
                "norm0_bar": self.average("norm0"), "kappa0_bar": self.average("kappa0"),
                "normv_bar": self.average("normv"), "kappav_bar": self.average("kappav"),
                "yoshikawa_bar": self.average("yoshikawa"), "f0_bar": self.average("f0"),
                "f0_min": float(np.array([p.f0 for p in self.points])[keep].min()),
                "f0_max": float(np.array([p.f0 for p in self.points])[keep].max()), "points": int(len(self.points)),
                "measure": self.workspace.measure}


def survey(mq: ModelQuantities, act: Actuators, ws: Workspace, task: TaskSpace = POSITION,
           velocity_terms: VelocityTerms = "paper") -> WorkspaceResult:
    points, weights = [], []
    rows = list(task.rows)
    for q in ws.configurations(mq.n):
        p = evaluate(mq, q, act, task, velocity_terms)
        J = mq.kinematics(q)[2][rows]
        if ws.measure == "cartesian":
            if J.shape[0] != J.shape[1]:
                raise ValueError("the Cartesian measure needs a square task Jacobian; use measure='joint'")
            weight = abs(float(np.linalg.det(J)))
        else:
            s = np.linalg.svd(J, compute_uv=False)
            weight = 1.0 if s[-1] >= ws.singular_margin * s[0] else 0.0
        points.append(p)
        weights.append(weight)
    return WorkspaceResult(ws, points, np.array(weights))
