"""A bounded window of latencies, summarised for a process's result file (real time only).

Both levels keep one per link of the coefficient chain (joint state's SYNC -> coefficients
published -> arrived at the servo -> used), so a bench can say where a coefficient's age goes.
"""

from __future__ import annotations

import collections

import numpy as np


class LatencyWindow:
    """The last ``size`` durations in seconds; :meth:`summary_ms` gives p50 / p99 / max in ms."""

    def __init__(self, size: int = 65536) -> None:
        self._values: collections.deque[float] = collections.deque(maxlen=size)

    def append(self, seconds: float) -> None:
        self._values.append(seconds)

    def summary_ms(self) -> dict[str, float]:
        if not self._values:
            return {}
        a = np.asarray(self._values) * 1e3
        p50, p99 = np.percentile(a, [50, 99])
        return {"p50": round(float(p50), 3), "p99": round(float(p99), 3), "max": round(float(a.max()), 3),
                "n": len(a)}
