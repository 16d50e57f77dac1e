"""One campaign case: a deterministic lockstep run in one process (tools/inprocess.py), and its row.

A row is what the report says, flattened: the case's id, seed and axis values, ``ok``, each
segment's errors and saturation, the faults, the servo's and the emulator's counters. Nothing of
the wall clock is in it, so a case gives the same row wherever and whenever it runs (a worker of a
Dask cluster, a rerun alone); its time goes beside the row, in the results file's ``wall_s``.
"""

from __future__ import annotations

import math
import time
from typing import Any

from tools.campaign.spec import Case, resolve_case

# a segment's report fields that go into the row, as (row suffix, path in the segment)
SEGMENT_FIELDS = (("pos_rms_mm", ("pos_err_mm", "rms")), ("pos_max_mm", ("pos_err_mm", "max")),
                  ("ori_rms_deg", ("ori_err_deg", "rms")), ("force_rms_N", ("force", "force_err_N", "rms")),
                  ("saturated_cycles", ("torque_saturated_cycles",)))


def run_case(case_json: dict) -> dict:
    """The case's row and its report (what a worker returns), from :meth:`Case.to_json`."""
    from tools.inprocess import run_in_process
    case = Case.from_json(case_json)
    t = time.monotonic()
    scenario, stack = resolve_case(case.scenario, case.base_dir, case.scenario.get("name", "case"), f"case {case.id}")
    report = run_in_process(stack, scenario, None)
    return {"row": row_of(case, report), "report": report, "wall_s": round(time.monotonic() - t, 3)}


def _get(d: dict, path: tuple[str, ...]) -> Any:
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def row_of(case: Case, report: dict) -> dict:
    row: dict[str, Any] = {"case": case.id, "index": case.index, "seed": case.seed}
    row.update(case.values)
    faults = report.get("faults", [])
    row["ok"] = bool(report["ok"])
    row["faults"] = len(faults)
    row["first_fault"] = faults[0].get("reason", "") if faults else ""
    worst = 0.0
    for seg in report.get("segments", []):
        name = seg["name"]
        row[f"{name}.done"] = not seg.get("missing", False)
        for suffix, path in SEGMENT_FIELDS:
            v = _get(seg, path)
            if v is not None:
                row[f"{name}.{suffix}"] = v
        row[f"{name}.violations"] = len(seg.get("violations", []))
        rms = _get(seg, ("pos_err_mm", "rms"))
        if isinstance(rms, (int, float)) and math.isfinite(rms):
            worst = max(worst, rms)
    row["worst_pos_rms_mm"] = worst
    for process, counters in report.get("counters", {}).items():
        for k, v in counters.items():
            if isinstance(v, (int, float)):
                row[f"{process}.{k}"] = v
    return row
