"""``opspace``: one console script, one subcommand per job.

Process commands (``plant``, ``params``, ``servo``, ``router``, ``record``, ``up``, ``run``) take
``--config FILE.toml`` plus overrides for the bus (``--can-interface``, ``--can-channel``,
``--bitrate``, ``--fd``, ``--data-bitrate``) and for zenoh and the timing mode. A bad value is
reported as ``opspace <cmd>: error: <option>: <what is wrong>; allowed: ...`` with exit code 2.
"""

from __future__ import annotations

import os

# Before numpy loads: one BLAS thread. The loops' matrices are tiny (6 x 21 at most), and an
# OpenBLAS worker thread at normal priority that a SCHED_FIFO loop had to wait for would stall
# it whenever another process preempted the worker.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

from bus.errors import ConfigError, OpspaceError  # noqa: E402
from bus.factory import add_bus_arguments, bus_overrides  # noqa: E402

Handler = Callable[[argparse.Namespace], int]
_COMMANDS: list[tuple[str, str, Callable[[argparse.ArgumentParser], None], Handler]] = []


def command(name: str, help_text: str, configure: Callable[[argparse.ArgumentParser], None]) -> Callable[[Handler], Handler]:
    def register(fn: Handler) -> Handler:
        _COMMANDS.append((name, help_text, configure, fn))
        return fn
    return register


def add_stack_arguments(p: argparse.ArgumentParser, timing_mode: bool = True, scenario_option: bool = True) -> None:
    """--config, the bus overrides, zenoh endpoints, mode and rates."""
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="stack configuration (defaults are embedded)")
    if scenario_option:
        p.add_argument("--scenario", type=Path, metavar="SCENARIO.toml", help="a scenario whose [stack] table applies")
    add_bus_arguments(p)
    g = p.add_argument_group("zenoh and timing (override the config file)")
    g.add_argument("--robot", metavar="PACKAGE", help="the arm: a package in robots/ (puma560, ur5) or a package "
                                                      "directory (default puma560)")
    g.add_argument("--robot-name", metavar="NAME", help="namespace of every zenoh key (default: the package's name)")
    g.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--zenoh-mode", choices=("client", "peer", "router"), help="zenoh session mode (default client)")
    g.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                   help="where this process listens, e.g. tcp/127.0.0.1:0 (a free port; repeatable)")
    if timing_mode:
        m = g.add_mutually_exclusive_group()
        m.add_argument("--lockstep", dest="mode", action="store_const", const="lockstep", help="virtual time, reproducible")
        m.add_argument("--realtime", dest="mode", action="store_const", const="realtime", help="monotonic clock (default)")
        g.add_argument("--servo-rate", type=float, metavar="HZ", help="servo / SYNC rate")
        g.add_argument("--params-rate", type=float, metavar="HZ", help="parameter evaluation rate")
        g.add_argument("--coefficient-delay", type=int, metavar="CYCLES",
                       help="lockstep: coefficients evaluated at cycle k are used from cycle k + CYCLES")
        g.add_argument("--preset", metavar="NAME", help="cosmos | classic-can | fd")


def positive(text: str) -> float:
    """An argparse type: a finite number > 0 (durations, timeouts, periods, speeds)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def stack_overrides(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    bus = bus_overrides(args)
    if bus:
        out["bus"] = bus
    robot = {k: v for k, v in (("package", getattr(args, "robot", None)), ("name", getattr(args, "robot_name", None)))
             if v}
    if robot:
        out["robot"] = robot
    z: dict[str, Any] = {}
    if getattr(args, "zenoh_connect", None):
        z["connect"] = list(args.zenoh_connect)
    if getattr(args, "zenoh_mode", None):
        z["mode"] = args.zenoh_mode
    if getattr(args, "zenoh_listen", None):
        z["listen"] = list(args.zenoh_listen)
    if z:
        out["zenoh"] = z
    for arg, key in (("mode", "mode"), ("servo_rate", "servo_rate_hz"), ("params_rate", "params_rate_hz"),
                     ("coefficient_delay", "coefficient_delay_cycles"), ("preset", "preset")):
        value = getattr(args, arg, None)
        if value is not None:
            out[key] = value
    return out


def load_stack(args: argparse.Namespace):
    """The frozen stack configuration: defaults <- --config <- --scenario's [stack] <- options."""
    from bus.settings import merge
    from tools.config import resolve
    scenario_overrides: dict[str, Any] = {}
    if getattr(args, "scenario", None):
        from controller.servo.tasks import load_scenario
        sc = load_scenario(args.scenario)
        scenario_overrides = dict(sc.stack)
        if sc.initial_q:
            scenario_overrides = merge(scenario_overrides, {"plant": {"initial_q": sc.initial_q}})
    return resolve(getattr(args, "config", None), merge(scenario_overrides, stack_overrides(args)))


# --- entry point -------------------------------------------------------------------------------

def _load_commands() -> None:
    # Later capabilities register their subcommands by import.
    for module in ("tools.commands", "tools.analysis.commands", "tools.campaign.commands"):
        try:
            __import__(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("opspace-hil")
    except PackageNotFoundError:  # run from a checkout that is not installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    _load_commands()
    parser = argparse.ArgumentParser(prog="opspace", description="Operational space control of a PUMA 560, hardware-in-the-loop style.")
    parser.add_argument("--version", action="version", version=f"opspace-hil {_version()}")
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
    # ``python -m tools.cli`` runs this file as __main__; subcommands register on ``tools.cli``
    from tools.cli import main as _main
    sys.exit(_main())
