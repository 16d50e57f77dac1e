"""The parameter level's coefficient messages into the compiled servo (a zenoh thread -> the core).

Each message is decoded and validated where it arrives (``bus.messages.COEFFICIENTS``,
``controller.params.quantities.from_message``): a malformed one is counted under where and why
and said, never handed over. A valid one goes to the core's inbox - by the cycle of its q in
lockstep (the core waits for the set of cycle k - d), as the newest set in real time (the core
takes it at its next cycle). The loop thread never decodes, and never waits on the interpreter.
"""

from __future__ import annotations

import sys
import time

from bus import messages
from bus.errors import DecodeError
from controller.latency import LatencyWindow
from controller.params.quantities import Coefficients, from_message


def core_coefficients(c: Coefficients) -> dict:
    """The fields the core's ``offer_coefficients`` takes."""
    return {"q": c.q, "p_WE": c.p_WE, "R_WE": c.R_WE, "J6": c.J6, "Lambda6": c.Lambda6, "P6": c.P6, "B6": c.B6,
            "C6": c.C6, "Lambda3": c.Lambda3, "P3": c.P3, "B3": c.B3, "C3": c.C3, "Bj": c.Bj, "Cj": c.Cj, "g": c.g,
            "A": c.A, "A_inv": c.A_inv, "sigma_min6": c.sigma_min6, "singular_dims6": c.singular_dims6,
            "dJ": None if c.dJ is None else c.dJ.copy(order="C"), "dg": c.dg}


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
            c = from_message(d)
            if self.need_derivatives and (c.dJ is None or c.dg is None):
                raise DecodeError("CFS1.dJ", "not evaluated (all zeros), but servo.estimator = 'second_order' "
                                  "needs dJ/dq and dg/dq (params.derivatives)")
        except DecodeError as exc:
            self.rejected[str(exc)] = self.rejected.get(str(exc), 0) + 1  # where (message, field) and why
            print(f"servo: rejected coefficients: {exc}", file=sys.stderr, flush=True)
            return
        self.received += 1
        self.arrived_s.append(arrived - d["t_eval_s"])
        self.host.offer_coefficients(int(d["cycle"]), float(d["t_eval_s"]), core_coefficients(c), self.lockstep)
