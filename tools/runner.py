"""``opspace run SCENARIO.toml``: emulator + parameter level + servo as separate processes,
one scenario, one report.

Resolution: embedded defaults <- ``--config`` <- the scenario's ``[stack]`` table <- command line.
The runner itself hosts the stack's zenoh router (loopback; a free port unless configured) and
records the streams the report needs; the three processes are started in order (emulator,
parameter level, servo), each ready before the next, and stopped in reverse order once the
servo has finished the scenario (it ends with a controlled stop and disables the drives).

Output (``--out DIR``, default ``out/<scenario>``): ``report.json`` (see :mod:`tools.report`),
one log per process, and each process's own result file.
"""

from __future__ import annotations

import json
import socket
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from bus.settings import merge
from bus.topics import ZenohConfig
from bus.zenoh_session import open_session
from controller.servo.tasks import Scenario, load_scenario
from robots.description import with_payload
from tools.collector import Collector
from bus.settings import from_mapping
from tools.config import StackConfig, merged_data
from tools.report import build_report, trace_arrays
from tools.supervisor import ProcessSpec, Stack


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class RunRequest:
    """One scenario run (``wrap``: a command prefix per process, e.g. a profiler)."""

    scenario_path: Path
    config_file: Path | None
    overrides: dict[str, Any]
    out_dir: Path | None = None
    report_path: Path | None = None
    echo: bool = True
    timeout_s: float | None = None


def stack_data(scenario: Scenario, req: RunRequest) -> dict[str, Any]:
    """The whole merged configuration: defaults <- --config <- scenario [stack] <- overrides."""
    scenario_overrides = dict(scenario.stack)
    if scenario.initial_q:
        scenario_overrides = merge(scenario_overrides, {"plant": {"initial_q": scenario.initial_q}})
    return merged_data(req.config_file, merge(scenario_overrides, req.overrides))


def process_args(config_path: Path, req: RunRequest, router: str) -> list[str]:
    """Every child reads the same resolved configuration file and connects to our router."""
    return ["--config", str(config_path.resolve()), "--scenario", str(req.scenario_path.resolve()),
            "--zenoh-connect", router]


def run_scenario(req: RunRequest) -> tuple[dict, int]:
    scenario = load_scenario(req.scenario_path)
    data = stack_data(scenario, req)
    data.setdefault("base_dir", str(Path.cwd()))  # relative robot paths stay relative to where we ran
    stack = from_mapping(StackConfig, data)
    out = req.out_dir or Path("out") / scenario.name
    out.mkdir(parents=True, exist_ok=True)
    config_path = out / "stack.json"
    config_path.write_text(json.dumps(data, indent=1, default=_json_default))
    router = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(ZenohConfig(mode="router", connect=(), listen=(router,)))
    robot = stack.load_robot()
    plant_robot = with_payload(robot, stack.plant.payload_kg, stack.plant.payload_com_m)
    collector = Collector(session, stack.topics, robot.nq)
    procs = Stack(stack.topics, out, session, echo=req.echo)
    common = process_args(config_path, req, router)
    t_start = time.monotonic()
    servo_code = None
    try:
        procs.start(ProcessSpec("plant", ("plant", *common, "--out", str(out))))
        procs.start(ProcessSpec("params", ("params", *common, "--out", str(out))))
        procs.start(ProcessSpec("servo", ("servo", *common, "--out", str(out)), ready_timeout_s=120.0))
        budget = req.timeout_s or _expected_duration(scenario, stack) * (20.0 if stack.mode == "lockstep" else 3.0) + 60.0
        child = procs.wait_any_exit(("servo", "plant", "params"), timeout=budget)
        if child is None:
            print(f"run: the scenario did not finish within {budget:.0f} s; stopping", flush=True)
        elif child.spec.name != "servo":
            print(f"run: {child.spec.name} exited (code {child.exit_code}) before the servo finished", flush=True)
        time.sleep(0.3)  # let the last batches arrive
    finally:
        codes = procs.stop(order=["servo", "params", "plant"])
        procs.close()
        servo_code = codes.get("servo")
    servo_result = _read_json(out / "servo-result.json")
    report = build_report(scenario=scenario, mode=stack.mode, servo_rate_hz=stack.servo_rate_hz,
                          params_rate_hz=stack.params_rate_hz, delay=stack.coefficient_delay_cycles,
                          collector=collector, servo_result=servo_result, plant_status=_read_json(out / "plant-status.json"),
                          params_result=_read_json(out / "params-result.json"), robot=plant_robot)
    trace = trace_arrays(collector, plant_robot)
    if trace:
        np.savez_compressed(out / "trace.npz", **trace)
    report["wallclock"]["run_s"] = round(time.monotonic() - t_start, 3)
    report["wallclock"]["exit_codes"] = codes
    if collector.rejected:
        report["wallclock"]["rejected_messages"] = dict(collector.rejected)
    collector.close()
    session.close()
    path = req.report_path or out / "report.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1, default=_json_default))
    del servo_code
    return report, 0 if report["ok"] else 1


def _expected_duration(scenario: Scenario, stack: StackConfig) -> float:
    total = 0.0
    for t in scenario.tasks:
        if t.kind == "circle":
            total += t.period_s * t.revolutions + (t.ramp_s or t.period_s / 4) + t.settle_s
        else:
            total += max(t.duration_s, 1.0) + t.settle_s + 2.0
    return total + 5.0


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _json_default(o):
    import numpy as np
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def summary_lines(report: dict) -> list[str]:
    lines = [f"scenario {report['scenario']} ({report['mode']}, servo {report['servo_rate_hz']:g} Hz, "
             f"params {report['params_rate_hz']:g} Hz): {'OK' if report['ok'] else 'NOT OK'}"]
    for s in report["segments"]:
        if s.get("missing"):
            lines.append(f"  {s['name']:<16} missing")
            continue
        extra = f" line dev max {s['line_dev_mm']['max']:.3f} mm" if "line_dev_mm" in s else ""
        lines.append(f"  {s['name']:<16} {s['kind']:<10} pos rms {s['pos_err_mm']['rms']:.3f} max {s['pos_err_mm']['max']:.3f} mm"
                     f"  ori rms {s['ori_err_deg']['rms']:.3f} deg  final {s['final_pos_err_mm']:.3f} mm"
                     f"  sat {s['torque_saturated_cycles']}{extra}"
                     + (f"  VIOLATES {'; '.join(s['violations'])}" if s["violations"] else ""))
    t = report["timing"]
    if "servo_period_us" in t:
        lines.append(f"  timing: period p50 {t['servo_period_us']['p50']:.1f} p99 {t['servo_period_us']['p99']:.1f} "
                     f"max {t['servo_period_us']['max']:.1f} us, misses {t['deadline_misses']}, "
                     f"coefficient age p50 {t.get('coefficient_age_ms', {}).get('p50', float('nan')):.2f} ms")
    for f in report["faults"]:
        lines.append(f"  fault: {f}")
    return lines


__all__ = ["RunRequest", "run_scenario", "summary_lines", "replace"]
