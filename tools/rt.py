"""Real-time process options: SCHED_FIFO, CPU affinity, mlockall, timer slack.

Each option is optional; one the OS refuses is reported (``rt: servo: SCHED_FIFO 50 not
permitted: ...``) and the process carries on. Configure per process under
``[supervisor.rt.<process>]``, e.g.::

    [supervisor.rt.servo]
    sched_fifo_priority = 50     # 0 = normal scheduling (default)
    nice = -5                    # normal scheduling only: a larger CPU share (-20..19)
    cpu_affinity = [1]
    mlockall = true
    timer_slack_ns = 1000        # default for every loop: wake-ups within ~1 us of the deadline

SCHED_FIFO is safe here because no loop spins: every wait is a blocking ``select``/``sleep``
on an absolute deadline. (A spinning FIFO task on this 2-core machine would be throttled by the
kernel for 50-250 ms.) Garbage collection is handled inside the loops (``gc.freeze`` after
start-up, so the loops' steady state allocates little and collects rarely).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from dataclasses import dataclass, field

from bus.errors import ConfigError
from bus.settings import from_mapping

PR_SET_TIMERSLACK = 29
MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class RtOptions:
    sched_fifo_priority: int = 0
    nice: int = 0
    cpu_affinity: tuple[int, ...] = ()
    mlockall: bool = False
    timer_slack_ns: int = 1000


@dataclass
class RtReport:
    applied: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)


def _libc():
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def apply(opts: RtOptions, process: str) -> RtReport:
    rep = RtReport()
    libc = _libc()
    if opts.timer_slack_ns > 0:
        if libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(opts.timer_slack_ns), 0, 0, 0) == 0:
            rep.applied.append(f"timer slack {opts.timer_slack_ns} ns")
        else:
            rep.refused.append(f"timer slack: {os.strerror(ctypes.get_errno())}")
    if opts.cpu_affinity:
        try:
            os.sched_setaffinity(0, set(opts.cpu_affinity))
            rep.applied.append(f"CPU affinity {sorted(opts.cpu_affinity)}")
        except OSError as exc:
            rep.refused.append(f"CPU affinity {list(opts.cpu_affinity)} not permitted: {exc.strerror}")
    if opts.mlockall:
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            rep.applied.append("mlockall")
        else:
            rep.refused.append(f"mlockall not permitted: {os.strerror(ctypes.get_errno())}")
    if opts.nice and opts.sched_fifo_priority <= 0:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, opts.nice)
            rep.applied.append(f"nice {opts.nice}")
        except OSError as exc:
            rep.refused.append(f"nice {opts.nice} not permitted: {exc.strerror}")
    if opts.sched_fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opts.sched_fifo_priority))
            rep.applied.append(f"SCHED_FIFO {opts.sched_fifo_priority}")
        except (OSError, AttributeError) as exc:
            rep.refused.append(f"SCHED_FIFO {opts.sched_fifo_priority} not permitted: {exc}")
    for line in rep.refused:
        print(f"rt: {process}: {line}", file=sys.stderr, flush=True)
    return rep


# Real-time defaults: the two loops with deadlines run SCHED_FIFO (the servo, the bus's master
# clock, above the emulator), and the parameter level far below both (it blocks between
# evaluations, 0.3 ms each alone): at 1 kHz the two loops take 1.35 of 2 cores, and at normal
# scheduling (even nice -5) it was starved beside the tools - evaluation p99 39 ms, coefficient
# age p99 82-280 ms, 1-5 % of the cycles in safe hold; at FIFO 10: 4.5 ms, 28 ms, none.
# Everything else keeps normal scheduling. Measured on this 2-core VM (docs/notebook):
# SYNC -> last feedback frame p99 2.2 ms -> 0.82 ms with FIFO.
REALTIME_DEFAULTS: dict[str, dict] = {"servo": {"sched_fifo_priority": 60},
                                     "plant": {"sched_fifo_priority": 50},
                                     "params": {"sched_fifo_priority": 10}}


def options_for(supervisor_table: dict, process: str, realtime: bool = True) -> RtOptions:
    defaults = REALTIME_DEFAULTS.get(process, {}) if realtime else {}
    table = {**defaults, **supervisor_table.get("rt", {}).get(process, {})}
    opts = from_mapping(RtOptions, table, f"supervisor.rt.{process}")
    if not -20 <= opts.nice <= 19:
        raise ConfigError(f"supervisor.rt.{process}.nice: {opts.nice}; allowed -20 to 19")
    return opts


def apply_from_config(cfg, process: str) -> RtReport:
    """Apply ``[supervisor.rt.<process>]`` over the defaults (FIFO only matters in real time)."""
    return apply(options_for(cfg.supervisor, process, cfg.mode == "realtime"), process)
