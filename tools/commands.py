"""The process subcommands of ``opspace``: plant, params, servo, router, run, task."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import uuid
from pathlib import Path

from bus.errors import ConfigError
from tools.cli import add_stack_arguments, command, load_stack, positive


def _out(args) -> Path | None:
    if getattr(args, "out", None):
        try:
            args.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out: cannot create the directory {args.out}: {exc.strerror}") from exc
    return getattr(args, "out", None)


def _process_args(p: argparse.ArgumentParser) -> None:
    add_stack_arguments(p)
    p.add_argument("--out", type=Path, metavar="DIR", help="write this process's result files here")


# --- plant ---------------------------------------------------------------------------------------

PLANT_EPILOG = """\
Your own master: the drives are CANopen nodes 1-6 (CiA 402, cyclic synchronous torque) and the
F/T sensor node 7, on the bus given (default: udp_loopback 239.74.163.2:43113, CAN FD 1/5 Mbit/s;
--can-interface socketcan --can-channel vcan0 on Linux). Open the same bus from your master
(python-can interface "udp_loopback" and that channel, installed with opspace-hil; or the vcan),
load bus/eds/drive.eds and bus/eds/ftsensor.eds, configure by SDO, NMT-start, then SYNC and RPDOs.
A classic-CAN master on the FD bus is answered with classic frames. The README's section "Use the
emulated drives with your own master" has a python canopen example.

