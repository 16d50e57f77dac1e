"""How the host is today: its hypervisor steal time, and how fast it runs a fixed workload.

Why the speed: on a shared VM the same code runs at different speeds for hours. On 2026-12-20
the stack's processes took 1.5x the CPU time of a calm hour (the servo's cycle 740 us p50 against
434) while the steal time was under 1 % and an idle FIFO sleeper woke on time: neither shows
that, and a 1 kHz loop that needs 1.5x its CPU misses deadlines whatever the code. The project's
own code changes from one version to the next, so its CPU time cannot say whether the host or the
code got slower; this workload never changes. It is a servo cycle's kind of work in miniature:
6x6 numpy products, Python floats, a comprehension. It tells the host's state reliably and its
size to within about 25 %: in 55 pairs with the emulator's node logic (tools/node_bench.py) the
node logic took 29-46 times the workload's p50, and as the host went from its slow state to its
fast one within seconds (the workload 7.7 -> 4.8 us) the node logic went 240 -> 166 us.

Real-time ``opspace run`` / ``opspace up`` (and so ``bench stack``) time it on each CPU just
before the stack starts and just after it stopped - the host changes speed within seconds, so
each look is a snapshot - and report both with the steal time over the run (``wallclock.host``;
the summary's ``host:`` line). Run alone: ``python -m tools.host CPU SECONDS`` prints the figures
as JSON.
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
# the workload's p50 on the reference machine (docs/benchmarks.md: 2 vCPUs, shared) in its fast
# state - 4.43-4.76 us in the seven fast moments seen on 2026-12-20, 6.9-10 us in its slow one:
# the yardstick the figures of a run on that machine are told against
FAST_P50_US = 4.5
RUN_SPEED_S = 0.3  # a real-time run's look at the host's speed on each CPU, before and after its stack


def cpu_ticks() -> tuple[int, int]:
    """The machine's (steal, total) clock ticks since boot, all CPUs (/proc/stat)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:9]]
    return v[7], sum(v)


def steal_percent(before: tuple[int, int], after: tuple[int, int]) -> float | None:
    """The steal time between two :func:`cpu_ticks` readings, in % of all CPU time."""
    total = after[1] - before[1]
    return round(100.0 * (after[0] - before[0]) / total, 2) if total > 0 else None


def speeds(seconds: float = RUN_SPEED_S) -> dict[str, float]:
    """The workload's p50 (us per iteration) on each CPU this process may use, in turn."""
    return {f"cpu{c}": measure(seconds, c)["us_per_iteration"]["p50"] for c in sorted(os.sched_getaffinity(0))}


def before_a_run() -> tuple[dict[str, float], tuple[int, int]]:
    """The host's speed on each CPU and a :func:`cpu_ticks` reading, for :func:`over_the_run`."""
    return speeds(), cpu_ticks()


def over_the_run(before: dict[str, float], ticks: tuple[int, int]) -> dict:
    """A real-time run's ``wallclock.host``, at its end: the steal time over the run, and the
    host's speed before it and now (it changes within seconds: one look is a snapshot)."""
    steal = steal_percent(ticks, cpu_ticks())
    return {"workload": WORKLOAD, "speed_p50_us": {"before": before, "after": speeds()},
            "fast_p50_us_of_the_reference_machine": FAST_P50_US, "steal_percent": steal}


def slowdown(host: dict) -> dict[str, float]:
    """How much slower than the reference machine in its fast state the host ran the workload,
    before and after the run: its slowest CPU's (the loops use every CPU)."""
    ref = host["fast_p50_us_of_the_reference_machine"]
    return {when: round(max(cpus.values()) / ref, 2) for when, cpus in host["speed_p50_us"].items() if cpus}


def describe(host: dict) -> str:
    """One line for a run's summary: how slow the host was, and its steal time."""
    sp = host["speed_p50_us"]
    times = " and ".join(f"{' / '.join(f'{v:.2f}' for v in sp[when].values())} us {when}" for when in sp if sp[when])
    cpus = " / ".join(next(iter(sp.values()), {}))
    worst = max(slowdown(host).values(), default=math.nan)
    return (f"host: a fixed workload took {times} the run on {cpus}, up to {worst:.1f}x the reference machine's "
            f"fast state ({host['fast_p50_us_of_the_reference_machine']} us); steal {host['steal_percent']} % over "
            f"the run (tools/host.py)")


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
    """Time the workload for ``seconds`` (pinned to ``cpu`` if given, this thread only, and
    unpinned again after): CPU time per iteration (``time.thread_time``, so a preemption does not
    count), min / p50 / p90 over batches of :data:`BATCH`."""
    if cpu is None:
        return _measure(seconds, cpu)
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})
    try:
        return _measure(seconds, cpu)
    finally:
        os.sched_setaffinity(0, allowed)


def _measure(seconds: float, cpu: int | None) -> dict:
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
