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
    holds the GIL for ~0.1 ms); the loop does it in :meth:`process`, which the real-time loop
    calls after the cycle's commands are sent, in the slack before the next deadline."""

    BACKLOG = 256  # lockstep: payloads waiting at most (a flood beyond the rate the loop decodes)
    PER_CYCLE = 2  # real time: payloads decoded per cycle at most (the newest, and one more if it is rejected)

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
        self.superseded = 0  # real time: payloads never decoded, a newer one having been taken
        # real time: seconds from the joint state's SYNC to this payload's arrival and to its use
        self.latency_s = {k: LatencyWindow() for k in ("arrived", "used")}
        self._raw: list[tuple[float, bytes]] = []
        self._cv = threading.Condition()

    def on_sample(self, sample) -> None:
        with self._cv:
            self._raw.append((time.monotonic(), sample.payload.to_bytes()))
            self._cv.notify_all()

    def process(self, limit: int | None = None) -> None:
        """Decode and validate what arrived. Lockstep: every payload, oldest first (:meth:`wait_for`
        looks them up by cycle); a backlog beyond ``BACKLOG`` drops its oldest, counted in
        ``dropped``. Real time, where only the newest set is used: the newest payload (if it is
        rejected, the next newest, up to ``limit`` decodes); the older ones are ``superseded``
        unread. A backlog of sets (after a stall of the servo, or its start-up) then costs one
        decode instead of one per set, ``limit`` a cycle, each in a cycle's slack."""
        with self._cv:
            raw, self._raw = self._raw, []
        if self.lockstep:
            if len(raw) > self.BACKLOG:
                self.dropped += len(raw) - self.BACKLOG
                del raw[: len(raw) - self.BACKLOG]
            for arrived, payload in raw:
                self._take(arrived, payload)
            return
        tries = 0
        while raw and (limit is None or tries < limit):
            arrived, payload = raw.pop()
            tries += 1
            if self._take(arrived, payload):
                self.superseded += len(raw)
                return
        if raw:  # every one tried was rejected: the older ones wait for the next call
            with self._cv:
                self._raw[:0] = raw

    def _take(self, arrived: float, payload: bytes) -> bool:
        """Decode and validate one payload; False (counted in ``rejected``, said on stderr) if it fails."""
        try:
            d = messages.COEFFICIENTS.decode(payload, expect_n=self.n)
            c = from_message(d)
            if self.need_derivatives and (c.dJ is None or c.dg is None):
                raise DecodeError("CFS1.dJ", "not evaluated (all zeros), but servo.estimator = 'second_order' "
                                  "needs dJ/dq and dg/dq (params.derivatives)")
        except DecodeError as exc:
            self.rejected[exc.reason] = self.rejected.get(exc.reason, 0) + 1
            print(f"servo: rejected coefficients: {exc}", file=sys.stderr, flush=True)
            return False
        self.received += 1
        self.latency_s["arrived"].append(arrived - d["t_eval_s"])
        self.latest = (d["t_eval_s"], c)
        if self.lockstep:
            self.by_cycle[int(d["cycle"])] = c
        return True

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
