"""How fast this host runs Python today: a fixed reference workload, timed on one CPU.

Why: on a shared VM the same code runs at different speeds for hours. On 2026-12-20 the stack's
processes took 1.5x the CPU time of a calm hour (the servo's cycle 740 us p50 against 434) while
the hypervisor's steal time was under 1 % and an idle FIFO sleeper woke on time: neither of the
bench's other machine figures shows that, and a 1 kHz loop that needs 1.5x its CPU misses
deadlines whatever the code. The project's own code changes from one version to the next, so its
CPU time cannot say whether the host or the code got slower; this workload never changes. It is
a servo cycle's kind of work in miniature: 6x6 numpy products, Python floats, a comprehension.

``bench stack`` runs it on each CPU before each stack (``host_speed`` in the JSON); compare its
``p50`` across runs and days (docs/benchmarks.md has the figures of calm and slow hours).
Run alone: ``python -m tools.host_speed CPU SECONDS`` prints the figures as JSON.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

import numpy as np

WORKLOAD = "opspace.host_speed/1"  # a new name for any change to the workload: figures compare only within one
BATCH = 100  # iterations per timing: ~1 ms, far above the thread clock's resolution


def _inputs() -> tuple[np.ndarray, np.ndarray, list[float]]:
    rng = np.random.default_rng(0)
    return rng.standard_normal((6, 6)), rng.standard_normal(6), [float(i) for i in range(6)]


def iteration(A: np.ndarray, x: np.ndarray, vals: list[float]) -> float:
    """One iteration of the workload; its value is fixed (see the tests), so the work is too."""
    y = A @ x
    z = A.T @ y + x
    s = float(z @ z)
    v = [a * 0.5 + b for a, b in zip(vals, z.tolist())]
    return s + sum(math.sin(a) for a in v)


def measure(seconds: float, cpu: int | None = None) -> dict:
    """Time the workload for ``seconds`` (pinned to ``cpu`` if given, this thread only): CPU time
    per iteration (``time.thread_time``, so a preemption does not count), min / p50 / p90 over
    batches of :data:`BATCH`."""
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    A, x, vals = _inputs()
    per_s = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or not per_s:
        c = time.thread_time()
        for _ in range(BATCH):
            iteration(A, x, vals)
        per_s.append((time.thread_time() - c) / BATCH)
    us = np.asarray(per_s) * 1e6
    return {"workload": WORKLOAD, "cpu": cpu, "batches": len(per_s),
            "us_per_iteration": {"min": round(float(us.min()), 3), "p50": round(float(np.median(us)), 3),
                                 "p90": round(float(np.percentile(us, 90)), 3)}}


if __name__ == "__main__":
    print(json.dumps(measure(float(sys.argv[2]), int(sys.argv[1]))))
