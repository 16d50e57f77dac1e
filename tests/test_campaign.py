"""Campaigns (tools/campaign): a campaign file resolved into validated cases, run on real Dask
clusters (a LocalCluster, and a scheduler with two workers as separate processes on loopback, one
of them killed mid-campaign), with real in-process lockstep runs: rows that repeat, a case rerun
alone, a stopped campaign resumed."""

from __future__ import annotations

import csv
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from bus.errors import ConfigError
from tools.campaign.schedule import rerun, run_campaign
from tools.campaign.spec import load_campaign

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
BIN = Path(sys.executable).parent
SCENARIO = """name = "short"
initial_q = "qn"
[acceptance]
max_pos_rms_mm = 1.0
[[task]]
kind = "hold"
name = "hold"
duration_s = 0.2
[[task]]
kind = "goto"
name = "goto"
offset_m = [0.0, 0.05, 0.0]
duration_s = 0.4
"""


def _campaign(tmp_path: Path, axes: str, head: str = "", base: str = "") -> Path:
    (tmp_path / "short.toml").write_text(SCENARIO)
    path = tmp_path / "c.toml"
    path.write_text(f'[campaign]\nname = "t"\nscenario = "short.toml"\n{head}\n{base}\n[axes]\n{axes}\n')
    return path


# from 50 ms on: the loss of a start-up frame (NMT start, the sensor's bias) is another study
LOSS_BASE = '[base.stack.plant]\nfaults = [{kind = "drop", frame = "any", probability = 0.0, at_s = 0.05}]\n'
MATRIX = ('"stack.plant.payload_kg" = [0.0, 3.0]\n"stack.plant.faults[0].probability" = [0.0, 0.02]\n'
          '"stack.servo_rate_hz" = [500.0, 1000.0]\n')


@pytest.mark.parametrize("axes, head, message", [
    ('"stack.plant.payload_kgg" = [1.0]', "", "axis stack.plant.payload_kgg = 1.0: unknown option plant.payload_kgg"),
    ('"stack.servo_rate_hz" = [500.0, 5000.0]', "", "axis stack.servo_rate_hz = 5000.0: servo_rate_hz: 5000.0"),
    ('"stack.plant.payload_kg" = ["heavy"]', "", "axis stack.plant.payload_kg = 'heavy': plant.payload_kg: expected a number"),
    ('"stack.plant.faults[0].probability" = [0.1]', "", "axis 'stack.plant.faults[0].probability': stack.plant.faults[0] does not exist"),
    ('"stack.plant.payload_kg" = {uniform = [0.0, 1.0]}', "", "a uniform draw needs mode = \"random\""),
    ('"stack.plant.payload_kg" = [1.0]', 'mode = "random"', "campaign.samples"),
    ('"task[5].duration_s" = [1.0]', "", "task[5] does not exist"),
])
def test_a_bad_campaign_is_refused_before_anything_runs_naming_the_axis(tmp_path, axes, head, message):
    with pytest.raises(ConfigError) as exc:
        load_campaign(_campaign(tmp_path, axes, head))
    assert message in str(exc.value), str(exc.value)


def test_a_combination_that_cannot_run_is_refused_naming_the_case(tmp_path):
    """Each value alone resolves (classic CAN at the base's 250 Hz; 1 kHz on CAN FD), together
    they do not fit the classic bus's wire."""
    path = _campaign(tmp_path, '"stack.bus.fd" = [false]\n"stack.servo_rate_hz" = [1000.0]',
                     base="[base.stack]\nservo_rate_hz = 250.0\n")
    with pytest.raises(ConfigError) as exc:
        load_campaign(path)
    assert "case 0 (stack.bus.fd = False, stack.servo_rate_hz = 1000.0)" in str(exc.value), str(exc.value)
    assert "this bus carries at most 687 Hz" in str(exc.value)


