"""Fixed-size per-cycle record buffers of the servo loop (timing and task state), shipped in batches."""

from __future__ import annotations

import numpy as np


class Ring:
    """Fixed-size per-cycle records (no allocation per cycle), flushed in batches."""

    def __init__(self, columns: tuple[str, ...], size: int, vector_columns: dict[str, int] | None = None) -> None:
        self.size = size
        self.cols = {c: np.zeros(size) for c in columns}
        for c, width in (vector_columns or {}).items():
            self.cols[c] = np.zeros((size, width))
        self.i = 0

    def full(self) -> bool:
        return self.i >= self.size

    def take(self) -> dict[str, np.ndarray]:
        out = {c: v[: self.i].copy() for c, v in self.cols.items()}
        self.i = 0
        return out
