"""Where each servo cycle's time goes, phase by phase (servo-result.json's ``phase_us`` and
``slowest_cycles``): the figures that tell a late cycle's cause - the host (a stall inside one
phase), the wire (``collect``) or the law.

The cycle marks the end of each phase as it goes; the time since the previous mark is added to
that phase (a phase may be marked more than once a cycle). Fixed-size buffers: nothing is
allocated per cycle but the short list of the slowest ten.

Each cycle's CPU time (the loop thread's own, ``time.thread_time``) is kept beside its phases:
a slow cycle whose CPU time is about its length was computing; one whose CPU time is far less
was off the CPU - preempted, or waiting for the GIL held by another of the process's threads.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

PHASES = ("drain", "estimate", "law", "ahead", "sync", "send", "overlapped", "collect")
WINDOW = 8192  # cycles of phase times kept for the percentiles
SLOWEST = 10


class CyclePhases:
    """``start`` a cycle, ``mark`` each phase's end, ``end`` the cycle; ``clock`` in seconds."""

    def __init__(self, window: int = WINDOW, clock: Callable[[], float] = time.perf_counter,
                 cpu_clock: Callable[[], float] = time.thread_time) -> None:
        self._index = {name: i for i, name in enumerate(PHASES)}
        self._clock = clock
        self._cpu_clock = cpu_clock
        self._cpu_start = 0.0
        self._cpu = np.zeros(window)  # the last cycles' CPU times (s), a ring beside the phases
        self._window = np.zeros((window, len(PHASES)))  # the last cycles' phase times (s), a ring
        self._cycles = 0  # cycles ended
        # this cycle's phase times (s): a list, as ~9 marks a cycle each cost a numpy scalar update
        # (~0.4 us) on an array
        self._now = [0.0] * len(PHASES)
        self._t_mark = 0.0
        self._slowest: list[tuple[float, int, list[int], int]] = []  # (total s, cycle, phase times in us, CPU us)
        self.last_cpu_s = math.nan  # the CPU time of the cycle ended last

    def start(self) -> None:
        self._now = [0.0] * len(PHASES)
        self._cpu_start = self._cpu_clock()
        self._t_mark = self._clock()

    def mark(self, phase: str) -> None:
        """The time since the last mark (or the start) goes to ``phase``."""
        now = self._clock()
        self._now[self._index[phase]] += now - self._t_mark
        self._t_mark = now

    def __getitem__(self, phase: str) -> float:
        """This cycle's time in ``phase`` so far (s)."""
        return self._now[self._index[phase]]

    def end(self, cycle: int) -> None:
        """Keep this cycle's breakdown (in the window, and among the slowest if it is)."""
        ph = self._now
        cpu = self.last_cpu_s = self._cpu_clock() - self._cpu_start
        i = self._cycles % len(self._window)
        self._window[i] = ph
        self._cpu[i] = cpu
        self._cycles += 1
        total = sum(ph)
        slow = self._slowest
        if len(slow) < SLOWEST or total > slow[-1][0]:
            slow.append((total, cycle, [round(x * 1e6) for x in ph], round(cpu * 1e6)))
            slow.sort(key=lambda x: -x[0])
            del slow[SLOWEST:]

    def percentiles_us(self) -> dict[str, dict[str, float]]:
        """p50 and p99 of each phase, and of the cycles' CPU time (``cpu``), over the window's
        cycles (``{}`` before the first)."""
        m = min(self._cycles, len(self._window))
        if m == 0:
            return {}
        rows = np.column_stack([self._window[:m], self._cpu[:m]])
        q = np.percentile(rows, [50, 99], axis=0) * 1e6
        return {name: {"p50": round(float(q[0, i]), 1), "p99": round(float(q[1, i]), 1)}
                for i, name in enumerate((*PHASES, "cpu"))}

    def slowest(self) -> list[dict]:
        """The slowest cycles, slowest first: their total, each phase and their CPU time, in us."""
        return [{"cycle": k, "total_us": round(t * 1e6), "cpu_us": cpu, "phases_us": dict(zip(PHASES, ph))}
                for t, k, ph, cpu in self._slowest]
