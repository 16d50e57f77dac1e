"""Where each servo cycle's time goes, phase by phase (servo-result.json's ``phase_us`` and
``slowest_cycles``): the figures that tell a late cycle's cause - the host (a stall inside one
phase), the wire (``collect``) or the law.

The compiled cycle (core/src/servo_core.cpp) marks the end of each phase as it goes, the time
since the previous mark added to that phase (a phase may be marked more than once a cycle), and
keeps each cycle's CPU time (its thread's own) beside them, in a window of the last cycles and a
list of the slowest ten. A slow cycle whose CPU time is about its length was computing; one whose
CPU time is far less was off the CPU. This module summarises them.
"""

from __future__ import annotations

import numpy as np

PHASES = ("drain", "estimate", "law", "ahead", "sync", "send", "overlapped", "collect")


def phase_summary(window_s: np.ndarray) -> dict[str, dict[str, float]]:
    """p50 and p99 of each phase and of the cycles' CPU time (``cpu``), in us, over the window's
    cycles (rows: the phases, then the CPU time; ``{}`` before the first)."""
    if not len(window_s):
        return {}
    q = np.percentile(window_s, [50, 99], axis=0) * 1e6
    return {name: {"p50": round(float(q[0, i]), 1), "p99": round(float(q[1, i]), 1)}
            for i, name in enumerate((*PHASES, "cpu"))}


def slowest_summary(slowest: list) -> list[dict]:
    """The slowest cycles, slowest first: their total, each phase and their CPU time, in us."""
    return [{"cycle": int(k), "total_us": round(t * 1e6), "cpu_us": round(cpu * 1e6),
             "phases_us": dict(zip(PHASES, [round(x * 1e6) for x in ph]))} for t, k, ph, cpu in slowest]
