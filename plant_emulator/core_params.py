"""The compiled emulator's parameters (``opspace_core.PlantParams``), resolved from the
``[plant]`` table and the robot description once, at the edge.

Every derived number the emulator runs on is worked out here, in Python's arithmetic (rounding
half to even, numpy's products), so the compiled core starts from exactly the numbers the
Python emulator (tests/oracles/plant, its test oracle) worked with.
"""

from __future__ import annotations

import math

import numpy as np

import opspace_core as core
from bus import ids
from bus.errors import ConfigError
from bus.timing import BusTiming
from plant_emulator.config import FaultSpec, PlantConfig
from robots.core_model import core_model
from robots.description import RobotDescription

_FAULT_KINDS = {k: getattr(core.FaultSpec.Kind, k) for k in
                ("drop", "delay", "corrupt", "drive_fault", "encoder_glitch", "bus_off")}
_FRAME_KINDS = {"any": core.FrameKind.any, "TPDO1": core.FrameKind.TPDO1, "TPDO2": core.FrameKind.TPDO2,
                "EMCY": core.FrameKind.EMCY, "HEARTBEAT": core.FrameKind.HEARTBEAT, "SDO_TX": core.FrameKind.SDO_TX,
                "FT": core.FrameKind.FT, "OTHER": core.FrameKind.OTHER, "NMT": core.FrameKind.NMT,
                "SYNC": core.FrameKind.SYNC, "RPDO1": core.FrameKind.RPDO1, "FT_CMD": core.FrameKind.FT_CMD,
                "SDO_RX": core.FrameKind.SDO_RX, "MASTER_HEARTBEAT": core.FrameKind.MASTER_HEARTBEAT}


def physics_step_s(cfg: PlantConfig, sync_period_s: float) -> float:
    """A whole number of physics steps per SYNC period: period / round(period / physics_dt_s)."""
    return sync_period_s / max(1, round(sync_period_s / cfg.physics_dt_s))


def check_drive_count(robot: RobotDescription) -> None:
    """The bus's node layout has a drive for each joint (ConfigError otherwise)."""
    if not 1 <= robot.nq <= ids.MAX_DRIVES:
        raise ConfigError(f"robot {robot.name!r}: {robot.nq} joints; the bus carries 1 to {ids.MAX_DRIVES} drives "
                          "(nodes 1-n, the F/T sensor on n + 1)")


def drive_params(cfg: PlantConfig, robot: RobotDescription, has_brake: np.ndarray) -> list[core.DriveParams]:
    """Each drive's object dictionary defaults, from the drive table: rated torque 0x6076 = the
    configured fraction of the peak (link-side limit / |G|), max torque 0x6072 the peak in per
    mille of it, encoder increments per link radian G cpr / 2 pi, the joint limits in increments."""
    d = robot.drives
    n = robot.nq
    check_drive_count(robot)
    cpr = cfg.drive.encoder_cpr or tuple(d.encoder_cpr)
    out = []
    for j, node_id in enumerate(ids.drive_nodes(n)):
        peak = d.torque_limit_Nm[j]
        rated_mNm = round(cfg.drive.rated_torque_fraction * peak / abs(d.gear_ratio[j]) * 1000.0)
        max_permille = round(1000.0 * peak / (rated_mNm * 1e-3 * abs(d.gear_ratio[j])))
        inc_per_rad = d.gear_ratio[j] * cpr[j] / (2 * math.pi)
        lo, hi = sorted((int(robot.q_min_rad[j] * inc_per_rad), int(robot.q_max_rad[j] * inc_per_rad)))
        p = core.DriveParams()
        p.node, p.gear_ratio, p.encoder_cpr = node_id, float(d.gear_ratio[j]), int(cpr[j])
        p.rated_torque_mNm, p.max_torque_permille = int(rated_mNm), int(max_permille)
        p.rpdo_watchdog_periods, p.sync_timeout_s = cfg.drive.rpdo_watchdog_periods, cfg.drive.sync_timeout_s
        p.quick_stop_option = cfg.drive.quick_stop_option
        damping = cfg.drive.quick_stop_damping_Nms
        p.quick_stop_damping_Nms = damping[j] if j < len(damping) else 1.0
        p.over_torque_fault = cfg.drive.over_torque_fault
        p.has_position_limit = cfg.drive.position_limit_fault
        p.limit_lo, p.limit_hi = lo, hi
        p.has_brake = bool(has_brake[j])
        out.append(p)
    return out


def joint_limits_inc(robot: RobotDescription, p: core.DriveParams, j: int) -> tuple[int, int]:
    """The position limits 0x607D of drive ``j`` (increments), whether they fault or not."""
    inc_per_rad = p.gear_ratio * p.encoder_cpr / (2 * math.pi)
    return tuple(sorted((int(robot.q_min_rad[j] * inc_per_rad), int(robot.q_max_rad[j] * inc_per_rad))))


