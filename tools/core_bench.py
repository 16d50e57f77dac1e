"""``opspace bench core``: the compiled core against what it replaced, measured in one run.

* the coefficient set (eq. 9-13, 22-26 at one q): pinocchio's C++ in the core alone, the same
  through the Python API the parameter level calls (``ModelQuantities.evaluate``: the core and
  its arrays), and the numpy / pinocchio-binding implementation that is now the test oracle
  (tests/oracles/quantities.py), on the same random configurations;
* lockstep ``examples/circle.toml``: in one process (``--in-process``) and as the three processes,
  the simulated time over the servo loop's wall time (its first cycle's start to its last's, from
  ``timing.npz``; ``wallclock.realtime_factor`` in the report) and the whole command's; with ``--baseline DIR`` (a checkout of other code with its own ``.venv``, e.g. a
  worktree of the commit before the core) the same multi-process run of that code, and the ratio;
* the wire: one cycle's frames (bus/budget.py) against the period at 1 and 2 kHz on CAN FD 1/5
  Mbit/s - what a rate can be before any CPU is spent.

The host's speed (tools/host.py's yardstick) is measured before and after and printed with the
figures: compare only within one run.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bus.budget import cycle_frames, cycle_wire_s
from bus.timing import BusTiming
from tools.host import speeds

REPO = Path(__file__).resolve().parents[1]
CIRCLE = REPO / "examples" / "circle.toml"


def _per_call_us(fn, qs: list[np.ndarray]) -> float:
    fn(qs[0])
    t = time.perf_counter()
    for q in qs:
        fn(q)
    return round((time.perf_counter() - t) / len(qs) * 1e6, 2)


def bench_coefficients(samples: int = 2000, seed: int = 0) -> dict:
    from controller.params.quantities import ModelQuantities
    from robots.description import load_robot
    from tests.oracles.quantities import PythonQuantities
    robot = load_robot()
    rng = np.random.default_rng(seed)
    lo, hi = robot.model.lowerPositionLimit, robot.model.upperPositionLimit
    qs = [rng.uniform(lo, hi) for _ in range(samples)]
    compiled, oracle = ModelQuantities(robot), PythonQuantities(robot)
    frame, policy = compiled.frame, compiled._policy
    out = {"samples": samples,
           "core_us": _per_call_us(lambda q: compiled.core.time_evaluate(q, frame, policy, True, 1), qs),
           "model_quantities_us": _per_call_us(lambda q: compiled.evaluate(q), qs),
           "python_oracle_us": _per_call_us(lambda q: oracle.evaluate(q), qs[: max(50, samples // 10)])}
    out["oracle_over_core"] = round(out["python_oracle_us"] / out["core_us"], 1)
    out["oracle_over_model_quantities"] = round(out["python_oracle_us"] / out["model_quantities_us"], 1)
    return out


def _lockstep_run(python: str, cwd: Path, out: Path, in_process: bool) -> dict:
    cmd = [python, "-m", "tools.cli", "run", str(cwd / "examples" / "circle.toml"), "--lockstep", "--out", str(out)]
    t = time.monotonic()
    proc = subprocess.run(cmd + (["--in-process"] if in_process else []), cwd=cwd, capture_output=True, text=True,
                          timeout=600)
    wall_s = time.monotonic() - t
    report_file = out / "report.json"
    if proc.returncode != 0 or not report_file.exists():
        return {"error": f"exit {proc.returncode}: {(proc.stdout + proc.stderr)[-400:]}"}
    report = json.loads(report_file.read_text())
    simulated_s = report["counters"]["servo"]["cycles"] / report["servo_rate_hz"]
    # the servo loop's wall time from its records, the same quantity for any version of the code:
    # in lockstep each cycle's woke_s is the host's monotonic time as the cycle began
    with np.load(out / "timing.npz") as t:
        cycles_s = float(t["woke_s"][-1] - t["woke_s"][0])
    return {"ok": report["ok"], "simulated_s": round(simulated_s, 3), "command_s": round(wall_s, 3),
            "run_s": report["wallclock"].get("run_s"), "cycles_s": round(cycles_s, 3),
            "realtime_factor": round(simulated_s / cycles_s, 1)}


def _median_of(runs: list[dict]) -> dict:
    good = [r for r in runs if "error" not in r]
    if not good:
        return runs[0]
    out = dict(good[0])
    for key in ("command_s", "run_s", "cycles_s", "realtime_factor"):
        values = [r[key] for r in good if r.get(key) is not None]
        out[key] = round(statistics.median(values), 3) if values else None
    out["runs"] = len(good)
    return out


def bench_lockstep(out_dir: Path, baseline: Path | None, repeats: int = 3) -> dict:
    py = sys.executable
    out: dict = {"scenario": "examples/circle.toml",
                 "in_process": _median_of([_lockstep_run(py, REPO, out_dir / f"in-process-{i}", True)
                                           for i in range(repeats)]),
                 "processes": _median_of([_lockstep_run(py, REPO, out_dir / f"processes-{i}", False)
                                          for i in range(repeats)])}
    if baseline is not None:
        base_py = baseline / ".venv" / "bin" / "python"
        if not base_py.exists():
            out["baseline"] = {"error": f"{base_py} does not exist (run make test there first)"}
        else:
            base = _median_of([_lockstep_run(str(base_py), baseline, out_dir / f"baseline-{i}", False)
                               for i in range(repeats)])
            base["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=baseline, capture_output=True,
                                            text=True).stdout.strip()
            out["baseline"] = base
            if "error" not in base:
                out["baseline_over_this"] = {
                    "cycles_processes": round(base["cycles_s"] / out["processes"]["cycles_s"], 1),
                    "cycles_in_process": round(base["cycles_s"] / out["in_process"]["cycles_s"], 1),
                    "command_processes": round(base["command_s"] / out["processes"]["command_s"], 2),
                    "command_in_process": round(base["command_s"] / out["in_process"]["command_s"], 2)}
    return out


def bench_wire(n_drives: int = 6) -> dict:
    timing = BusTiming(1_000_000.0, True, 5_000_000.0)
    wire_s = cycle_wire_s(timing, n_drives)
    return {"bus": "CAN FD 1000k/5000k", "frames": len(cycle_frames(n_drives)), "cycle_wire_us": round(wire_s * 1e6, 1),
            "load": {str(rate): round(wire_s * rate, 3) for rate in (1000, 2000)},
            "highest_rate_hz": int(1.0 / wire_s)}


def bench_core(out_dir: Path, baseline: Path | None = None) -> dict:
    before = speeds()
    result = {"coefficients": bench_coefficients(), "lockstep": bench_lockstep(out_dir / "core", baseline),
              "wire": bench_wire()}
    result["host_speed_p50_us"] = {"before": before, "after": speeds()}
    return result


def print_core(r: dict) -> None:
    c, ls, w = r["coefficients"], r["lockstep"], r["wire"]
    host = r["host_speed_p50_us"]
    print("core (the compiled core against what it replaced, this run; the host's yardstick "
          f"{' / '.join(f'{v:.2f}' for v in host['before'].values())} us before, "
          f"{' / '.join(f'{v:.2f}' for v in host['after'].values())} us after):")
    print(f"  coefficient set: {c['core_us']} us in the core, {c['model_quantities_us']} us through ModelQuantities, "
          f"{c['python_oracle_us']} us in the numpy oracle ({c['oracle_over_core']}x / {c['oracle_over_model_quantities']}x)")
    for key, name in (("in_process", "in one process"), ("processes", "as processes"), ("baseline", "baseline")):
        v = ls.get(key)
        if v is None:
            continue
        if "error" in v:
            print(f"  lockstep circle {name}: {v['error']}")
            continue
        label = f"{name} ({v['commit']})" if key == "baseline" else name
        print(f"  lockstep circle {label}: {v['simulated_s']} s simulated in {v['cycles_s']} s of cycles, "
              f"{v['realtime_factor']}x real time; the whole command {v['command_s']} s (median of {v['runs']})")
    if r_ := ls.get("baseline_over_this"):
        print(f"  the baseline's time over this code's: cycles {r_['cycles_processes']}x (processes), "
              f"{r_['cycles_in_process']}x (in one process); the whole command {r_['command_processes']}x / "
              f"{r_['command_in_process']}x")
    print(f"  wire: one cycle's {w['frames']} frames take {w['cycle_wire_us']} us on {w['bus']}: load "
          f"{w['load']['1000']} at 1 kHz, {w['load']['2000']} at 2 kHz; at most {w['highest_rate_hz']} Hz on this bus")
