"""Configuration of the plant emulator (the ``[plant]`` table of a stack TOML file).

Every field has the default the emulator runs with when nothing is configured; the units are
in the names. Values are checked once here, at the edge.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from bus.errors import ConfigError


@dataclass(frozen=True)
class DriveConfig:
    """Settings shared by the six emulated CiA 402 drives (the object dictionary's defaults)."""

    current_loop_tau_s: float = 0.0003  # first-order current (torque) loop lag, 0x2000
    rated_torque_fraction: float = 0.5  # motor rated torque 0x6076 = this x peak (link-side limit / |G|)
    rpdo_watchdog_periods: int = 5  # SYNC periods without an RPDO before a fault (0x2001); 0 = off
    # no SYNC for this long while enabled -> fault (0x2002); 0 = off. 50 ms: the shared 2-vCPU
    # reference machine stalls a process for 10-20 ms now and then (docs/notebook, machine
    # floor), which at 20 ms faulted about one 60 s run in three; on a dedicated real-time host
    # a few SYNC periods is the usual setting
    sync_timeout_s: float = 0.05
    heartbeat_producer_ms: int = 100  # 0x1017
    quick_stop_option: int = 6  # 0x605A: 2 -> switch on disabled after stopping, 6 -> stay in quick stop
    quick_stop_damping_Nms: tuple[float, ...] = (60.0, 120.0, 40.0, 3.0, 3.0, 3.0)
    over_torque_fault: bool = False  # a target above max torque 0x6072 faults (0x8311) instead of saturating
    position_limit_fault: bool = False  # leaving the joint limits faults (0x8612)
    encoder_cpr: tuple[float, ...] = ()  # counts per motor revolution; empty: the robot's table

    def __post_init__(self) -> None:
        if not 0.0 <= self.current_loop_tau_s <= 0.01:
            raise ConfigError(f"plant.drive.current_loop_tau_s: {self.current_loop_tau_s} s; allowed: 0 to 0.01 s")
        if not 0.05 <= self.rated_torque_fraction <= 1.0:
            raise ConfigError("plant.drive.rated_torque_fraction: allowed 0.05 to 1.0")
        if self.quick_stop_option not in (0, 2, 6):
            raise ConfigError(f"plant.drive.quick_stop_option: {self.quick_stop_option}; allowed: 0, 2, 6")
        if self.rpdo_watchdog_periods < 0 or self.sync_timeout_s < 0:
            raise ConfigError("plant.drive: watchdog settings must be >= 0 (0 = off)")


@dataclass(frozen=True)
class FrictionConfig:
    enabled: bool = True
    # Coulomb friction is smoothed as Tc * tanh(qd / v_eps) (Tc+ above zero, Tc- below).
    coulomb_smoothing_rad_s: float = 0.01
    viscous: bool = True


@dataclass(frozen=True)
class BrakeConfig:
    joints: tuple[int, ...] = (1, 2, 3)  # 1-based; the PUMA 560 has holding brakes on 1-3
    holding_torque_Nm: tuple[float, ...] = (80.0, 160.0, 90.0)
    stiffness_Nm_rad: float = 5.0e4
    damping_Nms_rad: float = 500.0


@dataclass(frozen=True)
class HardStopConfig:
    stiffness_Nm_rad: float = 2.0e4
    damping_Nms_rad: float = 200.0


@dataclass(frozen=True)
class FtSensorConfig:
    enabled: bool = True
    trigger: Literal["sync", "request"] = "sync"  # sample on every SYNC, or on the 0x02 request (ATI style)
    noise_N: float = 0.05  # white noise standard deviation, forces
    noise_Nm: float = 0.002  # and torques
    offset_W: tuple[float, ...] = (0.4, -0.3, 0.8, 0.01, -0.02, 0.005)  # gauge offset until biased (Fx..Tz)
    cutoff_hz: float = 0.0  # first-order low-pass; 0 = off

    def __post_init__(self) -> None:
        if len(self.offset_W) != 6:
            raise ConfigError("plant.ft_sensor.offset_W: expected 6 values (Fx, Fy, Fz, Tx, Ty, Tz)")


@dataclass(frozen=True)
class PlaneContact:
    """A compliant plane the tool point cannot pass: ``(p - point) . normal >= 0`` is free space -
    optionally with a round hole at ``point_m`` (``hole_radius_m > 0``): a 45 deg chamfer
    ``hole_chamfer_m`` wide around it, walls, and a bottom ``hole_depth_m`` below the chamfer
    (plant_emulator/environment.py). The hole is in the tool point's terms: for a peg of radius
    ``r`` in a bore of radius ``R``, ``hole_radius_m = R - r``, the clearance."""

    point_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    stiffness_N_m: float = 2.0e4
    damping_Ns_m: float = 100.0
    friction: float = 0.2
    hole_radius_m: float = 0.0
    hole_chamfer_m: float = 0.0
    hole_depth_m: float = 0.02

    def __post_init__(self) -> None:
        if not (self.hole_radius_m >= 0 and self.hole_chamfer_m >= 0 and self.hole_depth_m > 0):
            raise ConfigError(f"plant.contacts: hole_radius_m {self.hole_radius_m} and hole_chamfer_m "
                              f"{self.hole_chamfer_m} must be >= 0, hole_depth_m {self.hole_depth_m} > 0")
        if self.hole_chamfer_m > 0 and self.hole_radius_m == 0:
            raise ConfigError("plant.contacts: a hole_chamfer_m needs a hole (hole_radius_m > 0)")


@dataclass(frozen=True)
class FaultSpec:
    """One fault to inject. ``kind`` and the fields it uses:

    * ``drop``      - drop frames with ``probability`` (of ``frame`` kind / ``node``) in [at_s, at_s + duration_s)
    * ``delay``     - matching frames queued in [at_s, at_s + duration_s) become ready ``latency_s``
      later, once each, then arbitrate as usual (a late drive)
    * ``corrupt``   - flip a random payload bit of matching frames with ``probability``
    * ``drive_fault`` - drive ``node`` faults at ``at_s`` with EMCY ``code``
    * ``encoder_glitch`` - drive ``node`` reports ``offset_inc`` extra increments for ``duration_s``
    * ``bus_off``   - the emulator's controller is bus-off (sends and receives nothing) for ``duration_s``
    """

    kind: Literal["drop", "delay", "corrupt", "drive_fault", "encoder_glitch", "bus_off"]
    at_s: float = 0.0
    duration_s: float = float("inf")
    frame: str = "any"  # TPDO1, TPDO2, EMCY, HEARTBEAT, SDO_TX, FT, RPDO1, SYNC, any
    node: int = 0  # 0 = any node
    probability: float = 1.0
    latency_s: float = 0.0
    code: int = 0x1000
    offset_inc: int = 1000

    def __post_init__(self) -> None:
        if not 0.0 <= self.probability <= 1.0:
            raise ConfigError(f"plant.faults[{self.kind}].probability: {self.probability}; allowed 0..1")


@dataclass(frozen=True)
class PlantConfig:
    physics_dt_s: float = 0.00025
    initial_q: str | tuple[float, ...] = "qn"  # a named configuration of the robot, or joint angles
    payload_kg: float = 0.0
    payload_com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    nominal_sync_period_s: float = 0.001  # used only to pace real time before the first SYNC
    truth_every_n_syncs: int = 1  # debug ground truth on zenoh every N SYNCs (0 = off)
    # real time: frames that finish on the modelled wire within this much of now go out together
    # (the host's own wake-up jitter is larger; lockstep releases at once regardless)
    release_resolution_s: float = 50e-6
    seed: int = 0
    drive: DriveConfig = field(default_factory=DriveConfig)
    friction: FrictionConfig = field(default_factory=FrictionConfig)
    brakes: BrakeConfig = field(default_factory=BrakeConfig)
    hard_stops: HardStopConfig = field(default_factory=HardStopConfig)
    ft_sensor: FtSensorConfig = field(default_factory=FtSensorConfig)
    contacts: tuple[PlaneContact, ...] = ()
    # the tool touches the planes with its point (0) or a flat round face of this radius in its
    # x-y plane (four contact points; plant_emulator/environment.py)
    tool_face_radius_m: float = 0.0
    faults: tuple[FaultSpec, ...] = ()

    def __post_init__(self) -> None:
        if not 1e-5 <= self.physics_dt_s <= 0.002:
            raise ConfigError(f"plant.physics_dt_s: {self.physics_dt_s}; allowed 1e-5 to 0.002 s")
        if not 0.0 <= self.tool_face_radius_m <= 0.2:
            raise ConfigError(f"plant.tool_face_radius_m: {self.tool_face_radius_m}; allowed 0 (the tool point) to 0.2 m")
