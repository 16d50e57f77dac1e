"""servo-result.json: what a servo run did - ok, its faults and rejections, its counters, its
coefficients, where its cycles' time went - from the compiled core's results (a process's or a
run in one process's)."""

from __future__ import annotations

import numpy as np

from controller.servo.phases import phase_summary, slowest_summary


def summary_ms(values: np.ndarray) -> dict:
    """p50 / p99 / max in ms of durations in s (``{}`` when there are none)."""
    if not np.asarray(values).size:
        return {}
    a = np.asarray(values) * 1e3
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3), "max": round(float(a.max()), 3), "n": int(a.size)}


def servo_result(res: dict, *, lockstep: bool, scenario: bool, coefficients: dict, error: str = "") -> dict:
    """``res``: the core's ``results()``; ``coefficients``: received, rejected, and in real time the
    arrival latencies' summary (the use latencies are the core's)."""
    coeffs = dict(coefficients)
    arrived = coeffs.pop("arrived_ms", {})
    coeffs.setdefault("dropped", 0)
    coeffs["latency_ms"] = None if lockstep else {"arrived": arrived, "used": summary_ms(res["used_latency_s"])}
    out = {"ok": res["ok"], "faults": list(res["faults"]), "rejections": list(res["rejections"]),
           "t0_monotonic_s": None if lockstep else res["t0"],  # timing.npz times are from here
           "lead_s": res["lead_s"],  # a cycle starts this long before its SYNC deadline (scheduled_s)
           "loop_s": round(res["loop_s"], 6),  # the loop's wall time, first cycle to last
           "counters": dict(res["counters"]), "master": dict(res["master"]), "coefficients": coeffs,
           "slowest_cycles": slowest_summary(res["slowest"]), "phase_us": phase_summary(res["phase_window_s"]),
           "mode": res["mode"], "segments": res["segments"]}
    if res["pending"] and res["mode"] != "FAULT" and scenario:
        out["ok"] = False
        out["faults"].append({"cycle": int(res["counters"]["cycles"]), "reason": "stopped before the scenario ended"})
    if error:
        out["ok"] = False
        out["faults"].append({"cycle": int(res["counters"]["cycles"]), "reason": f"the servo loop failed: {error}"})
    return out