def fault_spec(spec: FaultSpec) -> core.FaultSpec:
    if spec.frame not in _FRAME_KINDS:
        raise ConfigError(f"plant.faults[{spec.kind}].frame: {spec.frame!r}; allowed: {', '.join(_FRAME_KINDS)}")
    out = core.FaultSpec()
    out.kind, out.frame = _FAULT_KINDS[spec.kind], _FRAME_KINDS[spec.frame]
    out.at_s, out.duration_s = float(spec.at_s), float(min(spec.duration_s, 1e300))
    out.node, out.probability, out.latency_s = int(spec.node), float(spec.probability), float(spec.latency_s)
    out.code, out.offset_inc = int(spec.code), int(spec.offset_inc)
    return out


def plant_params(cfg: PlantConfig, robot: RobotDescription, timing: BusTiming, sync_period_s: float,
                 lockstep: bool) -> core.PlantParams:
    """``robot`` is the true arm (a payload already appended, ``robots.description.with_payload``)."""
    n = robot.nq
    p = core.PlantParams()
    p.n, p.sync_period_s, p.lockstep = n, sync_period_s, lockstep
    p.dt = physics_step_s(cfg, sync_period_s)
    tau = cfg.drive.current_loop_tau_s
    p.alpha = 1.0 - math.exp(-p.dt / tau) if tau > 0 else 1.0
    d, fr = robot.drives, cfg.friction
    zeros = np.zeros(n)
    p.viscous = d.viscous_link_Nms.copy() if fr.enabled and fr.viscous else zeros
    p.tc_pos = d.coulomb_pos_link_Nm.copy() if fr.enabled else zeros
    p.tc_neg = np.abs(d.coulomb_neg_link_Nm) if fr.enabled else zeros
    p.v_eps = fr.coulomb_smoothing_rad_s
    p.q_min, p.q_max = robot.q_min_rad.astype(float), robot.q_max_rad.astype(float)
    p.k_stop, p.c_stop = cfg.hard_stops.stiffness_Nm_rad, cfg.hard_stops.damping_Nms_rad
    has_brake, hold = np.zeros(n, dtype=bool), np.zeros(n)
    for j, torque in zip(cfg.brakes.joints, cfg.brakes.holding_torque_Nm):
        if 1 <= j <= n:
            has_brake[j - 1], hold[j - 1] = True, torque
    p.has_brake, p.hold = has_brake.tolist(), hold
    p.k_brake, p.c_brake = cfg.brakes.stiffness_Nm_rad, cfg.brakes.damping_Nms_rad
    q0 = robot.configuration(cfg.initial_q) if isinstance(cfg.initial_q, str) else np.array(cfg.initial_q, float)
    if q0.size != n:
        raise ConfigError(f"plant.initial_q: {q0.size} values, the robot has {n} joints")
    p.q0 = q0
    p.drives = drive_params(cfg, robot, has_brake)
    p.heartbeat_producer_ms = cfg.drive.heartbeat_producer_ms
    s = cfg.ft_sensor
    p.ft_enabled, p.ft_every_sync = s.enabled, s.trigger == "sync"
    p.ft_noise_N, p.ft_noise_Nm, p.ft_cutoff_hz = s.noise_N, s.noise_Nm, s.cutoff_hz
    p.ft_offset = np.asarray(s.offset_W, float)
    # numpy's generator for this seed (its SeedSequence hashing), handed over as PCG64's state
    st = np.random.default_rng(cfg.seed).bit_generator.state["state"]
    mask = (1 << 64) - 1
    p.set_ft_rng(st["state"] >> 64, st["state"] & mask, st["inc"] >> 64, st["inc"] & mask)
    p.payload_kg, p.payload_com_m = float(cfg.payload_kg), np.asarray(cfg.payload_com_m, float)
    planes = []
    for plane in cfg.contacts:
        normal = np.asarray(plane.normal, dtype=float)
        normal = normal / np.linalg.norm(normal)
        p0 = np.asarray(plane.point_m, dtype=float)
        pl = core.Plane()
        pl.offset, pl.n = float(p0 @ normal), normal
        pl.k, pl.c, pl.mu = plane.stiffness_N_m, plane.damping_Ns_m, plane.friction
        if plane.hole_radius_m > 0:
            pl.hole, pl.center = True, p0
            pl.hole_radius, pl.chamfer, pl.depth = plane.hole_radius_m, plane.hole_chamfer_m, plane.hole_depth_m
        planes.append(pl)
    p.planes, p.face_radius_m = planes, cfg.tool_face_radius_m
    p.faults = [fault_spec(f) for f in cfg.faults]
    seed = abs(cfg.seed ^ 0x5EED)
    if seed >= 1 << 64:
        raise ConfigError(f"plant.seed: {cfg.seed}; allowed below 2^64")
    p.fault_seed = seed
    p.truth_every_n_syncs = cfg.truth_every_n_syncs
    p.timing = core.BusTiming(float(timing.bitrate), bool(timing.fd), float(timing.data_bitrate))
    return p


def new_plant(cfg: PlantConfig, robot: RobotDescription, timing: BusTiming, sync_period_s: float,
              lockstep: bool) -> core.Plant:
    """A synchronous compiled emulator (tests, the in-process lockstep)."""
    return core.Plant(plant_params(cfg, robot, timing, sync_period_s, lockstep), core_model(robot))
