"""Launch, watch and stop a stack: ``opspace run`` (one scenario, one report) and ``opspace up``
(the supervised stack with its recorder).

Resolution: embedded defaults <- ``--config`` <- the scenario's ``[stack]`` table <- command
line. The launcher hosts the stack's zenoh router itself (``opspace run``: a free loopback port,
or the ``--zenoh-connect`` endpoint when one is given;
``opspace up``: ``[supervisor] router_listen``, default the stack's ``zenoh.connect`` endpoint
``tcp/127.0.0.1:7447``, so ``opspace task`` finds it; ``host_router = false``: it joins the network
at ``zenoh.connect`` instead, so several arms share one router) and records what the report needs; the
servo and the parameter level also link to each other directly where it can tell they share its
loopback (``direct_links``, default true; docs/protocol.md). The
processes start in order - emulator, parameter level, recorder, servo - each ready (liveliness
token) before the next, and every one reads the same resolved ``DIR/stack.json`` (nothing else
of the scenario: the servo gets its tasks with ``--tasks``, which does not apply ``[stack]``).

Supervision (``[supervisor.policy]``, per process ``stop`` | ``restart`` | ``ignore``; defaults:
plant and servo ``stop``, params and record ``restart``): a process is *dead* when it exits before
the run is over and *hung* when its liveliness token is lost for ``hung_after_s`` while it still
runs (it is then killed). When the servo dies the drives' own watchdog takes torque off; the
launcher reports the time from the death to the emulator's first EMCY (``servo_death``, every
death in ``servo_deaths``). A restarted servo resets the drives' faults and holds the pose where
the arm is (live mode), or starts its scenario again.

Exit codes: 0 the scenario ran and its report is ok; 1 it ran and is not ok; 3 a process died and
its policy stopped the stack; 130 interrupted (the stack was still stopped cleanly).
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from bus.answer_notes import free_udp_port
from bus.budget import check_cycle_fits
from bus.errors import ConfigError
from bus.proc import stop_on_signals
from bus.settings import from_mapping, merge
from bus.timing import BusTiming
from bus.zenoh_session import open_session
from controller.config import params_config, params_derivatives, servo_config
from controller.servo.tasks import Scenario, load_scenario
from robots.description import with_payload
from tools.collector import Collector
from plant_emulator.core_params import check_drive_count
from tools.config import StackConfig, merged_data
from tools.host import before_a_run, describe, over_the_run
from tools.report import build_report, trace_arrays
from tools.supervisor import ProcessSpec, Stack

Policy = Literal["stop", "restart", "ignore"]
DEFAULT_POLICY: dict[str, Policy] = {"plant": "stop", "servo": "stop", "params": "restart", "record": "restart"}
DIRECT_LINKED = ("servo", "params")  # the two levels' own link (SupervisorConfig.direct_links)


@dataclass(frozen=True)
class ProcessOptions:
    wrapper: tuple[str, ...] = ()  # command prefix, e.g. ["ip", "netns", "exec", "ns1"]
    zenoh_connect: tuple[str, ...] = ()  # this process connects here instead (e.g. across a link)


@dataclass(frozen=True)
class SupervisorConfig:
    host_router: bool = True  # False: join the zenoh network at zenoh.connect (several arms, one router)
    router_listen: tuple[str, ...] = ()
    policy: dict = field(default_factory=dict)
    processes: dict = field(default_factory=dict)
    rt: dict = field(default_factory=dict)  # consumed by tools/rt.py in each process
    restart_limit: int = 3
    hung_after_s: float = 3.0
    # the servo and the parameter level as zenoh peers, linked to each other directly (each
    # listening on a free loopback port, found through the router): the coefficients and joint
    # states do not wait for this launcher's router. Only where the router is ours, on loopback,
    # and neither of them is placed elsewhere (a wrapper, its own endpoint, TLS)
    direct_links: bool = True


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class RunRequest:
    """One stack run. ``scenario_path`` None: live mode (the servo holds and takes tasks)."""

    scenario_path: Path | None
    config_file: Path | None
    overrides: dict[str, Any]
    out_dir: Path | None = None
    report_path: Path | None = None
    echo: bool = True
    timeout_s: float | None = None
    record: bool = False
    record_connect: str | None = None
    record_serve: bool = False
    supervise: bool = False
    fixed_router: bool = False  # True: listen on the configured endpoints (opspace up)
    duration_s: float | None = None  # live mode
    in_process: bool = False  # lockstep: the cores in this process (tools/inprocess.py)


def stack_data(scenario: Scenario | None, req: RunRequest) -> dict[str, Any]:
    """The whole merged configuration: defaults <- --config <- scenario [stack] <- overrides."""
    scenario_overrides: dict[str, Any] = dict(scenario.stack) if scenario else {}
    if scenario and scenario.initial_q:
        scenario_overrides = merge(scenario_overrides, {"plant": {"initial_q": scenario.initial_q}})
    return merged_data(req.config_file, merge(scenario_overrides, req.overrides))


def check_stack(stack: StackConfig) -> None:
    """What the processes resolve for themselves, checked before anything starts (a broken table
    is then an error here, not a child dying while the others wait): the controller's tables, and
    that a cycle's frames fit the period on the bus."""
    servo = servo_config(stack.servo)
    params_derivatives(params_config(stack.params), servo)
    b = stack.bus
    robot = stack.load_robot()
    check_drive_count(robot)
    check_cycle_fits(BusTiming(float(b.bitrate), b.fd, float(b.data_bitrate)), stack.servo_period_s,
                     robot.nq, servo.use_drive_velocity, stack.plant.ft_sensor.enabled, b.describe())


