"""Open zenoh sessions from :class:`~bus.topics.ZenohConfig` (the only place sessions are made).

Multicast scouting is always off; endpoints are explicit. A process that cannot reach its
router gets an :class:`InitError` naming the endpoints, instead of silently running alone.
"""

from __future__ import annotations

import collections
import os
import threading
import time

import zenoh

from bus.errors import InitError
from bus.topics import ZenohConfig


def congestion(lockstep: bool) -> zenoh.CongestionControl:
    """BLOCK in lockstep (nothing lost, nothing has a deadline), DROP in real time (a loop must
    never wait for a congested link; losing a telemetry record is the lesser evil)."""
    return zenoh.CongestionControl.BLOCK if lockstep else zenoh.CongestionControl.DROP


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    zc = zenoh.Config()
    for key, value in cfg.to_json5().items():
        zc.insert_json5(key, value)
    return zc


def open_session(cfg: ZenohConfig, retry_s: float = 10.0) -> zenoh.Session:
    """Open a session; a client retries for ``retry_s`` while its router starts."""
    deadline = time.monotonic() + retry_s
    last: Exception | None = None
    while True:
        try:
            return zenoh.open(zenoh_config(cfg))
        except Exception as exc:  # zenoh raises ZError (not exported as a stable type)
            last = exc
        if time.monotonic() >= deadline:
            raise InitError(f"cannot open a zenoh {cfg.mode} session (connect {list(cfg.connect)}, "
                            f"listen {list(cfg.listen)}): {last}") from last
        time.sleep(0.2)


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


def helper_threads_below_the_loop() -> int:
    """Call from a SCHED_FIFO loop's thread once its helpers exist (zenoh's runtime threads,
    which inherit the loop's priority when the session opens after it): move every other thread
    of the process at that priority one below it. At equal FIFO priority a helper that wakes on
    the loop's CPU keeps it until it blocks, and FIFO does not time-slice, so the loop would wait
    behind it. Returns how many threads were moved."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_FIFO:
            return 0
        prio = os.sched_getparam(0).sched_priority
        me = threading.get_native_id()
        moved = 0
        for name in os.listdir("/proc/self/task"):
            tid = int(name)
            if tid == me:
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


class AsyncKey:
    """One key of an :class:`AsyncPublisher`: ``put`` queues for its worker thread."""

    def __init__(self, pub: "AsyncPublisher", key: str) -> None:
        self.pub, self.key = pub, key

    def put(self, payload: bytes) -> None:
        self.pub.put(self.key, payload)


class AsyncPublisher:
    """Puts for a real-time loop, done by a worker thread just below the loop's priority.

    A zenoh ``put`` usually takes tens of microseconds but can block for milliseconds (a full
    transmit queue, the first put on a link); a loop with deadlines must never wait for that. The
    loop calls :meth:`put` (a deque append); the worker puts in order. At most ``limit`` payloads
    wait; beyond that the oldest is dropped and counted (``dropped``)."""

    def __init__(self, session: zenoh.Session, limit: int = 2000) -> None:
        self._session = session
        self._queue: collections.deque = collections.deque()
        self._limit = limit
        self._cv = threading.Condition()
        self._stop = False
        self.dropped = 0
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._thread = threading.Thread(target=self._run, daemon=True, name="zenoh-publisher")
        self._thread.start()

    def declare(self, key: str, congestion_control: zenoh.CongestionControl) -> "AsyncKey":
        """A publisher-like handle for ``key`` (the same ``put(payload)`` as a zenoh publisher's)."""
        self._pubs[key] = self._session.declare_publisher(key, congestion_control=congestion_control)
        return AsyncKey(self, key)

    def put(self, key: str, payload: bytes) -> None:
        with self._cv:
            if len(self._queue) >= self._limit:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append((key, payload))
            self._cv.notify()

    def _run(self) -> None:
        just_below_the_loop()
        while True:
            with self._cv:
                while not self._queue and not self._stop:
                    self._cv.wait()
                if not self._queue and self._stop:
                    return
                key, payload = self._queue.popleft()
            self._pubs[key].put(payload)

    def close(self, timeout: float = 5.0) -> None:
        """Send what is queued, then stop the worker."""
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout)
