"""The servo's inbox of coefficient messages from the parameter level (zenoh thread -> loop)."""

from __future__ import annotations

import sys
import threading
import time

from bus import messages
from bus.errors import DecodeError
from controller.latency import LatencyWindow
from controller.params.quantities import Coefficients, from_message


class CoefficientInbox:
    """Coefficients arriving from zenoh (another thread), waiting for the loop.

    The zenoh callback only stores the raw payload (decoding and validating ~7 kB of float64
    holds the GIL for ~70 us, 0.2-0.3 ms on a slow host); the loop does it in :meth:`process`,
    which the real-time loop calls after the cycle's commands are sent, in the slack before the
    next deadline."""

    BACKLOG = 256  # payloads waiting at most (a flood beyond the rate the loop decodes)
    PER_CYCLE = 2  # real time: payloads decoded per cycle (the parameter level sends one per 2-10)

    def __init__(self, n: int, need_derivatives: bool = False, lockstep: bool = False) -> None:
        self.n = n
        self.need_derivatives = need_derivatives  # the second-order estimator: dJ/dq and dg/dq
        self.latest: tuple[float, Coefficients] | None = None  # (t_eval_s, coefficients)
        # lockstep: by the cycle of their q, for :meth:`wait_for` (which drops the older). Real
        # time uses :attr:`latest` only; kept there too, they piled up for the whole run (100 a
        # second, ~5 kB each: 1.8 GB an hour)
        self.lockstep = lockstep
        self.by_cycle: dict[int, Coefficients] = {}
        self.rejected: dict[str, int] = {}
        self.received = 0
        self.dropped = 0
        # real time: seconds from the joint state's SYNC to this payload's arrival and to its use
        self.latency_s = {k: LatencyWindow() for k in ("arrived", "used")}
        self._raw: list[tuple[float, bytes]] = []
        self._cv = threading.Condition()

    def on_sample(self, sample) -> None:
        with self._cv:
            self._raw.append((time.monotonic(), sample.payload.to_bytes()))
            self._cv.notify_all()

    def process(self, limit: int | None = None) -> None:
        """Decode and validate what arrived, at most ``limit`` payloads a call (real time: each
        ~70 us, in a cycle's slack), every one of them in the end: a malformed one is always
        counted and said. Lockstep: oldest first (:meth:`wait_for` looks them up by cycle).
        Real time: newest first, since only the newest set is used - after a stall of the
        servo, or at its start, the parameter level's latest set is used at the first call, not
        after the backlog before it; the older ones are checked in the calls that follow, and
        one accepted then does not replace a newer :attr:`latest`. A backlog beyond ``BACKLOG``
        payloads drops its oldest, counted in ``dropped``."""
        if not self._raw:  # the usual cycle (one set in 10 at 1 kHz): no lock, no copies; a set
            return  # appended meanwhile by the zenoh thread waits for the next call
        with self._cv:
            if len(self._raw) > self.BACKLOG:
                self.dropped += len(self._raw) - self.BACKLOG
                del self._raw[: len(self._raw) - self.BACKLOG]
            k = len(self._raw) if limit is None else min(limit, len(self._raw))
            if self.lockstep:
                raw, self._raw = self._raw[:k], self._raw[k:]
            else:
                raw, self._raw = self._raw[len(self._raw) - k:][::-1], self._raw[:len(self._raw) - k]
        for arrived, payload in raw:
            self._take(arrived, payload)

    def _take(self, arrived: float, payload: bytes) -> None:
        """Decode and validate one payload: accepted, or counted in ``rejected`` and said on stderr."""
        try:
            d = messages.COEFFICIENTS.decode(payload, expect_n=self.n)
            c = from_message(d)
            if self.need_derivatives and (c.dJ is None or c.dg is None):
                raise DecodeError("CFS1.dJ", "not evaluated (all zeros), but servo.estimator = 'second_order' "
                                  "needs dJ/dq and dg/dq (params.derivatives)")
        except DecodeError as exc:
            self.rejected[str(exc)] = self.rejected.get(str(exc), 0) + 1  # where (message, field) and why
            print(f"servo: rejected coefficients: {exc}", file=sys.stderr, flush=True)
            return
        self.received += 1
        self.latency_s["arrived"].append(arrived - d["t_eval_s"])
        if self.latest is None or d["t_eval_s"] >= self.latest[0]:  # (real time checks newest first)
            self.latest = (d["t_eval_s"], c)
        if self.lockstep:
            self.by_cycle[int(d["cycle"])] = c

    def wait_for(self, cycle: int, timeout: float) -> Coefficients | None:
        deadline = time.monotonic() + timeout
        while True:
            self.process()
            if cycle in self.by_cycle:
                break
            left = deadline - time.monotonic()
            if left <= 0:
                break
            with self._cv:
                if not self._raw:
                    self._cv.wait(min(left, 0.5))
        c = self.by_cycle.get(cycle)
        for old in [k for k in self.by_cycle if k < cycle]:
            del self.by_cycle[old]
        return c