class Launch:
    def __init__(self, req: RunRequest) -> None:
        self.req = req
        self.scenario = load_scenario(req.scenario_path) if req.scenario_path else None
        data = stack_data(self.scenario, req)
        data.setdefault("base_dir", str(Path.cwd()))  # relative robot paths stay relative to where we ran
        if data.get("mode") == "lockstep" and not req.in_process and not data.get("lockstep_note_port"):
            data["lockstep_note_port"] = free_udp_port()  # the emulator's answer notes to the servo
        self.stack: StackConfig = from_mapping(StackConfig, data)
        self.sup = from_mapping(SupervisorConfig, self.stack.supervisor, "supervisor")
        check_stack(self.stack)
        name = self.scenario.name if self.scenario else "live"
        # against the caller's working directory: the processes run from the repository's root
        self.out = (req.out_dir or Path("out") / name).absolute()
        self.report_path = (req.report_path or self.out / "report.json").absolute()
        writable_outputs(self.out, self.report_path)  # before the run, not after it: nothing is lost
        self.config_path = self.out / "stack.json"
        self.config_path.write_text(json.dumps(data, indent=1, default=_json_default))
        if not self.sup.host_router:
            self.listen = ()
            self.router = self.stack.zenoh.connect[0]
        else:
            if req.fixed_router:
                self.listen = self.sup.router_listen or tuple(self.stack.zenoh.connect)
            else:
                self.listen = self.sup.router_listen or (f"tcp/127.0.0.1:{free_port()}",)
            self.router = self.listen[0]
        self.events: list[dict] = []
        self.interrupted = threading.Event()
        self.outcome: dict[str, Any] = {"restarts": {}, "dead": [], "hung": [], "servo_deaths": []}
        self.servo_killed = False  # the supervisor killed a hung servo: its exit is a death
        self.stopped_by_policy = False

    def spec(self, name: str, *extra: str, ready_timeout: float = 60.0) -> ProcessSpec:
        opts = from_mapping(ProcessOptions, self.sup.processes.get(name, {}), f"supervisor.processes.{name}")
        args = [name, "--config", str(self.config_path.resolve()), "--zenoh-connect",
                *(opts.zenoh_connect[:1] or (self.router,))]
        # stack.json is already resolved, the scenario's [stack] and the overrides after it merged
        # in: the servo takes only the scenario's tasks (--scenario would apply its [stack] again,
        # over the overrides: `opspace run S --servo-rate 1000` ran the servo at S's rate)
        if self.req.scenario_path and name == "servo":
            args += ["--tasks", str(self.req.scenario_path.resolve())]
        if name in DIRECT_LINKED and self.direct_links():
            args += ["--zenoh-mode", "peer", "--zenoh-listen", "tcp/127.0.0.1:0"]
        policy = self.sup.policy.get(name, DEFAULT_POLICY.get(name, "stop"))
        return ProcessSpec(name, (*args, *extra), ready_timeout_s=ready_timeout, policy=policy, wrapper=opts.wrapper)

    def direct_links(self) -> bool:
        """Whether the servo and the parameter level link to each other directly (``direct_links``):
        all on this host's loopback, through a router of ours, in the stack's default client mode."""
        z, sup = self.stack.zenoh, self.sup
        placed = any(sup.processes.get(n, {}).get(k) for n in DIRECT_LINKED for k in ("wrapper", "zenoh_connect"))
        return (sup.direct_links and sup.host_router and z.mode == "client" and z.tls is None and not placed
                and all(ep.startswith("tcp/127.0.0.1:") for ep in self.listen))

    def run(self) -> tuple[dict, int]:
        stack = self.stack
        if self.req.in_process:
            return self._run_in_process()
        restore_signals = stop_on_signals(self.interrupted.set)
        try:  # whatever fails from here, the session is closed (see open_session)
            with open_session(stack.zenoh.as_router(self.listen) if self.listen else stack.zenoh) as session:
                report = self._run(session)
        finally:
            restore_signals()
        if self.interrupted.is_set():
            return report, 130
        if self.stopped_by_policy:
            return report, 3
        return report, 0 if report["ok"] else 1

    def _run_in_process(self) -> tuple[dict, int]:
        from tools.inprocess import run_in_process
        if self.stack.mode != "lockstep":
            raise ConfigError("--in-process: a run in one process is a lockstep run (give --lockstep)")
        if self.scenario is None or self.req.record:
            raise ConfigError("--in-process: a scenario's run, without --record")
        report = run_in_process(self.stack, self.scenario, self.out)
        self.report_path.write_text(json.dumps(report, indent=1, default=_json_default))
        return report, 0 if report["ok"] else 1

    def _run(self, session) -> dict:
        req, stack = self.req, self.stack
        robot = stack.load_robot()
        plant_robot = with_payload(robot, stack.plant.payload_kg, stack.plant.payload_com_m)
        collector = Collector(session, stack.topics, robot.nq)
        procs = self.procs = Stack(stack.topics, self.out, session, echo=req.echo,
                                   on_event=lambda k, i: self.events.append({k: i}))
        # real time: how fast the host is today, before anything of the stack runs (tools/host.py)
        host = before_a_run() if stack.mode == "realtime" else None
        t_start = time.monotonic()
        out = str(self.out)
        try:
            try:
                # the emulator, the parameter level and the recorder need nothing of each other; the
                # servo configures the drives by SDO as it starts, so it comes once they are up
                first = [self.spec("plant", "--out", out), self.spec("params", "--out", out)]
                if req.record:
                    rec = ["--out", str(self.out / "recording.rrd"), "--memory-report", str(self.out / "record-memory.json")]
                    if req.record_connect:
                        rec = ["--connect", req.record_connect]
                    elif req.record_serve:
                        rec = ["--serve"]
                    first.append(self.spec("record", *rec))
                procs.start_together(first)
                servo_extra = ["--out", out] + (["--duration", str(req.duration_s)] if req.duration_s else [])
                procs.start(self.spec("servo", *servo_extra, ready_timeout=120.0))
                self.stopped_by_policy = self.watch(procs)
                time.sleep(0.3)  # let the last batches arrive
            finally:
                codes = procs.stop(order=["servo", "params", "plant", "record"])
                procs.close()
            return self.report(collector, plant_robot, codes, t_start, host)
        finally:
            collector.close()

    def watch(self, procs: Stack) -> bool:
        """Until the servo finishes (or a stop): apply the policies. True if a policy stopped us."""
        sc = self.scenario
        budget = self.req.timeout_s or (_expected_duration(sc) * (20.0 if self.stack.mode == "lockstep" else 3.0) + 60.0
                                        if sc else (self.req.duration_s or 1e9) + 60.0)
        deadline = time.monotonic() + budget
        lost_since: dict[str, float] = {}
        while time.monotonic() < deadline:
            if self.interrupted.is_set():
                print("up: interrupted; stopping the stack (servo first)", flush=True)
                return False
            # the others first: a dead emulator also ends the servo (feedback lost -> FAULT)
            for name, child in list(procs.children.items()):
                if child.exit_code is not None and name != "servo":
                    if self.apply(procs, name, "dead"):
                        return True
            servo = procs.children.get("servo")
            if servo is not None and servo.exit_code is not None:
                if servo.exit_code in (0, 3) and not self.servo_killed:
                    return False  # finished by itself (3: its result says not ok)
                verdict = self.on_death(procs, servo)
                if verdict is not None:
                    return verdict
                continue
            for name in procs.hung():
                lost_since.setdefault(name, time.monotonic())
                if time.monotonic() - lost_since[name] > self.sup.hung_after_s:
                    lost_since.pop(name)
                    procs.children[name].proc.kill()
                    self.outcome["hung"].append(name)
                    if name == "servo":
                        self.servo_killed = True  # its exit is a death, handled above
                        continue
                    if self.apply(procs, name, "hung"):
                        return True
            for name in list(lost_since):
                if name not in procs.hung():
                    lost_since.pop(name)
            time.sleep(0.05)
        print(f"up: the run did not finish within {budget:.0f} s; stopping", flush=True)
        return False

    def apply(self, procs: Stack, name: str, why: str) -> bool:
        child = procs.children[name]
        policy = child.spec.policy
        self.outcome["dead"].append({"process": name, "why": why, "exit_code": child.exit_code})
        print(f"up: {name} is {why} (exit {child.exit_code}); policy: {policy}", flush=True)
        if policy == "restart" and self.outcome["restarts"].get(name, 0) < self.sup.restart_limit:
            self.outcome["restarts"][name] = self.outcome["restarts"].get(name, 0) + 1
            procs.restart(name)
            return False
        if policy == "ignore":
            procs.children.pop(name)
            return False
        return True

    def on_death(self, procs: Stack, servo) -> bool | None:
        """The servo died: give the drives' watchdog time to act, and measure it. Returns whether
        a policy stopped the run, or None when the servo was restarted (keep watching)."""
        died = servo.died_s or time.monotonic()
        self.outcome["dead"].append({"process": "servo", "why": "dead", "exit_code": servo.exit_code})
        print(f"up: servo died (exit {servo.exit_code}); waiting for the drives' watchdog", flush=True)
        time.sleep(0.5)
        self.outcome["servo_deaths"].append({"exit_code": servo.exit_code, "died_mono_s": died})
        policy = servo.spec.policy
        if policy == "restart" and self.outcome["restarts"].get("servo", 0) < self.sup.restart_limit:
            self.outcome["restarts"]["servo"] = self.outcome["restarts"].get("servo", 0) + 1
            print("up: restarting the servo (it resets the drives' faults and holds)", flush=True)
            procs.restart("servo")
            self.servo_killed = False
            return None
        return policy != "ignore"

    def report(self, collector: Collector, plant_robot, codes: dict, t_start: float,
               host: tuple[dict, tuple[int, int]] | None = None) -> dict:
        servo_result = _read_json(self.out / "servo-result.json")
        sc = self.scenario or Scenario("live", ())
        report = build_report(scenario=sc, mode=self.stack.mode, servo_rate_hz=self.stack.servo_rate_hz,
                              params_rate_hz=self.stack.params_rate_hz, delay=self.stack.coefficient_delay_cycles,
                              collector=collector, servo_result=servo_result,
                              plant_status=_read_json(self.out / "plant-status.json"),
                              params_result=_read_json(self.out / "params-result.json"), robot=plant_robot)
        deaths = self.outcome["servo_deaths"]
        for death in deaths:
            offs = [e for e in collector.events if e.get("type") == "emcy" and e.get("t_mono_s")
                    and e["t_mono_s"] >= death["died_mono_s"] - 0.5]
            if offs:
                first = min(e["t_mono_s"] for e in offs)
                death["torque_off_after_death_ms"] = round(1e3 * (first - death["died_mono_s"]), 2)
                death["torque_off_codes"] = sorted({f"0x{int(e['code']):04X}" for e in offs
                                                    if e["t_mono_s"] - first < 0.1})
        if deaths:
            report["servo_death"] = deaths[0]
            report["servo_deaths"] = deaths
        report["supervisor"] = {"restarts": self.outcome["restarts"], "dead": self.outcome["dead"],
                                "hung": self.outcome["hung"], "exit_codes": codes}
        trace = trace_arrays(collector, plant_robot)
        if trace:
            np.savez_compressed(self.out / "trace.npz", **trace)
        timing = collector.timing_columns("servo")
        if timing:  # every cycle's schedule, wake-up, latencies and miss flag (docs/controller.md)
            np.savez_compressed(self.out / "timing.npz", **timing)
        report["wallclock"]["run_s"] = round(time.monotonic() - t_start, 3)
        if host is not None:
            report["wallclock"]["host"] = over_the_run(*host)
        if collector.rejected:
            report["wallclock"]["rejected_messages"] = dict(collector.rejected)
        self.report_path.write_text(json.dumps(report, indent=1, default=_json_default))
        return report


def writable_outputs(out_dir: Path, report_path: Path) -> None:
    """Create the output directory and the report's; a path that cannot hold them is a
    :class:`ConfigError` naming it (found after a run, it would lose the run's report)."""
    for directory, option in ((out_dir, "--out"), (report_path.parent, "--report")):
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"{option}: cannot create the directory {directory}: {exc.strerror}") from exc
        if not os.access(directory, os.W_OK):
            raise ConfigError(f"{option}: the directory {directory} is not writable")
    if report_path.is_dir():
        raise ConfigError(f"--report: {report_path} is a directory; give a file, e.g. {report_path / 'report.json'}")


def run_scenario(req: RunRequest) -> tuple[dict, int]:
    return Launch(req).run()


def _expected_duration(scenario: Scenario) -> float:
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
    if report.get("servo_death"):
        lines.append(f"  servo died: torque off {report['servo_death'].get('torque_off_after_death_ms')} ms later "
                     f"({report['servo_death'].get('torque_off_codes')})")
    if host := report.get("wallclock", {}).get("host"):
        lines.append(f"  {describe(host)}")
    for f in report["faults"]:
        lines.append(f"  fault: {f}")
    return lines
