"""The stack configuration: one TOML file for every process, resolved once at the edge.

Resolution order (later wins): the embedded defaults below, an optional preset
(``preset = "cosmos"``), the ``--config FILE.toml`` file, then command-line overrides. The result
is a frozen :class:`StackConfig`; each process takes the tables it needs from it. Unknown keys
and wrong types are errors that name the option (``plant.drive.sync_timeout_s: expected a number``).

Top-level keys::

    mode = "realtime" | "lockstep"
    servo_rate_hz = 1000          # SYNC / servo rate
    params_rate_hz = 100          # parameter evaluation rate
    coefficient_delay_cycles = 8  # lockstep: coefficients of cycle k are used from k + d

Tables: ``[robot]``, ``[bus]``, ``[zenoh]``, ``[plant]``, ``[params]``, ``[servo]``,
``[recorder]``, ``[supervisor]`` (see the dataclasses for every field and its default).
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from bus.errors import ConfigError
from bus.factory import BusConfig
from bus.settings import from_mapping, merge
from bus.topics import Topics, ZenohConfig
from plant_emulator.config import PlantConfig
from robots.description import RobotDescription
from robots.package import load_package, package_dir, stack_defaults

PRESETS: dict[str, dict[str, Any]] = {
    # The paper's COSMOS implementation: servo level 225 Hz, coefficient evaluation 100 Hz.
    "cosmos": {"servo_rate_hz": 225.0, "params_rate_hz": 100.0, "coefficient_delay_cycles": 3},
    # Classic CAN at 1 Mbit/s cannot carry the 1 kHz cycle (see docs/protocol.md): 500 Hz.
    "classic-can": {"servo_rate_hz": 500.0, "bus": {"fd": False, "bitrate": 1_000_000}},
    "fd": {"servo_rate_hz": 1000.0, "bus": {"fd": True, "bitrate": 1_000_000, "data_bitrate": 5_000_000}},
}


@dataclass(frozen=True)
class RobotConfig:
    package: str = "puma560"  # a package in robots/ (robots/<name>/robot.toml), or a package directory
    name: str = ""  # the namespace of every zenoh key (empty: the package's name)

    def directory(self, base: Path | None = None) -> Path:
        """The package's directory: a name in robots/, or a path (relative: to ``base``)."""
        if "/" not in self.package and not self.package.startswith("."):
            return package_dir(self.package)
        path = Path(self.package)
        path = path if path.is_absolute() or base is None else base / path
        if not (path / "robot.toml").is_file():
            raise ConfigError(f"robot.package = {self.package!r}: {path}/robot.toml does not exist")
        return path

    def namespace(self, base: Path | None = None) -> str:
        return self.name or (self.package if "/" not in self.package else self.directory(base).name)


@dataclass(frozen=True)
class StackConfig:
    mode: Literal["realtime", "lockstep"] = "realtime"
    preset: str = ""
    servo_rate_hz: float = 1000.0
    params_rate_hz: float = 100.0
    # d = 8 makes the lockstep coefficient age (d + 0..9 cycles, median 12.5 ms at 1 kHz) what the
    # real-time stack measures on the reference 2-core machine (median 12.9 ms, docs/notebook)
    coefficient_delay_cycles: int = 8
    # lockstep: the UDP port on 127.0.0.1 where the servo takes the emulator's answer notes
    # (bus/answer_notes.py); 0: none (a lost frame is then a stall). opspace run picks one.
    lockstep_note_port: int = 0
    robot: RobotConfig = field(default_factory=RobotConfig)
    bus: BusConfig = field(default_factory=lambda: BusConfig(fd=True))
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    # tables of later capabilities are kept raw here and resolved by their owners
    params: dict = field(default_factory=dict)
    servo: dict = field(default_factory=dict)
    recorder: dict = field(default_factory=dict)
    supervisor: dict = field(default_factory=dict)
    base_dir: str = ""  # directory relative paths in the file are resolved against

    def __post_init__(self) -> None:
        if not 10.0 <= self.servo_rate_hz <= 4000.0:
            raise ConfigError(f"servo_rate_hz: {self.servo_rate_hz}; allowed 10 to 4000 Hz")
        if not 1.0 <= self.params_rate_hz <= self.servo_rate_hz:
            raise ConfigError(f"params_rate_hz: {self.params_rate_hz}; allowed 1 Hz to servo_rate_hz ({self.servo_rate_hz})")
        if self.coefficient_delay_cycles < 0:
            raise ConfigError("coefficient_delay_cycles: must be >= 0")
        if not 0 <= self.lockstep_note_port <= 65535:
            raise ConfigError(f"lockstep_note_port: {self.lockstep_note_port}; allowed 0 (none) or a UDP port")

    @property
    def servo_period_s(self) -> float:
        return 1.0 / self.servo_rate_hz

    @property
    def topics(self) -> Topics:
        return Topics(self.robot.namespace(self._base()))

    def package_dir(self) -> Path:
        """The arm's robot package."""
        return self.robot.directory(self._base())

    def load_robot(self) -> RobotDescription:
        return load_package(self.package_dir())

    def _base(self) -> Path | None:
        return Path(self.base_dir) if self.base_dir else None


def read_toml(path: Path) -> dict[str, Any]:
    """A configuration file: TOML, or JSON (what ``opspace run`` writes for its processes)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"--config: cannot read {path}: {exc.strerror}") from exc
    if path.suffix == ".json":
        try:
            return json.loads(text)
        except ValueError as exc:
            raise ConfigError(f"--config: {path} is not valid JSON: {exc}") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config: {path} is not valid TOML: {exc}") from exc


def resolve(config_file: Path | None = None, overrides: dict[str, Any] | None = None,
            base: dict[str, Any] | None = None) -> StackConfig:
    """Defaults <- preset <- file <- overrides, as a frozen :class:`StackConfig`."""
    return from_mapping(StackConfig, merged_data(config_file, overrides, base))


def merged_data(config_file: Path | None = None, overrides: dict[str, Any] | None = None,
                base: dict[str, Any] | None = None) -> dict[str, Any]:
    """The raw merged tables behind :func:`resolve` (what a child process is handed)."""
    data: dict[str, Any] = dict(base or {})
    if config_file is not None:
        data = merge(data, read_toml(config_file))
        data.setdefault("base_dir", str(config_file.resolve().parent))
    if overrides:
        data = merge(data, overrides)
    preset = data.get("preset", "")
    if preset:
        if preset not in PRESETS:
            raise ConfigError(f"preset: {preset!r} is not a preset; allowed: {', '.join(sorted(PRESETS))}")
        data = merge(merge({}, PRESETS[preset]), data)
    robot = data.get("robot", {})
    if isinstance(robot, dict):  # the arm's own defaults, under everything else
        base_dir = Path(data["base_dir"]) if data.get("base_dir") else None
        rc = from_mapping(RobotConfig, robot, "robot")
        data = merge(merge({}, stack_defaults(rc.directory(base_dir))), data)
    if "bus" in data and isinstance(data["bus"], dict):
        bus = dict(data["bus"])
        bus.setdefault("fd", True)  # the stack's default bus is CAN FD 1/5 Mbit/s
        data["bus"] = bus
    return data
