"""Where the servo cycle's time goes (controller/servo/phases.py's summaries of the compiled
cycle's phase marks): the summaries on known windows, and a real run's figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controller.servo.phases import PHASES, phase_summary, slowest_summary


def test_percentiles_cover_each_phase_and_the_cpu_time():
    assert phase_summary(np.zeros((0, len(PHASES) + 1))) == {}
    k = np.arange(1, 65)
    window = np.zeros((64, len(PHASES) + 1))
    window[:, PHASES.index("drain")] = 10e-6
    window[:, PHASES.index("law")] = (k + 36) * 1e-6  # cycles 37..100
    window[:, -1] = 100e-6
    pc = phase_summary(window)
    assert set(pc) == {*PHASES, "cpu"}
    assert pc["drain"] == {"p50": 10.0, "p99": 10.0}
    assert pc["law"]["p50"] == pytest.approx(68.5)
    assert pc["collect"] == {"p50": 0.0, "p99": 0.0}
    assert pc["cpu"]["p50"] == pytest.approx(100.0)


def test_the_slowest_cycles_in_us_by_phase():
    phases = [0.0] * len(PHASES)
    phases[PHASES.index("drain")], phases[PHASES.index("law")] = 10e-6, 100e-6
    (s,) = slowest_summary([(110e-6, 100, phases, 5e-6)])
    assert s == {"cycle": 100, "total_us": 110, "cpu_us": 5, "phases_us": {**dict.fromkeys(PHASES, 0), "drain": 10, "law": 100}}


def test_a_runs_phases_are_each_cycles_and_the_slowest_come_slowest_first(tmp_path):
    from tools.runner import RunRequest, run_scenario
    repo = Path(__file__).resolve().parents[1]
    report, _ = run_scenario(RunRequest(repo / "examples" / "goto.toml", None, {"mode": "lockstep"}, tmp_path, None,
                                        False, None, in_process=True))
    import json
    servo = json.loads((tmp_path / "servo-result.json").read_text())
    pc = servo["phase_us"]
    assert set(pc) == {*PHASES, "cpu"}
    assert all(v["p50"] <= v["p99"] for v in pc.values())
    assert pc["law"]["p50"] > 0 and pc["collect"]["p50"] > 0  # lockstep marks no "ahead" (no deadline to wait for)
    assert pc["ahead"] == {"p50": 0.0, "p99": 0.0}
    slow = servo["slowest_cycles"]
    assert len(slow) == 10 and [s["total_us"] for s in slow] == sorted((s["total_us"] for s in slow), reverse=True)
    assert all(abs(sum(s["phases_us"].values()) - s["total_us"]) <= len(PHASES) for s in slow)
