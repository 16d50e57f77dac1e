"""Active force control (sec. 4 of the seed): what a force task asks, and the phases of its
force-controlled direction. The control itself - approach, ramp, regulate; aligning and complying -
runs compiled in the servo's cycle (core/src/servo_law.cpp); its Python form, with the whole
description of the rules in its docstring, is the test oracle (tests/oracles/servo/force.py).
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass

import numpy as np


class ForcePhase(enum.IntEnum):
    NONE = 0  # a motion task: no force control
    APPROACH = 1
    RAMP = 2
    REGULATE = 3


@dataclass(frozen=True)
class ForceSpec:
    """What a force task asks (from :class:`controller.servo.tasks.TaskSpec`)."""

    f_d_W: np.ndarray  # N, applied by the tool, world axes
    approach_speed_m_s: float = 0.02
    ramp_s: float = 0.5
    contact_N: float = 2.0
    approach_limit_m: float = 0.05
    align: bool = False  # in contact, the moments about the axes orthogonal to n are controlled to m_d_W
    comply: bool = False  # after a contact, the forces across n are controlled to zero (free motion)
    free_axis_W: np.ndarray | None = None  # or only along this unit axis across n (one free tangent)
    m_d_W: np.ndarray | None = None  # aligning: the moment the tool applies about the axes across n (None: 0)

    @property
    def complies(self) -> bool:
        """Some translation across n is free (comply: both; a free axis: that one)."""
        return self.comply or self.free_axis_W is not None

    @functools.cached_property
    def n(self) -> np.ndarray:
        """The force direction (unit vector, world axes); asked several times every cycle."""
        return self.f_d_W / float(np.linalg.norm(self.f_d_W))
