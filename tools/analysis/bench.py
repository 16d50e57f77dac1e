"""Benchmark of the analysis: a full two-link workspace average on a converged grid.

The grid is doubled (q1 x q2 = N x N/2, N = 24, 48, 96, ...) until both a0-bar and av-bar
change by less than ``tolerance`` (relative); the time reported is that of the converged grid
(the run whose result agrees with the previous one), plus the cost per configuration and the
PUMA 560 map for scale.
"""

from __future__ import annotations

import time

from tools.analysis import paper
from tools.analysis import twolink as tl


def bench_analysis(tolerance: float = 1e-3, max_n: int = 384) -> dict:
    runs = []
    n = 24
    previous = None
    while n <= max_n:
        t0 = time.perf_counter()
        s = paper.averages(tl.INITIAL, n, n // 2)
        seconds = time.perf_counter() - t0
        runs.append({"grid": [n, n // 2], "points": s["points"], "seconds": round(seconds, 3),
                     "a0_bar": round(s["a0_bar"], 4), "av_bar": round(s["av_bar"], 4),
                     "us_per_configuration": round(1e6 * seconds / s["points"], 1)})
        if previous is not None and all(abs(s[k] / previous[k] - 1) < tolerance for k in ("a0_bar", "av_bar")):
            break
        previous, n = s, n * 2
    converged = runs[-1]
    from tools.analysis import puma
    t0 = time.perf_counter()
    maps = puma.maps(n2=41, n3=41)
    puma_s = time.perf_counter() - t0
    return {"seconds": converged["seconds"], "converged_grid": converged["grid"], "tolerance": tolerance,
            "runs": runs, "puma560_map_41x41_seconds": round(puma_s, 3),
            "puma560_us_per_configuration": round(1e6 * puma_s / maps["summary"]["points"], 1)}
