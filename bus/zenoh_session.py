"""Open zenoh sessions from :class:`~bus.topics.ZenohConfig` (the only place sessions are made).

Multicast scouting is always off; endpoints are explicit. A process that cannot reach its
router gets an :class:`InitError` naming the endpoints, instead of silently running alone.
"""

from __future__ import annotations

import collections
import threading
import time

import zenoh

from bus.errors import InitError
from bus.proc import just_below_the_loop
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
    """Open a session; a client retries for ``retry_s`` while its router starts.

    Close it on every path (``with open_session(...) as session``, or a ``finally``): a session
    with callback subscribers holds non-daemon threads, and an interpreter that exits with it
    still open waits for them forever - an error at start-up would leave a process that prints
    its error and never ends."""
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


def links(session: zenoh.Session) -> dict:
    """This session's place in the network, for a process's result file: its id and the ids of
    the routers and peers it is linked to directly (the supervisor's ``direct_links`` show here)."""
    info = session.info
    return {"zid": str(info.zid()), "routers": sorted(str(z) for z in info.routers_zid()),
            "peers": sorted(str(z) for z in info.peers_zid())}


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
    wait; beyond that the oldest is dropped and counted (``dropped``).

    The worker needs the GIL around each put (zenoh releases it inside). Woken while the loop
    runs Python, it takes the GIL from the loop by a forced switch and gives it back a moment
    later, two cross-CPU wake-ups: on this VM about one stall of the loop longer than 100 us
    per put (docs/notebook). So :meth:`put` only queues, and the loop calls :meth:`wake`
    just before it blocks (on its next deadline, on the bus): the worker then runs while the
    GIL is free."""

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

    def wake(self) -> None:
        """Let the worker send what is queued: call just before the loop blocks."""
        if self._queue:
            with self._cv:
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
