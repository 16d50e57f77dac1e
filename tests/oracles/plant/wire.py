"""The modelled CAN wire in the emulator: when each frame would really have finished.

vcan and udp_loopback deliver instantly. This model makes the emulator's answers arrive as
they would on a real bus at the configured bit rate (:mod:`bus.timing`):

* the emulator's frames wait in a queue; whenever the wire goes idle, the lowest id among the
  queued frames that are ready goes next (CAN arbitration), and the frame is *released*
  (actually sent) at the instant its last bit would have left the wire;
* arbitration is non-preemptive: once one of our frames has started, it finishes;
* the master's frames occupy the wire too: one that arrives at ``t`` was on the wire during
  ``[t - duration, t]``. If it started before our next frame would have, ours waits for it; if
  ours had already started, the master's frame is taken to follow it. (The model cannot move
  the master's frames, which already happened; on a real bus the loser of arbitration waits.)
* bus load per SYNC period is the wire's busy time in that period over the period; more
  traffic than the wire can carry shows up as load > 1 and as late answers.

In lockstep, times are virtual: the master's frames are taken to start as soon as the wire is
free after the last frame, and the emulator's frames are released at once, in wire order, with
their modelled times reported.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

from bus.timing import BusTiming


@dataclass
class PeriodLoad:
    t_start_s: float
    busy_s: float = 0.0
    frames: int = 0
    feedback_done_s: float = float("nan")  # modelled end of the last feedback frame after SYNC


@dataclass
class _Slot:
    start_s: float
    end_s: float
    can_id: int
    data: bytes
    ready_s: float  # when it was ready for the wire: a slot displaced before it started waits for this again


@dataclass
class Wire:
    timing: BusTiming
    feedback_ids: frozenset[int] = frozenset()
    busy_until_s: float = float("-inf")
    period: PeriodLoad = field(default_factory=lambda: PeriodLoad(0.0))
    _ready: list[tuple[int, int, float, bytes, float]] = field(default_factory=list)  # heap of (id, seq, duration, data, ready)
    _later: list[tuple[float, int, int, float, bytes]] = field(default_factory=list)  # heap of (ready, seq, id, duration, data)
    _head: _Slot | None = None
    _seq: int = 0
    _durations: dict[tuple[int, bytes], float] = field(default_factory=dict)

    def duration(self, can_id: int, data: bytes) -> float:
        key = (can_id, data)
        d = self._durations.get(key)
        if d is None:
            d = self.timing.duration_s(can_id, data)
            if len(self._durations) < 50_000:
                self._durations[key] = d
        return d

    def submit(self, t_ready_s: float, can_id: int, data: bytes) -> None:
        """Queue one of our frames, ready to transmit at ``t_ready_s``."""
        self._seq += 1
        d = self.duration(can_id, data)
        heapq.heappush(self._later, (t_ready_s, self._seq, can_id, d, data))
        if self._head is not None and self._head.start_s > t_ready_s and can_id < self._head.can_id:
            self._requeue_head()  # a higher-priority frame arrived before the head started

    def _requeue_head(self) -> None:
        """The head, displaced before it started, back among the waiting frames - with its ready
        time: a head chosen while the wire was idle may not be ready yet (a frame queued for
        later, a ``delay`` fault), and taken as ready it would go out before its time."""
        h = self._head
        self._head = None
        self._seq += 1
        heapq.heappush(self._later, (h.ready_s, self._seq, h.can_id, h.end_s - h.start_s, h.data))

    def _next(self) -> _Slot | None:
        """The next slot on the wire (computed lazily, kept until released or displaced)."""
        if self._head is not None:
            return self._head
        if not self._ready and not self._later:
            return None
        t = self.busy_until_s
        if not self._ready:
            t = max(t, self._later[0][0])
        while self._later and self._later[0][0] <= t:
            ready, seq, cid, d, data = heapq.heappop(self._later)
            heapq.heappush(self._ready, (cid, seq, d, data, ready))
        cid, _, d, data, ready = heapq.heappop(self._ready)
        start = max(t, self.busy_until_s)
        self._head = _Slot(start, start + d, cid, data, ready)
        return self._head

    def observe_foreign(self, t_end_s: float | None, can_id: int, data: bytes) -> float:
        """A frame from another node (the master); ``t_end_s`` is when it arrived, or ``None`` in
        lockstep (then it follows the last frame). Returns its modelled end time."""
        d = self.duration(can_id, data)
        if t_end_s is None:
            t_end_s = max(self.busy_until_s, self.period.t_start_s) + d
        head = self._head
        if head is not None and head.start_s > t_end_s - d:
            self._requeue_head()  # the master's frame took the wire first: ours goes after it
        self.busy_until_s = max(self.busy_until_s, t_end_s)
        self._account(d)
        return t_end_s

    def _account(self, duration: float) -> None:
        self.period.busy_s += duration
        self.period.frames += 1

    def next_release_s(self) -> float | None:
        slot = self._next()
        return None if slot is None else slot.end_s

    def release(self, now_s: float) -> list[tuple[int, bytes, float]]:
        """Frames whose last bit has left the wire by ``now_s`` (in wire order)."""
        head = self._head
        if head is not None and head.end_s > now_s:
            return []  # the usual case: the loop looks far more often than a frame ends
        out = []
        while (slot := self._next()) is not None and slot.end_s <= now_s:
            self._head = None
            self.busy_until_s = max(self.busy_until_s, slot.end_s)
            self._account(slot.end_s - slot.start_s)
            if slot.can_id in self.feedback_ids:
                self.period.feedback_done_s = slot.end_s - self.period.t_start_s
            out.append((slot.can_id, slot.data, slot.end_s))
        return out

    def idle_at(self, t_s: float) -> bool:
        """None of our frames is on the wire or ready for it at ``t_s`` (the next, if any, starts later)."""
        slot = self._next()
        return slot is None or slot.start_s > t_s

    def new_period(self, t_sync_s: float) -> PeriodLoad:
        """Close the current SYNC period and open the next; returns the closed one."""
        done = self.period
        self.period = PeriodLoad(t_sync_s)
        return done
