"""The servo's task sequence: the planned segments, which one runs and for how long, and the
shift of the references that force tasks leave behind.

Pure state, no I/O: the servo core (core/src/servo_core.cpp) asks it what to track, tells it how
much task time passed and where the tool is when a force task ends, and decides itself what an
ended segment means (events, faults, the force controller). Its rules are tested on their own
(``tests/test_sequence.py``).

Segments are planned in the scenario's frame. After force tasks the tool is not where the plan
assumed: a press stops where the surface is, a complying task goes where it was guided, an
aligning task turns the tool to the surface. Every later reference is shifted by that, as
``p -> p + p_shift`` and ``R -> R_shift R`` (so the first reference after a contact is where the
contact left the tool, not a step of millimetres into a stiff surface).
"""

from __future__ import annotations

import numpy as np

from tests.oracles.servo.law import Reference
from controller.servo.tasks import Segment


def still(p_m: np.ndarray, R: np.ndarray) -> Reference:
    """Hold the pose ``(p_m, R)``: a reference at rest."""
    return Reference(p_m, np.zeros(3), np.zeros(3), R, np.zeros(3), np.zeros(3))


class TaskSequence:
    """Before the first segment and after the last, the sequence holds :attr:`final_ref` (None
    only before the scenario is planned, when the servo runs no task)."""

    def __init__(self, hold: Reference | None, segments: list[Segment] | None = None) -> None:
        self.segments: list[Segment] = list(segments or [])
        self.index = 0  # the segment that runs
        self.t_s = 0.0  # time into it
        self.final_ref = hold  # what to hold when no segment runs (the end of the last one)
        self.p_shift = np.zeros(3)
        self.R_shift = np.eye(3)
        self._shifting = False  # a shift is not the identity (a flag: the check runs every cycle)
        self._complied = False  # the running force segments let the tool move across the force

    # --- where the sequence is -----------------------------------------------------------------

    @property
    def current(self) -> Segment | None:
        return self.segments[self.index] if self.index < len(self.segments) else None

    @property
    def following(self) -> Segment | None:
        """The segment after the current one (None: the current one is the last)."""
        i = self.index + 1
        return self.segments[i] if i < len(self.segments) else None

    @property
    def pending(self) -> bool:
        """Some segment has not ended yet."""
        return self.index < len(self.segments)

    def expired(self) -> Segment | None:
        """The current segment if its time is up (then the loop ends it, and :meth:`advance`)."""
        seg = self.current
        return seg if seg is not None and self.t_s >= seg.duration else None

    def restart(self) -> None:
        """Run from the first segment (when the servo starts running its tasks)."""
        self.index, self.t_s = 0, 0.0

    def tick(self, dt_s: float) -> float:
        """This cycle's time into the current segment; the task clock then moves on by ``dt_s``."""
        t = self.t_s
        self.t_s += dt_s
        return t

    def advance(self) -> None:
        """End the current segment: its end becomes the hold reference, the time beyond its
        duration carries into the next one (:attr:`current`)."""
        seg = self.segments[self.index]
        self.final_ref = self.shifted(seg.reference(seg.duration))
        self.index += 1
        self.t_s -= seg.duration

    # --- live tasks ----------------------------------------------------------------------------

    def live_start(self) -> tuple[Segment | None, np.ndarray, np.ndarray]:
        """Where a task sent now starts, in the scenario's frame: the end of the last segment
        (returned, for a smooth join) or, with none left to run, the pose held now."""
        if self.pending:
            last = self.segments[-1]
            return last, last.p1, last.R1
        ref = self.final_ref
        return None, ref.p_m - self.p_shift, self.R_shift.T @ ref.R

    def add(self, seg: Segment, replace: bool = False) -> None:
        """Queue ``seg`` after the last segment, or (``replace``) after the current one only."""
        if replace:
            del self.segments[self.index + 1:]
        self.segments.append(seg)

    # --- the shift after force tasks -----------------------------------------------------------

    def shifted(self, ref: Reference) -> Reference:
        if not self._shifting:
            return ref
        Rs = self.R_shift
        return Reference(ref.p_m + self.p_shift, ref.v_m_s, ref.a_m_s2, Rs @ ref.R, Rs @ ref.w_rad_s, Rs @ ref.dw_rad_s2)

    def absolute(self) -> None:
        """No shift from here on: joint-space references are absolute (and so is what follows)."""
        self.p_shift, self.R_shift, self._shifting = np.zeros(3), np.eye(3), False

    def complied(self) -> None:
        """The running force segments let the tool move across the force (see :meth:`leave_force`)."""
        self._complied = True

    def leave_force(self, seg: Segment, p_m: np.ndarray) -> None:
        """After the last of consecutive force segments, with the tool at ``p_m``: where the contact
        left it along the force direction (after a complying task, across it too: the tool is
        where it was guided) becomes the reference there for everything after."""
        n = seg.force.n
        off = p_m - (seg.p1 + self.p_shift)
        self.p_shift = self.p_shift + (off if self._complied else float(off @ n) * n)
        self._shifting = True
        self._complied = False

    def keep_alignment(self, seg: Segment, R: np.ndarray) -> None:
        """After the last of consecutive aligning segments, with the tool at orientation ``R``:
        the orientation the face found becomes the reference for everything after (a step back
        to the planned one would press an edge into the surface, or turn the tool as it leaves);
        the rotation about the force stayed under motion control, so this is the tilt the
        moments removed."""
        self.R_shift = R @ seg.R1.T
        self._shifting = True