def test_a_grid_is_every_combination_and_random_samples_repeat_with_their_seed(tmp_path):
    grid = load_campaign(_campaign(tmp_path, MATRIX, base=LOSS_BASE))
    assert len(grid.cases) == 8 and len({json.dumps(c.values, sort_keys=True) for c in grid.cases}) == 8
    assert [c.id for c in grid.cases] == [f"c{i}" for i in range(8)]
    c = grid.cases[5]  # payload 3, loss 0, 1 kHz
    assert c.values == {"stack.plant.payload_kg": 3.0, "stack.plant.faults[0].probability": 0.0,
                        "stack.servo_rate_hz": 1000.0}
    assert c.scenario["stack"]["plant"]["payload_kg"] == 3.0 and c.scenario["stack"]["servo_rate_hz"] == 1000.0
    assert c.scenario["stack"]["plant"]["seed"] == c.seed == 5
    axes = '"stack.plant.payload_kg" = {uniform = [0.0, 2.0]}\n"stack.servo_rate_hz" = [500.0, 1000.0]\n'
    a, b = (load_campaign(_campaign(tmp_path, axes, 'mode = "random"\nsamples = 6\nseed = 7')) for _ in range(2))
    assert [x.values for x in a.cases] == [x.values for x in b.cases] and len(a.cases) == 6
    assert all(0.0 <= x.values["stack.plant.payload_kg"] <= 2.0 for x in a.cases)
    assert [x.seed for x in a.cases] == [7 * 1_000_003 + i for i in range(6)]
    assert a.digest() == b.digest() != grid.digest()


def test_a_row_flattens_each_segment_s_figures_and_the_counters():
    """row_of on a report's shape (pure): the position and orientation errors, a force task's
    force error (under its "force" table), saturation, violations, the counters."""
    from tools.campaign.cases import row_of
    from tools.campaign.spec import Case
    report = {"ok": False, "faults": [{"reason": "x"}], "counters": {"servo": {"cycles": 10, "rejected_samples": 2}},
              "segments": [
                  {"name": "press", "cycles": 5, "pos_err_mm": {"rms": 0.2, "max": 0.4}, "ori_err_deg": {"rms": 0.01},
                   "torque_saturated_cycles": 1, "violations": ["a", "b"], "force": {"force_err_N": {"rms": 0.3}}},
                  {"name": "lift", "cycles": 0, "missing": True, "torque_saturated_cycles": 0, "violations": ["none"]}]}
    row = row_of(Case("c1", 1, 7, {"stack.plant.payload_kg": 1.0}, {}, ""), report)
    assert row == {"case": "c1", "index": 1, "seed": 7, "stack.plant.payload_kg": 1.0, "ok": False, "faults": 1,
                   "first_fault": "x", "press.done": True, "press.pos_rms_mm": 0.2, "press.pos_max_mm": 0.4,
                   "press.ori_rms_deg": 0.01, "press.force_rms_N": 0.3, "press.saturated_cycles": 1,
                   "press.violations": 2, "lift.done": False, "lift.saturated_cycles": 0, "lift.violations": 1,
                   "worst_pos_rms_mm": 0.2, "servo.cycles": 10, "servo.rejected_samples": 2}


def _rows(out: Path) -> list[dict]:
    with open(out / "results.csv") as f:
        return list(csv.DictReader(f))


