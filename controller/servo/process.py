"""``opspace servo`` as a process: open the bus and the zenoh session, set the loop up, and run it
on its schedule - lockstep (one cycle per emulator answer, virtual time) or real time (absolute
SYNC deadlines; an overrun starts the next cycle late or skips deadlines, never bursts SYNCs)."""

from __future__ import annotations

import gc
import json
import sys
import threading
import time

import can

from bus.errors import InitError, OpspaceError
from bus.proc import SwitchCount, bus_and_session, helper_threads_below_the_loop, stop_on_signals
from controller.servo.loop import ServoLoop, ServoRun
from controller.servo.modes import Mode

FAULT_EXIT_S = 2.0  # the loop ends this long after a fault even if a drive never reports disabled
LATE_START_FRACTION = 0.5  # an overrun shorter than this of a period starts the next cycle late, not skipped
SWITCH_INTERVAL_S = 0.0002  # the GIL is taken back from a helper thread within this (default 5 ms)


def run(r: ServoRun, stop: threading.Event | None = None) -> int:
    stop = stop or threading.Event()
    restore_signals = stop_on_signals(stop.set)
    try:
        with bus_and_session(r.bus, r.zenoh) as (bus, session):
            return _serve(r, bus, session, stop)
    finally:
        restore_signals()


def _serve(r: ServoRun, bus: can.BusABC, session, stop: threading.Event) -> int:
    loop = ServoLoop(r, bus, session)
    token = None
    rc = 0
    switches: SwitchCount | None = None
    try:
        try:
            loop.setup()
        except OpspaceError as exc:
            raise InitError(f"servo set-up failed: {exc}") from exc
        if session is not None:
            token = session.liveliness().declare_token(r.topics.alive("servo"))
        print(f"servo ready: {'lockstep' if r.lockstep else 'realtime'}, {1 / r.period_s:.0f} Hz, "
              f"{r.bus.describe()}, F/T sensor {'present' if loop.master.ft_present else 'absent'}", flush=True)
        gc.collect()
        gc.freeze()
        sys.setswitchinterval(SWITCH_INTERVAL_S)  # another thread holding the GIL delays the loop by at most this
        helper_threads_below_the_loop()
        switches = SwitchCount()
        (_lockstep if r.lockstep else _realtime)(loop, r, stop)
    finally:
        result = loop.finish()
        if switches is not None:  # the loop's wake-ups and preemptions, per cycle
            result["switches_per_cycle"] = switches.per_cycle(result["counters"]["cycles"])
        if not result["ok"]:
            rc = 3
        if r.out_dir:
            (r.out_dir / "servo-result.json").write_text(json.dumps(result, indent=1, default=str))
        print("servo stopped: " + json.dumps({k: result[k] for k in ("ok", "mode", "counters", "faults")}, default=str),
              flush=True)
        if loop.async_pub is not None:
            loop.async_pub.close()
            result["counters"]["telemetry_dropped"] = loop.async_pub.dropped
        if token is not None:
            token.undeclare()
    return rc


def _lockstep(loop: ServoLoop, r: ServoRun, stop: threading.Event) -> None:
    loop.t0 = time.monotonic()
    while loop.mode != Mode.DONE:
        if stop.is_set():
            loop.stop_requested.set()
        now = time.monotonic()
        loop.step(now, now)
        if loop.mode == Mode.FAULT and loop.k > 0:
            # the fault reaction (quick stop, disable voltage) until the drives report it
            while not loop.drives_safe and loop.fault_cycles * r.period_s < FAULT_EXIT_S:
                now = time.monotonic()
                loop.step(now, now)
            break
        if r.duration_s is not None and loop.k * r.period_s >= r.duration_s:
            loop.stop_requested.set()


def _realtime(loop: ServoLoop, r: ServoRun, stop: threading.Event) -> None:
    T = r.period_s
    lead = loop.lead_s
    loop.t0 = t0 = time.monotonic() + 0.01
    k = 0
    while loop.mode != Mode.DONE:
        if stop.is_set():
            loop.stop_requested.set()
        t_sched = t0 + k * T  # the SYNC deadline; the cycle starts lead_s before it
        now = time.monotonic()
        if now < t_sched - lead:
            loop.before_blocking()
            time.sleep(t_sched - lead - now)
        woke = time.monotonic()
        loop.step(t_sched, woke)
        if loop.mode == Mode.FAULT and (loop.drives_safe or loop.fault_cycles * T >= FAULT_EXIT_S):
            break
        if r.duration_s is not None and woke - t0 >= r.duration_s:
            loop.stop_requested.set()
        # next absolute deadline. An overrun into less than LATE_START_FRACTION of the next period
        # starts that cycle at once (its SYNC late: better for the drives than a SYNC missing for a
        # whole period); a longer one skips deadlines, never bursting SYNCs to catch up
        k_next = k + 1
        late = time.monotonic() - (t0 + k_next * T)
        if late > LATE_START_FRACTION * T:
            skip = int(late // T) + (1 if late % T > LATE_START_FRACTION * T else 0)
            loop.counters["skipped_cycles"] += skip
            k_next += skip
        k = k_next