zenoh is off unless --zenoh (or a --zenoh-* endpoint option) is given: then the ground truth, bus
load and events are published and a liveliness token declared (what opspace up / run do)."""


def _plant_args(p: argparse.ArgumentParser) -> None:
    _process_args(p)
    p.add_argument("--zenoh", action="store_true",
                   help="publish ground truth, bus load and events on zenoh (implied by --zenoh-connect/-listen/-mode)")
    p.add_argument("--duration", type=positive, metavar="S", help="stop after S seconds of physics time")
    p.epilog = PLANT_EPILOG
    p.formatter_class = argparse.RawDescriptionHelpFormatter


@command("plant", "the PUMA 560 behind six emulated CiA 402 drives and an F/T sensor on CAN", _plant_args)
def _plant(args: argparse.Namespace) -> int:
    from plant_emulator.process import PlantRun, run
    from tools import rt
    cfg = load_stack(args)
    out = _out(args)
    rt.apply_from_config(cfg, "plant")
    zenoh = args.zenoh or bool(args.zenoh_connect or args.zenoh_listen or args.zenoh_mode)
    if not zenoh:
        print("plant: zenoh off (no ground truth or events published; --zenoh to publish them)", flush=True)
    return run(PlantRun(plant=cfg.plant, robot=cfg.load_robot(), bus=cfg.bus, topics=cfg.topics,
                        zenoh=cfg.zenoh if zenoh else None, lockstep=cfg.mode == "lockstep",
                        sync_period_s=cfg.servo_period_s, out_dir=out, duration_s=args.duration,
                        note_port=cfg.lockstep_note_port if cfg.mode == "lockstep" else 0))


# --- params --------------------------------------------------------------------------------------

@command("params", "the parameter evaluation level: x, J, Lambda, B~, C~, g at the latest q, evaluated ahead (zenoh only)", _process_args)
def _params(args: argparse.Namespace) -> int:
    from controller.config import params_config, params_derivatives, servo_config
    from controller.params.loop import ParamsRun, run
    from tools import rt
    cfg = load_stack(args)
    rt.apply_from_config(cfg, "params")
    pcfg = params_config(cfg.params)
    return run(ParamsRun(cfg=pcfg, robot=cfg.load_robot(), topics=cfg.topics, zenoh=cfg.zenoh,
                         lockstep=cfg.mode == "lockstep", rate_hz=cfg.params_rate_hz, out_dir=_out(args),
                         derivatives=params_derivatives(pcfg, servo_config(cfg.servo))))


# --- servo ---------------------------------------------------------------------------------------

def _servo_args(p: argparse.ArgumentParser) -> None:
    _process_args(p)
    p.add_argument("--tasks", type=Path, metavar="SCENARIO.toml",
                   help="run a scenario's tasks without applying its [stack] (for a --config that already has it)")
    p.add_argument("--duration", type=positive, metavar="S", help="live mode: stop after S seconds")


@command("servo", "the servo control level: CiA 402 master, estimator, operational space law", _servo_args)
def _servo(args: argparse.Namespace) -> int:
    from controller.config import servo_config
    from controller.servo.process import ServoRun
    from controller.servo.process import run
    from controller.servo.tasks import load_scenario
    from tools import rt
    cfg = load_stack(args)
    rt.apply_from_config(cfg, "servo")
    if args.scenario and args.tasks:
        raise ConfigError("servo: give --scenario (its tasks and its [stack]) or --tasks (its tasks only), not both")
    tasks = args.scenario or args.tasks
    scenario = load_scenario(tasks) if tasks else None
    every = max(1, round(cfg.servo_rate_hz / cfg.params_rate_hz))
    return run(ServoRun(cfg=servo_config(cfg.servo), bus=cfg.bus, topics=cfg.topics, zenoh=cfg.zenoh,
                        robot=cfg.load_robot(), lockstep=cfg.mode == "lockstep", period_s=cfg.servo_period_s,
                        params_every=every, coefficient_delay=cfg.coefficient_delay_cycles, scenario=scenario,
                        out_dir=_out(args), duration_s=args.duration,
                        note_port=cfg.lockstep_note_port if cfg.mode == "lockstep" else 0))


# --- router --------------------------------------------------------------------------------------

def _router_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")


@command("router", "a zenoh router for the stack (loopback by default, multicast scouting off)", _router_args)
def _router(args: argparse.Namespace) -> int:
    from bus.proc import stop_on_signals
    from bus.topics import DEFAULT_ROUTER, ZenohConfig
    from bus.zenoh_session import open_session
    listen = tuple(args.listen or [DEFAULT_ROUTER])
    stop = threading.Event()
    stop_on_signals(stop.set)
    with open_session(ZenohConfig(mode="router", connect=(), listen=listen)):
        print(f"router ready: listening on {', '.join(listen)}", flush=True)
        stop.wait()
    return 0


# --- run -----------------------------------------------------------------------------------------

def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario TOML file (see examples/ and docs/controller.md, Scenarios and reports)")
    add_stack_arguments(p, scenario_option=False)
    p.add_argument("--report", type=Path, metavar="FILE.json", help="report path (default DIR/report.json)")
    p.add_argument("--out", type=Path, metavar="DIR", help="output directory (default out/<scenario>)")
    p.add_argument("--quiet", action="store_true", help="do not echo the processes' output")
    p.add_argument("--timeout", type=positive, metavar="S", help="give up after S seconds")
    p.add_argument("--record", action="store_true", help="also record to DIR/recording.rrd")
    p.add_argument("--in-process", action="store_true",
                   help="lockstep: emulator, servo and parameter level in this process (the same cores and frames, "
                        "the same report, no sockets: for test campaigns)")


@command("run", "run a scenario: emulator, params and servo as separate processes; write a JSON report", _run_args)
def _run(args: argparse.Namespace) -> int:
    from tools.cli import stack_overrides
    from tools.runner import RunRequest, run_scenario, summary_lines
    # the router on a free loopback port (runs side by side never meet), or where --zenoh-connect
    # says, so that other tools (opspace task, a recorder) can join the run
    req = RunRequest(args.scenario, args.config, stack_overrides(args), args.out, args.report, not args.quiet, args.timeout,
                     record=args.record, fixed_router=bool(args.zenoh_connect), in_process=args.in_process)
    report, code = run_scenario(req)
    for line in summary_lines(report):
        print(line)
    return code


# --- up ------------------------------------------------------------------------------------------

def _up_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", type=Path, default=None, metavar="SCENARIO.toml",
                   help="what to run (default: the arm's demo - the PUMA 560's is examples/demo.toml); see --live")
    p.add_argument("--live", action="store_true", help="no scenario: hold and take tasks (opspace task ...) until stopped")
    add_stack_arguments(p, scenario_option=False)
    p.add_argument("--duration", type=positive, metavar="S", help="live mode: stop after S seconds")
    p.add_argument("--out", type=Path, default=Path("out/up"), metavar="DIR", help="report, recording, logs (default out/up)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--no-record", action="store_true", help="no rerun recording")
    g.add_argument("--connect", metavar="URL", help="stream the recording to a rerun viewer instead of DIR/recording.rrd")
    g.add_argument("--serve", action="store_true", help="serve the recording over gRPC for a viewer")
    p.add_argument("--quiet", action="store_true", help="do not echo the processes' output")


def _demo_of(config: Path | None, overrides: dict) -> Path:
    """The demo scenario of the configured arm's package (the PUMA 560's: examples/demo.toml)."""
    from robots.package import demo_scenario
    from tools.config import resolve
    return demo_scenario(resolve(config, overrides).package_dir())


@command("up", "the whole stack, supervised: emulator, params, servo, recorder; runs the demo by default", _up_args)
def _up(args: argparse.Namespace) -> int:
    from tools.cli import stack_overrides
    from tools.runner import RunRequest, run_scenario, summary_lines
    overrides = stack_overrides(args)
    scenario = None if args.live else (args.scenario or _demo_of(args.config, overrides))
    overrides.setdefault("mode", "realtime")
    req = RunRequest(scenario, args.config, overrides, args.out, None, not args.quiet, None,
                     record=not args.no_record, record_connect=args.connect, record_serve=args.serve, supervise=True,
                     fixed_router=True, duration_s=args.duration)
    report, code = run_scenario(req)
    print()
    for line in summary_lines(report):
        print(line)
    rec = args.out / "recording.rrd"
    if rec.exists():
        from tools.stats import render, summarize
        print()
        print(render(summarize(rec)))
        print(f"\nrecording: {rec}   report: {args.out / 'report.json'}   (rerun {rec} to view)")
    return code


# --- record --------------------------------------------------------------------------------------

def _record_args(p: argparse.ArgumentParser) -> None:
    add_stack_arguments(p, timing_mode=False)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--out", type=Path, metavar="FILE.rrd", help="write a recording file")
    g.add_argument("--connect", metavar="URL", help="stream to a running rerun viewer (rerun+http://127.0.0.1:9876/proxy)")
    g.add_argument("--serve", action="store_true", help="serve over gRPC; connect a viewer to it")
    p.add_argument("--truth", action="store_true", help="also record the emulator's ground truth (debug)")
    p.add_argument("--memory-report", type=Path, metavar="FILE.json", help="write rows per entity and peak RSS here")


@command("record", "record the stack's zenoh streams to rerun (file, viewer or server) with a dashboard", _record_args)
def _record(args: argparse.Namespace) -> int:
    from tools.recorder import RecordRun, run
    cfg = load_stack(args)
    if not (args.out or args.connect or args.serve):
        args.out = Path("out/recording.rrd")
    return run(RecordRun(robot=cfg.load_robot(), topics=cfg.topics, zenoh=cfg.zenoh, out=args.out, connect=args.connect,
                         serve=args.serve, truth=args.truth, memory_report=args.memory_report))


# --- stats ---------------------------------------------------------------------------------------

def _stats_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, help="a .rrd written by opspace record / opspace up")
    p.add_argument("--json", action="store_true", help="print JSON")


@command("stats", "timing summary of a recording: min/avg/p50/p99/p99.9/max, misses, lateness histogram", _stats_args)
def _stats(args: argparse.Namespace) -> int:
    from tools.stats import main
    if not args.recording.exists():
        raise ConfigError(f"recording: {args.recording} does not exist")
    return main(args.recording, args.json)


# --- task ----------------------------------------------------------------------------------------

# TaskSpec.kind's values (controller/servo/tasks.py; a test keeps the two equal - importing the
# planner here would cost every command numpy's import)
TASK_KINDS = ("hold", "goto", "line", "circle", "joint_goto", "force", "identify_payload")


def _task_fields(text: str) -> dict:
    """--json: a JSON object of task fields (the servo validates the fields themselves)."""
    try:
        fields = json.loads(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc}): {text!r}") from exc
    if not isinstance(fields, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object of task fields, got {type(fields).__name__}: {text!r}")
    return fields


def _task_args(p: argparse.ArgumentParser) -> None:
    add_stack_arguments(p, timing_mode=False)
    p.add_argument("kind", choices=TASK_KINDS)
    p.add_argument("--json", metavar="FIELDS", type=_task_fields, default={},
                   help='task fields as a JSON object, e.g. \'{"offset_m": [0, 0.1, 0]}\'')
    p.add_argument("--duration", type=positive, metavar="S")
    p.add_argument("--replace", action="store_true", help="replace the queued tasks instead of appending")
    p.add_argument("--timeout", type=positive, default=5.0, metavar="S", help="wait this long for the servo's reply")


@command("task", "send a task to a running servo over zenoh and print its reply", _task_args)
def _task(args: argparse.Namespace) -> int:
    from bus.zenoh_session import open_session
    cfg = load_stack(args)
    fields = {**args.json, "kind": args.kind}
    if args.duration is not None:
        fields["duration_s"] = args.duration
    msg = {"id": uuid.uuid4().hex[:8], "task": fields, "mode": "replace" if args.replace else "append"}
    got = threading.Event()
    reply: dict = {}

    def on_reply(sample) -> None:
        d = json.loads(sample.payload.to_bytes())
        if d.get("id") == msg["id"]:
            reply.update(d)
            got.set()

    with open_session(cfg.zenoh) as session:
        sub = session.declare_subscriber(cfg.topics.task_reply, on_reply)
        time.sleep(0.3)
        session.put(cfg.topics.task_command, json.dumps(msg).encode())
        ok = got.wait(args.timeout)
        sub.undeclare()
    if not ok:
        print(f"no reply from the servo within {args.timeout} s", file=sys.stderr)
        return 1
    print(("accepted: " if reply.get("accepted") else "rejected: ") + reply.get("message", ""))
    return 0 if reply.get("accepted") else 2


# --- bench ---------------------------------------------------------------------------------------

BENCHMARKS = ("bus", "core", "transport", "plant", "stack", "analysis", "recorder")


def _benchmark(name: str) -> str:
    if name not in BENCHMARKS:
        raise argparse.ArgumentTypeError(f"invalid choice: {name!r} (choose from {', '.join(BENCHMARKS)})")
    return name


def _bench_args(p: argparse.ArgumentParser) -> None:
    # validated by type, not choices: Python 3.11's argparse checks an empty '*' positional
    # against the choices as one value and refuses it
    p.add_argument("which", nargs="*", type=_benchmark, metavar="{" + ",".join(BENCHMARKS) + "}",
                   help="benchmarks to run (default: all)")
    p.add_argument("--out", type=Path, default=Path("out/bench"), metavar="DIR", help="where bench.json goes")
    p.add_argument("--duration", type=positive, default=60.0, metavar="S", help="length of each real-time stack run")
    p.add_argument("--recorder-run", type=positive, default=600.0, metavar="S",
                   help="servo time of the recorder-memory run at 1 kHz, fed 10x faster than real time (default 600)")
    p.add_argument("--baseline", type=Path, default=None, metavar="DIR",
                   help="core: also time a checkout of other code (with its own .venv) in the same run, e.g. a "
                        "worktree of an older commit")


@command("bench", "figures (compiled core, transport, emulator, full stack, analysis, recorder memory) printed and "
                  "written to JSON", _bench_args)
def _bench(args: argparse.Namespace) -> int:
    from tools.bench import run
    run(list(dict.fromkeys(args.which or BENCHMARKS)), args.out, args.duration, args.recorder_run, args.baseline)
    return 0


# --- bus -----------------------------------------------------------------------------------------

def _bus_only(p: argparse.ArgumentParser) -> None:
    from bus.factory import add_bus_arguments
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="stack configuration; its [bus] table applies")
    add_bus_arguments(p)


def _bus_args(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bus_command", metavar="ACTION", required=True)
    d = sub.add_parser("dump", help="record every frame to .log (candump), .asc or .blf; --decode prints them via the DBC",
                       description="Record the CAN bus. The writer follows the file's extension (.log, .asc, .blf).")
    _bus_only(d)
    d.add_argument("--out", type=Path, metavar="FILE", help="capture file: .log, .asc or .blf")
    d.add_argument("--decode", action="store_true",
                   help="print each frame decoded through the arm's DBC (bus/dbc.py; bus/opspace.dbc for six joints)")
    d.add_argument("--duration", type=positive, metavar="S", help="stop after S seconds")
    d.add_argument("--channel-name", metavar="NAME",
                   help=".log: the interface column (default: the channel if it is an interface name such as "
                        "vcan0, else can0), so that can-utils' canplayer replays the file")
    r = sub.add_parser("replay", help="play a capture back onto the bus with its original timing",
                       description="Play a .log/.asc/.blf capture back onto the bus with its original timing.")
    r.add_argument("capture", type=Path, help="a file written by opspace bus dump (or candump -l, CANalyzer)")
    _bus_only(r)
    r.add_argument("--speed", type=positive, default=1.0, metavar="X", help="time scale (2 = twice as fast)")
    r.add_argument("--from-nodes", action="store_true",
                   help="only the frames the drives and F/T sensor sent (play the emulator's part to a servo)")
    ld = sub.add_parser("load", help="bus utilisation per period from the frames seen (exact bit lengths)",
                        description="Bus utilisation per period, from exact frame lengths including bit stuffing.")
    _bus_only(ld)
    ld.add_argument("--period", type=positive, default=1.0, metavar="S", help="reporting period (default 1 s)")
    ld.add_argument("--duration", type=positive, metavar="S", help="stop after S seconds")


@command("bus", "CAN bus capture (dump), replay and utilisation (load)", _bus_args)
def _bus(args: argparse.Namespace) -> int:
    from tools import busdump
    cfg = load_stack(args)
    if args.bus_command == "dump":
        return busdump.dump(cfg.bus, args.out, args.decode, args.duration, args.channel_name, cfg.load_robot().nq)
    if args.bus_command == "replay":  # --speed and --period are checked by their type (positive)
        return busdump.replay(cfg.bus, args.capture, args.speed, args.from_nodes)
    return busdump.load(cfg.bus, args.period, args.duration)
