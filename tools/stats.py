"""``opspace stats RECORDING.rrd``: cyclictest-style timing summary of a recording.

Reads the timing series the recorder wrote (rerun's own reader) and prints, per loop and
series, min / avg / p50 / p99 / p99.9 / max, the servo's deadline misses, and a histogram of
the servo's wake-up lateness; ``--json`` prints the same as JSON.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tools.recorder import HIST_EDGES_US, read_scalars

SERIES = [
    ("servo", "period", "/timing/servo/period_us", "us"),
    ("servo", "wake-up lateness", "/timing/servo/lateness_us", "us"),
    ("servo", "compute", "/timing/servo/compute_us", "us"),
    ("servo", "SYNC->feedback", "/timing/servo/feedback_latency_us", "us"),
    ("servo", "SYNC->command", "/timing/servo/command_latency_us", "us"),
    ("servo", "coefficient age", "/timing/coeff_age_ms", "ms"),
    ("params", "evaluation", "/timing/params/eval_us", "us"),
    ("params", "period", "/timing/params/period_us", "us"),
    ("bus", "load", "/timing/bus/load", ""),
    ("bus", "feedback done", "/timing/bus/feedback_done_us", "us"),
]


def summarize(path: Path) -> dict:
    data = read_scalars(path, "/timing")
    out: dict = {"recording": str(path), "series": [], "deadline_misses": None}
    for loop, name, entity, unit in SERIES:
        if entity not in data:
            continue
        v = data[entity][1]
        v = v[np.isfinite(v)]
        if v.size == 0:
            continue
        q = np.percentile(v, [50, 99, 99.9])
        out["series"].append({"loop": loop, "series": name, "unit": unit, "n": int(v.size), "min": float(v.min()),
                              "avg": float(v.mean()), "p50": float(q[0]), "p99": float(q[1]), "p999": float(q[2]),
                              "max": float(v.max())})
    if "/timing/servo/deadline_missed" in data:
        m = data["/timing/servo/deadline_missed"][1]
        out["deadline_misses"] = {"servo": int(np.nansum(m)), "cycles": int(m.size),
                                  "percent": round(100.0 * float(np.nansum(m)) / max(1, m.size), 3)}
    if "/timing/servo/lateness_us" in data:
        late = data["/timing/servo/lateness_us"][1]
        counts, _ = np.histogram(np.clip(late[np.isfinite(late)], 0, None), HIST_EDGES_US)
        out["lateness_histogram_us"] = [{"from": float(a), "to": float(b), "count": int(c)}
                                        for a, b, c in zip(HIST_EDGES_US[:-1], HIST_EDGES_US[1:], counts)]
    return out


def render(s: dict) -> str:
    lines = [f"{s['recording']}", f"{'loop':7} {'series':18} {'n':>8} {'min':>9} {'avg':>9} {'p50':>9} {'p99':>9} "
             f"{'p99.9':>9} {'max':>9}"]
    for r in s["series"]:
        lines.append(f"{r['loop']:7} {r['series'] + (' (' + r['unit'] + ')' if r['unit'] else ''):18} {r['n']:>8} "
                     + " ".join(f"{r[k]:>9.2f}" for k in ("min", "avg", "p50", "p99", "p999", "max")))
    if s.get("deadline_misses"):
        m = s["deadline_misses"]
        lines.append(f"deadline misses: servo {m['servo']} of {m['cycles']} cycles ({m['percent']} %)")
    if s.get("lateness_histogram_us"):
        lines.append("servo wake-up lateness histogram:")
        peak = max(1, max(b["count"] for b in s["lateness_histogram_us"]))
        for b in s["lateness_histogram_us"]:
            to = "inf" if b["to"] > 1e8 else f"{b['to']:.0f}"
            lines.append(f"  {b['from']:>7.0f} - {to:>6} us {b['count']:>9}  {'#' * int(40 * b['count'] / peak)}")
    return "\n".join(lines)


def main(path: Path, as_json: bool) -> int:
    s = summarize(path)
    print(json.dumps(s, indent=1) if as_json else render(s))
    return 0 if s["series"] else 1
