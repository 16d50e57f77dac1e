"""The parameter level's coefficient messages into the compiled servo (a zenoh thread -> the core).

Each message is decoded and validated where it arrives (``bus.messages.COEFFICIENTS``,
``controller.params.quantities.check_message``): a malformed one is counted under where and why
and said, never handed over. A valid one goes to the core's inbox as its body (the core reads the
fields in the schema's order) - by the cycle of its q in lockstep (the core waits for the set of
cycle k - d), as the newest set in real time (the core takes it at its next cycle). The loop
thread never decodes, and never waits on the interpreter.
"""

from __future__ import annotations

import sys
import time

from bus import messages
from bus.errors import DecodeError
from controller.latency import LatencyWindow
from controller.params.quantities import FIELDS, check_message


class CoefficientFeed:
    """``host`` takes the sets (``opspace_core.ServoHost``)."""

    def __init__(self, host, n: int, need_derivatives: bool = False, lockstep: bool = False) -> None:
        self.host = host
        self.n = n
        self.need_derivatives = need_derivatives  # the second-order estimator: dJ/dq and dg/dq
        self.lockstep = lockstep
        self.rejected: dict[str, int] = {}
        self.received = 0
        # real time: seconds from the joint state's SYNC to this set's arrival
        self.arrived_s = LatencyWindow()

    def on_sample(self, sample) -> None:
        """zenoh's callback."""
        self.take(time.monotonic(), sample.payload.to_bytes())

    def take(self, arrived: float, payload: bytes) -> None:
        try:
            d = messages.COEFFICIENTS.decode(payload, expect_n=self.n)
            check_message(d)
            # all zeros: not evaluated (params.derivatives)
            if self.need_derivatives and not (d["dJ"].any() and d["dg"].any()):
                raise DecodeError("CFS1.dJ", "not evaluated (all zeros), but servo.estimator = 'second_order' "
                                  "needs dJ/dq and dg/dq (params.derivatives)")
        except DecodeError as exc:
            self.rejected[str(exc)] = self.rejected.get(str(exc), 0) + 1  # where (message, field) and why
            print(f"servo: rejected coefficients: {exc}", file=sys.stderr, flush=True)
            return
        self.received += 1
        self.arrived_s.append(arrived - d["t_eval_s"])
        self.host.offer_coefficients(int(d["cycle"]), float(d["t_eval_s"]), self.n,
                                     messages.COEFFICIENTS.body_of(payload), FIELDS, self.lockstep)
