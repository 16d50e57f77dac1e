"""The servo's per-cycle records (timing and task state): fixed-size rings whose columns are the
fields of their wire schema (``bus/messages.py``: one definition), shipped as one batch when full
by the loop's background work, never on its deadline path. Nothing is allocated per cycle."""

from __future__ import annotations

from typing import Callable

import numpy as np

from bus import messages

Put = Callable[[str, bytes], None]  # (topic name, payload)


class Ring:
    """``size`` records of ``schema`` for ``n`` joints; write row :attr:`i` of :attr:`cols`, then
    :meth:`advance`."""

    def __init__(self, schema: messages.Schema, n: int, size: int) -> None:
        self.schema = schema
        self.n = n
        self.size = size
        self.cols = {f.name: np.zeros(f.shape(n, size)) for f in schema.fields}
        self.i = 0

    def advance(self) -> None:
        self.i += 1

    def full(self) -> bool:
        return self.i >= self.size

    def take(self) -> dict[str, np.ndarray]:
        """The records held (copies), oldest first; the ring is empty afterwards."""
        out = {c: v[: self.i].copy() for c, v in self.cols.items()}
        self.i = 0
        return out

    def encode(self) -> bytes | None:
        """The records held as one batch message (None when empty); the ring is empty afterwards."""
        if not self.i:
            return None
        r = self.i
        return self.schema.encode(self.take(), self.n, r)


class CycleRecords:
    """The timing ring (topic ``timing``) and the task ring (``task_state``) of one servo loop."""

    def __init__(self, n: int, timing_batch: int, task_batch: int) -> None:
        self.timing = Ring(messages.TIMING, n, timing_batch)
        self.tasks = Ring(messages.TASK_STATE, n, task_batch)
        self._rings = {"timing": self.timing, "task_state": self.tasks}

    def ship(self, put: Put | None, everything: bool = False) -> None:
        """Hand the full rings (``everything``: all records held) to ``put`` as one batch each;
        without a publisher (``put`` None) they are dropped."""
        for topic, ring in self._rings.items():
            if ring.full() or (everything and ring.i):
                payload = ring.encode() if put is not None else None
                ring.i = 0
                if payload is not None:
                    put(topic, payload)
