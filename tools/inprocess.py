"""A lockstep run in one process (``opspace run --lockstep --in-process``): the emulator, the servo
and the parameter level's evaluation in one thread (``opspace_core.InProcessLockstep``), the same
compiled cores and frames as the processes, no sockets, no zenoh. Its report is the processes'
report (tests/test_lockstep.py checks it) at a fraction of the time, for test campaigns.

What the processes do before the cycles is done directly (the drives configured as the servo's
SDO writes configure them, the master's view of each drive from its object dictionary's values);
the scenario is planned when the servo asks, as in the servo process.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

import opspace_core as core
from bus.timing import BusTiming
from controller.config import params_config, params_derivatives, servo_config
from controller.params.loop import controller_model
from controller.servo.core_params import core_segment, servo_params
from controller.servo.master import drive_info_of
from controller.servo.planning import Planner
from controller.params.quantities import ModelQuantities
from controller.servo.process import limits_of
from controller.servo.result import servo_result
from controller.servo.tasks import Scenario, TaskRejected, plan_all
from bus.errors import OpspaceError
from plant_emulator.core_params import plant_params
from robots.core_model import core_model
from robots.description import FT_SENSOR_FRAME, TOOL_FRAME, with_payload
from tools.config import StackConfig
from tools.report import build_report, trace_arrays
from tools.runner import _json_default


class MemoryCollector:
    """A run's streams as :class:`tools.collector.Collector` holds them, from the run's memory."""

    def __init__(self, sim: core.InProcessLockstep, period_s: float) -> None:
        self._tasks = sim.task_records()
        self._timing = {"servo": sim.timing_records(), "params": {}}
        truths = sim.truths()
        self.truth_sync = [int(s) for s in truths["sync_count"]]
        self.truth_q = list(truths["q_rad"])
        self.truth_qd = list(truths["qd_rad_s"])
        self.truth_f_ext = list(truths["f_ext_W"])
        self.truth_tau = list(truths["tau_applied_Nm"])
        self.truth_t = [float(t) for t in truths["t_s"]]
        self.truth_state = list(truths["drive_state"])
        loads = sim.loads()
        done = loads["feedback_done_s"]
        self._load = {"sync_count": loads["sync_count"], "t_s": loads["t_s"], "busy_s": loads["busy_s"],
                      "load": loads["busy_s"] / period_s, "frames": loads["frames"],
                      "feedback_done_s": np.where(np.isfinite(done), done, 0.0)} if loads["t_s"].size else {}
        self.events = [{"schema": "opspace.event/1", "process": "servo", "type": typ, "cycle": cycle, "t_s": t_s,
                        **json.loads(fields)} for typ, cycle, t_s, fields in sim.servo_events()]
        self.events += [{"schema": "opspace.event/1", "process": "plant", **json.loads(e)} for e in sim.plant_events]
        self.rejected: dict[str, int] = {}

    def task_columns(self) -> dict[str, np.ndarray]:
        if not self._tasks["cycle"].size:
            return {}
        order = np.argsort(self._tasks["cycle"], kind="stable")
        return {k: v[order] for k, v in self._tasks.items()}

    def timing_columns(self, process: str) -> dict[str, np.ndarray]:
        cols = self._timing.get(process, {})
        return cols if cols and cols["cycle"].size else {}

    def truth_by_sync(self) -> dict[int, int]:
        return {s: i for i, s in enumerate(self.truth_sync)}

    def load_columns(self) -> dict[str, np.ndarray]:
        return self._load


def drive_infos(params: core.PlantParams) -> list[core.DriveInfo]:
    """The master's view of each drive, from the values its SDO reads find in the object
    dictionaries (plant_emulator/dictionary.py: the gear ratio as 0x6091 = round(|G| 10^4) / 10^4)."""
    out = []
    for p in params.drives:
        ratio = round(abs(p.gear_ratio) * 10000) / 10000
        out.append(drive_info_of(p.node, p.rated_torque_mNm, p.max_torque_permille, p.encoder_cpr / 1, ratio,
                                 0x80 if p.gear_ratio < 0 else 0x00, params.heartbeat_producer_ms))
    return out


def run_in_process(stack: StackConfig, scenario: Scenario, out: Path | None, duration_s: float | None = None) -> dict:
    """The report of ``scenario`` on ``stack`` in lockstep, run in this process."""
    t_start = time.monotonic()
    robot = stack.load_robot()
    plant_robot = with_payload(robot, stack.plant.payload_kg, stack.plant.payload_com_m)
    period = stack.servo_period_s
    scfg, pcfg = servo_config(stack.servo), params_config(stack.params)
    timing = BusTiming(float(stack.bus.bitrate), stack.bus.fd, float(stack.bus.data_bitrate))
    pp = plant_params(stack.plant, plant_robot, timing, period, lockstep=True)
    ft = stack.plant.ft_sensor
    every = max(1, round(stack.servo_rate_hz / stack.params_rate_hz))
    sp = servo_params(scfg, robot, period_s=period, lockstep=True, params_every=every,
                      coefficient_delay=stack.coefficient_delay_cycles, has_scenario=True, duration_s=duration_s,
                      drives=drive_infos(pp), ft_present=ft.enabled, ft_every_sync=ft.enabled and ft.trigger == "sync",
                      fd=stack.bus.fd, host_clock_timestamps=stack.bus.host_clock_timestamps)
    model = controller_model(robot, pcfg)
    params_model = core_model(model)
    opts = core.InProcessOptions()
    opts.payload_frame = params_model.frame(TOOL_FRAME)
    params_model.set_payload(opts.payload_frame, pcfg.model_payload_kg, np.zeros(3))
    opts.frame = params_model.frame(pcfg.frame)
    opts.policy = core.SingularityPolicy(pcfg.singularity.s_hi, pcfg.singularity.s_lo, pcfg.singularity.enabled)
    opts.derivatives = params_derivatives(pcfg, scfg)
    opts.lookahead_s = pcfg.lookahead_s
    opts.heartbeat_consumer_ms = scfg.drive_heartbeat_consumer_ms
    opts.use_drive_velocity = scfg.use_drive_velocity
    opts.ft_bias_on_start = scfg.ft_bias_on_start
    force_sensing = ft.enabled and ft.trigger == "sync" and robot.model.existFrame(FT_SENSOR_FRAME) \
        and robot.model.existFrame(TOOL_FRAME)
    limits = limits_of(scfg, robot, force_sensing)
    planner = Planner(ModelQuantities(robot))

    def plan(p: np.ndarray, R: np.ndarray, q: np.ndarray):
        try:
            segments = plan_all(scenario.tasks, p, R, q, limits, planner, period)
        except (TaskRejected, ValueError, OpspaceError) as exc:
            return True, str(exc), []
        return False, "", [core_segment(s) for s in segments]

    sim = core.InProcessLockstep(pp, core_model(plant_robot), sp, params_model, opts, plan)
    sim.run()
    res = sim.results()
    servo = servo_result(res, lockstep=True, scenario=True,
                         coefficients={"received": int(sim.evaluations), "rejected": {}})
    plant_status = sim.plant.status()
    params_result = {"evaluations": int(sim.evaluations), "skipped": 0, "rejected": {}, "in_process": True,
                     "evaluation_ms": {"mean": round(1e3 * sim.evaluation_s / max(1, sim.evaluations), 4)}}
    collector = MemoryCollector(sim, period)
    report = build_report(scenario=scenario, mode="lockstep", servo_rate_hz=stack.servo_rate_hz,
                          params_rate_hz=stack.params_rate_hz, delay=stack.coefficient_delay_cycles,
                          collector=collector, servo_result=servo, plant_status=plant_status,
                          params_result=params_result, robot=plant_robot)
    report["supervisor"] = {"restarts": {}, "dead": [], "hung": [], "exit_codes": {}, "in_process": True}
    report["wallclock"]["run_s"] = round(time.monotonic() - t_start, 3)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "servo-result.json").write_text(json.dumps(servo, indent=1, default=_json_default))
        (out / "plant-status.json").write_text(json.dumps(plant_status, indent=1, default=_json_default))
        trace = trace_arrays(collector, plant_robot)
        if trace:
            np.savez_compressed(out / "trace.npz", **trace)
        tim = collector.timing_columns("servo")
        if tim:
            np.savez_compressed(out / "timing.npz", **tim)
    return report


