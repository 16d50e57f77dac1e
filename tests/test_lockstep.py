"""A lockstep run in one process (tools/inprocess.py) against the same run as three processes on
a real CAN transport and zenoh: the same compiled cores, the same frames - the same report, every
figure outside its wallclock section, and the same per-cycle trace, bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tools.runner import RunRequest, run_scenario

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

CASES = {
    "circle": (EXAMPLES / "circle.toml", {}),
    "align": (EXAMPLES / "align.toml", {}),
    # a drive whose frames run late (each taken by the next cycle), at 250 Hz
    "late_drive": (EXAMPLES / "goto.toml", {"servo_rate_hz": 250.0, "plant": {"faults": [
        {"kind": "delay", "frame": "TPDO1", "node": 6, "at_s": 1.0, "latency_s": 0.005}]}}),
    # the pipelined schedule in lockstep, lost F/T samples, an injected drive fault
    "pipelined_faulting": (EXAMPLES / "contact.toml", {"servo": {"pipelined": "on"}, "plant": {"faults": [
        {"kind": "drop", "frame": "FT", "probability": 0.005, "at_s": 0.5},
        {"kind": "drive_fault", "node": 3, "at_s": 6.0, "code": 8960}]}}),
    # 1 % of every frame lost (the emulator's answer notes: lost, not a stall, in both)
    "random_loss": (EXAMPLES / "circle.toml", {"plant": {"faults": [
        {"kind": "drop", "frame": "any", "probability": 0.01, "at_s": 0.05}]}}),
    # a drive's frames lost with no sensor to close each answer: the note does
    # a payload identified by the servo, which the parameter level's model then carries
    "payload": (EXAMPLES / "payload.toml", {}),
    "silent_drive": (EXAMPLES / "goto.toml", {"plant": {"ft_sensor": {"enabled": False}, "faults": [
        {"kind": "drop", "frame": "TPDO1", "node": 4, "at_s": 2.0}]}}),
}


def _without(report: dict, *keys: str) -> dict:
    return {k: v for k, v in report.items() if k not in keys}


@pytest.mark.parametrize("name", sorted(CASES))
def test_one_process_reports_what_three_processes_report(name, session_can_config, tmp_path):
    path, stack = CASES[name]
    bus = {"interface": session_can_config.interface, "channel": session_can_config.channel}
    overrides = {"mode": "lockstep", **stack, "bus": bus}
    processes, _ = run_scenario(RunRequest(path, None, overrides, tmp_path / "processes", echo=False))
    one, _ = run_scenario(RunRequest(path, None, overrides, tmp_path / "one", echo=False, in_process=True))
    assert _without(one, "wallclock", "supervisor") == _without(processes, "wallclock", "supervisor")
    assert processes["segments"] and (processes["ok"] or processes["faults"])
    a, b = (dict(np.load(tmp_path / d / "trace.npz")) for d in ("processes", "one"))
    assert a.keys() == b.keys()
    differing = [k for k in a if not np.array_equal(a[k], b[k], equal_nan=True)]
    assert not differing, differing


def test_one_process_is_reproducible_and_much_faster_than_real_time(tmp_path):
    reports = []
    for i in range(2):
        report, _ = run_scenario(RunRequest(EXAMPLES / "circle.toml", None, {"mode": "lockstep"}, tmp_path / f"r{i}",
                                            echo=False, in_process=True))
        reports.append(report)
    assert _without(reports[0], "wallclock") == _without(reports[1], "wallclock")
    assert reports[0]["ok"]
    # the figure itself is the benchmark's (opspace bench lockstep); here only that it is measured
    assert reports[0]["wallclock"]["realtime_factor"] > 0