def test_a_campaign_on_a_local_cluster_gives_the_same_rows_twice_and_for_a_case_rerun_alone(tmp_path, capsys):
    campaign = load_campaign(_campaign(tmp_path, MATRIX, base=LOSS_BASE))
    s1, rc1 = run_campaign(campaign, tmp_path / "one", workers=2)
    s2, rc2 = run_campaign(campaign, tmp_path / "two", workers=2)
    assert rc1 == rc2 == 0 and s1["done"] == s2["done"] == 8 and s1["errors"] == 0
    assert (tmp_path / "one" / "results.csv").read_bytes() == (tmp_path / "two" / "results.csv").read_bytes()
    rows = _rows(tmp_path / "one")
    assert [r["case"] for r in rows] == [f"c{i}" for i in range(8)]
    by = {(float(r["stack.plant.payload_kg"]), float(r["stack.plant.faults[0].probability"]),
           float(r["stack.servo_rate_hz"])): r for r in rows}
    # the unknown 3 kg payload fails the 1 mm bound; 2 % frame loss alone does not end the run
    assert by[(0.0, 0.0, 1000.0)]["ok"] == "True" and by[(3.0, 0.0, 1000.0)]["ok"] == "False"
    lossy = by[(0.0, 0.02, 1000.0)]
    assert lossy["faults"] == "0" and int(lossy["servo.feedback_incomplete"]) > 0, lossy
    assert float(by[(3.0, 0.0, 1000.0)]["worst_pos_rms_mm"]) > float(by[(0.0, 0.0, 1000.0)]["worst_pos_rms_mm"])
    table = pq.read_table(tmp_path / "one" / "results.parquet").to_pylist()
    assert [t["case"] for t in table] == [r["case"] for r in rows] and table[3]["ok"] == (rows[3]["ok"] == "True")
    summary = json.loads((tmp_path / "one" / "summary.json").read_text())
    assert summary["ok"] == sum(r["ok"] == "True" for r in rows)
    assert all((tmp_path / "one" / p).stat().st_size > 0 for p in summary["plots"]) and len(summary["plots"]) == 6
    result, rc = rerun(tmp_path / "one", "c6")
    assert rc == 0 and "the same row as the campaign's" in capsys.readouterr().out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_rows(path: Path, n: int, proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists() and len(path.read_text().splitlines()) >= n:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError(f"no {n} rows in {path}")


def _campaign_cmd(*args: str) -> list[str]:
    return [str(BIN / "opspace"), "campaign", *args]


def test_a_stopped_campaign_keeps_its_rows_and_resumes_with_the_rest(tmp_path):
    path = _campaign(tmp_path, MATRIX, base=LOSS_BASE)
    out = tmp_path / "out"
    proc = subprocess.Popen(_campaign_cmd(str(path), "--out", str(out), "--workers", "1"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _wait_rows(out / "results.jsonl", 2, proc)
    proc.send_signal(signal.SIGINT)
    text, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, text
    kept = [json.loads(x)["row"]["case"] for x in (out / "results.jsonl").read_text().splitlines()]
    assert 2 <= len(kept) < 8 and "go on with --resume" in text
    refused = subprocess.run(_campaign_cmd(str(path), "--out", str(out)), capture_output=True, text=True)
    assert refused.returncode == 2 and "--resume to go on with it" in refused.stderr
    done = subprocess.run(_campaign_cmd(str(path), "--out", str(out), "--resume"), capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    cases = [json.loads(x)["row"]["case"] for x in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(cases) == [f"c{i}" for i in range(8)] and cases[:len(kept)] == kept  # each once
    local, _ = run_campaign(load_campaign(path), tmp_path / "local", workers=2)
    assert (out / "results.csv").read_bytes() == (tmp_path / "local" / "results.csv").read_bytes()


def test_on_a_dask_cluster_a_worker_killed_mid_campaign_loses_no_case_and_counts_none_twice(tmp_path):
    """A scheduler and two workers as separate processes on loopback (`dask scheduler`, `dask
    worker`), the campaign given --scheduler: one worker is killed (SIGKILL) once rows come; the
    other runs what it held, and the rows equal a local cluster's."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard", "--dashboard-address", "127.0.0.1:0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen([str(BIN / "dask"), "worker", address, "--nthreads", "1", "--nworkers", "1",
                                           "--no-nanny", "--host", "127.0.0.1", "--no-dashboard"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path))
        axes = MATRIX + '"stack.plant.payload_com_m[2]" = [0.0, 0.05]\n'
        path = _campaign(tmp_path, axes, base=LOSS_BASE + "payload_com_m = [0.0, 0.0, 0.0]\n")
        out = tmp_path / "cluster"
        run = subprocess.Popen(_campaign_cmd(str(path), "--out", str(out), "--scheduler", address),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        _wait_rows(out / "results.jsonl", 2, run)
        procs[1].kill()
        text, _ = run.communicate(timeout=300)
        assert run.returncode == 0, text
        cases = [json.loads(x)["row"]["case"] for x in (out / "results.jsonl").read_text().splitlines()]
        assert sorted(cases) == sorted(f"c{i:02d}" for i in range(16)), cases
        assert procs[1].poll() is not None and procs[2].poll() is None  # the other worker did the rest
        local, _ = run_campaign(load_campaign(path), tmp_path / "local", workers=2)
        assert (out / "results.csv").read_bytes() == (tmp_path / "local" / "results.csv").read_bytes()
    finally:
        for p in procs:
            p.kill()
            p.wait()
