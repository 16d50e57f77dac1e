"""Process plumbing every level shares: how a signal stops it, and its threads' priorities.

Each level (emulator, parameter level, servo, recorder, runner) is an OS process with its own
clean stop: torque off, records flushed, zenoh session closed. The first SIGINT/SIGTERM asks for
that stop; a second one, if the clean stop hangs, ends the process the default way (Ctrl-C
twice), so no process can be left that only SIGKILL ends.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import can
    import zenoh

    from bus.factory import BusConfig
    from bus.topics import ZenohConfig

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def stop_on_signals(on_stop: Callable[[], None]) -> Callable[[], None]:
    """Install the stop handlers: the first SIGINT or SIGTERM calls ``on_stop`` (which only sets
    a flag: it runs between two bytecodes of the main thread) and puts both signals back to
    their default action, so the next one ends the process. Returns a function that restores
    the handlers found (a run started inside a longer-lived process: a test, a benchmark).
    Outside the main thread Python allows no handlers, and nothing is installed."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}

    def first(signum, frame) -> None:
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_DFL)
        on_stop()

    for sig in STOP_SIGNALS:
        signal.signal(sig, first)

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return restore


@contextlib.contextmanager
def bus_and_session(bus_cfg: BusConfig, zenoh_cfg: ZenohConfig | None) -> Iterator[tuple[can.BusABC, zenoh.Session | None]]:
    """A loop's CAN bus (``bus.factory.open_bus``) and, unless ``zenoh_cfg`` is None, its zenoh
    session, both closed on every path: whatever fails after they opened, set-up included."""
    from bus.factory import open_bus  # (bus.zenoh_session imports this module)
    from bus.zenoh_session import open_session
    bus = open_bus(bus_cfg)
    try:
        session = open_session(zenoh_cfg) if zenoh_cfg is not None else None
        try:
            yield bus, session
        finally:
            if session is not None:
                session.close()
    finally:
        bus.shutdown()


def just_below_the_loop() -> None:
    """A helper thread of a SCHED_FIFO loop that takes the GIL: one FIFO priority below the loop
    (inherited at creation), not SCHED_OTHER. At normal priority, any other process can preempt
    it while it holds the GIL, and the loop then waits for the GIL for a whole CFS time slice
    (priority inversion; measured as multi-millisecond stalls of the servo). Below the loop it
    never delays it by more than the interpreter's switch interval; it only ever blocks, never
    spins. Outside FIFO this does nothing."""
    try:
        if os.sched_getscheduler(0) == os.SCHED_FIFO:
            prio = os.sched_getparam(0).sched_priority
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, prio - 1)))
    except (OSError, AttributeError):
        pass


class DutyCycle:
    """Paces a CPU-bound helper of a SCHED_FIFO loop (planning): call it often; after ``work_s``
    of work since the last rest it sleeps ``rest_s``. Under FIFO a thread that computes for
    hundreds of ms is a spinning thread, and beside the stack's other FIFO load the loop then
    waited for the GIL for tens of ms at a time (the kernel's RT bandwidth control stopping the
    GIL's holder is the likeliest mechanism; on this 6.18 kernel that is its fair server, which
    gives starved normal tasks 50 ms of a CPU at once, docs/notebook): a 16 s joint PD
    line planned live (~320 ms of IK) gave a 250 Hz servo cycles of 60-130 ms and a
    following-error fault. A
    FIFO 60 loop at 250 Hz beside two FIFO 50 loads (60 % of a core each) and a 1.5 s CPU-bound
    FIFO 59 thread woke up to 17-44 ms late; with the thread paced so, 0.5-1.9 ms. Resting, it
    holds its CPU at most half the time and leaves the GIL free; the work takes twice as long."""

    def __init__(self, work_s: float = 0.5e-3, rest_s: float = 0.5e-3) -> None:
        self.work_s = work_s
        self.rest_s = rest_s
        self._since = time.monotonic()
        self.rests = 0

    def __call__(self) -> None:
        if time.monotonic() - self._since >= self.work_s:
            time.sleep(self.rest_s)
            self.rests += 1
            self._since = time.monotonic()


def others_below(loop_tid: int) -> int:
    """A compiled loop's thread (``loop_tid``, started by this thread and at its FIFO priority):
    move every other thread of the process at that priority or above - this one, and zenoh's
    runtime threads, which inherit the priority of the thread that opened the session - one below
    it, so that none of them ever delays it. Returns how many threads were moved."""
    try:
        if os.sched_getscheduler(loop_tid) != os.SCHED_FIFO:
            return 0
        prio = os.sched_getparam(loop_tid).sched_priority
        moved = 0
        for name in os.listdir("/proc/self/task"):
            tid = int(name)
            if tid == loop_tid:
                continue
            try:
                if os.sched_getscheduler(tid) == os.SCHED_FIFO and os.sched_getparam(tid).sched_priority >= prio:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(max(1, prio - 1)))
                    moved += 1
            except OSError:
                continue  # the thread has exited
        return moved
    except (OSError, AttributeError):
        return 0
