"""``opspace``: one console script, one subcommand per job.

Process commands (``plant``, ``params``, ``servo``, ``router``, ``record``, ``up``, ``run``) take
``--config FILE.toml`` plus overrides for the bus (``--can-interface``, ``--can-channel``,
``--bitrate``, ``--fd``, ``--data-bitrate``) and for zenoh and the timing mode. A bad value is
reported as ``opspace <cmd>: error: <option>: <what is wrong>; allowed: ...`` with exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bus.errors import ConfigError, OpspaceError
from bus.factory import add_bus_arguments, bus_overrides

Handler = Callable[[argparse.Namespace], int]
_COMMANDS: list[tuple[str, str, Callable[[argparse.ArgumentParser], None], Handler]] = []


def command(name: str, help_text: str, configure: Callable[[argparse.ArgumentParser], None]) -> Callable[[Handler], Handler]:
    def register(fn: Handler) -> Handler:
        _COMMANDS.append((name, help_text, configure, fn))
        return fn
    return register


def add_stack_arguments(p: argparse.ArgumentParser, timing_mode: bool = True) -> None:
    """--config, the bus overrides, zenoh endpoints, mode and rates."""
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="stack configuration (defaults are embedded)")
    add_bus_arguments(p)
    g = p.add_argument_group("zenoh and timing (override the config file)")
    g.add_argument("--robot-name", metavar="NAME", help="namespace of every zenoh key (default puma560)")
    g.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--zenoh-mode", choices=("client", "peer", "router"), help="zenoh session mode (default client)")
    if timing_mode:
        m = g.add_mutually_exclusive_group()
        m.add_argument("--lockstep", dest="mode", action="store_const", const="lockstep", help="virtual time, reproducible")
        m.add_argument("--realtime", dest="mode", action="store_const", const="realtime", help="monotonic clock (default)")
        g.add_argument("--servo-rate", type=float, metavar="HZ", help="servo / SYNC rate")
        g.add_argument("--params-rate", type=float, metavar="HZ", help="parameter evaluation rate")
        g.add_argument("--preset", metavar="NAME", help="cosmos | classic-can | fd")


def stack_overrides(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    bus = bus_overrides(args)
    if bus:
        out["bus"] = bus
    if getattr(args, "robot_name", None):
        out["robot"] = {"name": args.robot_name}
    z: dict[str, Any] = {}
    if getattr(args, "zenoh_connect", None):
        z["connect"] = list(args.zenoh_connect)
    if getattr(args, "zenoh_mode", None):
        z["mode"] = args.zenoh_mode
    if z:
        out["zenoh"] = z
    for arg, key in (("mode", "mode"), ("servo_rate", "servo_rate_hz"), ("params_rate", "params_rate_hz"), ("preset", "preset")):
        value = getattr(args, arg, None)
        if value is not None:
            out[key] = value
    return out


def load_stack(args: argparse.Namespace):
    from tools.config import resolve
    return resolve(getattr(args, "config", None), stack_overrides(args))


# --- plant -------------------------------------------------------------------------------------

def _plant_args(p: argparse.ArgumentParser) -> None:
    add_stack_arguments(p)
    p.add_argument("--no-zenoh", action="store_true", help="run without zenoh (no debug truth, no liveliness)")
    p.add_argument("--out", type=Path, metavar="DIR", help="write plant-status.json and plant-events.jsonl here")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of physics time")


@command("plant", "the PUMA 560 behind six emulated CiA 402 drives and an F/T sensor on CAN", _plant_args)
def _plant(args: argparse.Namespace) -> int:
    from plant_emulator.process import PlantRun, run
    from tools import rt
    cfg = load_stack(args)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
    rt.apply_from_config(cfg, "plant")
    return run(PlantRun(plant=cfg.plant, robot=cfg.load_robot(), bus=cfg.bus, topics=cfg.topics,
                        zenoh=None if args.no_zenoh else cfg.zenoh, lockstep=cfg.mode == "lockstep",
                        sync_period_s=cfg.servo_period_s, out_dir=args.out, duration_s=args.duration))


# --- entry point -------------------------------------------------------------------------------

def _load_commands() -> None:
    # Later capabilities register their subcommands by import.
    for module in ("tools.commands",):
        try:
            __import__(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise


def build_parser() -> argparse.ArgumentParser:
    _load_commands()
    parser = argparse.ArgumentParser(prog="opspace", description="Operational space control of a PUMA 560, hardware-in-the-loop style.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, help_text, configure, fn in _COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        configure(p)
        p.set_defaults(handler=fn)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except ConfigError as exc:
        parser.exit(2, f"opspace {args.command}: error: {exc}\n")
    except OpspaceError as exc:
        print(f"opspace {args.command}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
