"""The servo's per-cycle records (timing and task state) on their way to zenoh: the compiled
cycle hands them out as columns (``opspace_core.ServoHost.take``), whose names are the fields of
their wire schema (``bus/messages.py``: one definition); here they wait until a batch is full
and go out as one message of that many records, the rest at the end of the run."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from bus import messages

Put = Callable[[str, bytes], None]  # (topic name, payload)


class RecordBatches:
    """``sizes``: records per message, by topic (``timing``, ``task_state``)."""

    SCHEMAS = {"timing": messages.TIMING, "task_state": messages.TASK_STATE}

    def __init__(self, n: int, sizes: dict[str, int]) -> None:
        self.n = n
        self.sizes = sizes
        self._held: dict[str, list[dict[str, np.ndarray]]] = {t: [] for t in sizes}
        self._count: dict[str, int] = {t: 0 for t in sizes}

    def add(self, topic: str, cols: dict[str, np.ndarray]) -> None:
        if cols and cols["cycle"].size:
            self._held[topic].append(cols)
            self._count[topic] += int(cols["cycle"].size)

    def held(self, topic: str) -> int:
        return self._count[topic]

    def ship(self, put: Put | None, everything: bool = False) -> None:
        """The full batches (``everything``: all records held) to ``put``, one message each;
        without a publisher (``put`` None) they are dropped."""
        for topic, size in self.sizes.items():
            held = self._count[topic]
            if held < size and not (everything and held):
                continue
            cols = {k: np.concatenate([p[k] for p in self._held[topic]]) for k in self._held[topic][0]}
            r = held if everything else held - held % size
            if put is not None:
                schema = self.SCHEMAS[topic]
                for i in range(0, r, size):
                    part = {k: v[i:min(i + size, r)] for k, v in cols.items()}
                    put(topic, schema.encode(part, self.n, int(part["cycle"].size)))
            self._held[topic] = [{k: v[r:] for k, v in cols.items()}] if held - r else []
            self._count[topic] = held - r
