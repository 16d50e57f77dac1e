"""Configuration of the two controller levels (the ``[servo]`` and ``[params]`` tables)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from bus.errors import ConfigError
from bus.settings import from_mapping
from controller.params.quantities import SingularityPolicy
from controller.servo.law import Gains


@dataclass(frozen=True)
class ServoConfig:
    gains: Gains = field(default_factory=Gains)
    # feedback: how long after SYNC the same-cycle servo waits for the TPDOs (real time; it
    # computes on them). Pipelined only corrects its observer with them, so its wait ends when the
    # next cycle starts (pipelined_lead_fraction before the next SYNC): one wake-up then takes all
    # that came, told on time or late by their receive stamps (docs/controller.md)
    feedback_timeout_fraction: float = 0.85
    # pipelined, real time: wake this fraction of a period before each SYNC deadline, compute the
    # law on the prediction to the deadline, then send SYNC and RPDOs together at it (the law off
    # the path between the SYNC and its commands)
    pipelined_lead_fraction: float = 0.25
    # no frame at all from a drive for this long: FAULT (40 ms: 10 cycles at 250 Hz, 40 at 1 kHz;
    # under the drives' own 50 ms SYNC watchdog, above this VM's stalls of tens of ms)
    feedback_loss_fault_s: float = 0.04
    # coefficients older than this put the servo in safe hold (real time); lockstep waits instead
    coefficient_max_age_s: float = 0.1
    # real time: no coefficients this long after the loop started is a FAULT naming what is
    # missing (lockstep: lockstep_stall_timeout_s per coefficient set)
    start_timeout_s: float = 30.0
    lockstep_stall_timeout_s: float = 20.0
    velocity_filter_hz: float = 50.0  # tracking observer bandwidth for qd from encoder increments
    observer_model_acceleration: bool = True  # drive the observer with the model's acceleration
    estimator: Literal["first_order", "second_order"] = "first_order"  # operational position estimator
    use_drive_velocity: bool = False  # enable TPDO2 and use the drives' velocity actual value
    # "on": compute each cycle's torque from the observer's prediction to its SYNC, before the SYNC
    # (the samples of that SYNC correct the observer once the RPDOs are out): one period more
    # latency, the wait for the feedback wire and the law off the deadline path. "auto": on in real time, off in
    # lockstep (no deadlines there, so the freshest data wins). docs/controller.md
    pipelined: Literal["auto", "on", "off"] = "auto"
    friction_compensation: Literal["off", "desired", "measured"] = "desired"
    heartbeat_period_ms: int = 50
    drive_heartbeat_consumer_ms: int = 0  # written to each drive's 0x1016 (0 = off)
    # the servo as heartbeat consumer of the drives: none heard from a drive for this many of its
    # producer periods (0x1017, read at start) while the drives are enabled is a FAULT (0 = off);
    # 3 periods of the default 100 ms: above this VM's stalls, long before anyone would notice
    drive_heartbeat_timeout_periods: float = 3.0
    safe_hold_kp: float = 100.0  # joint-space hold in safe hold (1/s^2)
    safe_hold_kv: float = 20.0
    stop_timeout_s: float = 1.0
    # plausibility: beyond these the servo faults (quick stop) instead of computing on
    max_joint_speed_rad_s: float = 10.0  # estimated joint speed (the PUMA 560's joints reach ~4-8 rad/s)
    max_following_error_m: float = 0.05  # estimated position vs desired, while running a task
    # a sample farther from the prediction than max_joint_speed_rad_s allows is discarded and
    # counted (rejected_samples), as a lost frame; this many of a joint in a row is the fault
    # (1: the first one faults)
    glitch_fault_samples: int = 3
    # the F/T sensor's range: a sample beyond it, not flagged saturated, is implausible (a
    # glitch): discarded and counted (rejected_wrenches), glitch_fault_samples in a row a fault
    ft_range_N: float = 500.0
    ft_range_Nm: float = 25.0
    max_payload_kg: float = 10.0  # an identify_payload task that finds more faults (a wrong sensor or frame)
    integral_limit_m_s2: float = 10.0  # gains.ki_pos: |ki integral| at most this per axis
    integral_limit_rad_s2: float = 50.0  # gains.ki_ori (a tool's unmodelled moment asks tens of rad/s^2)
    settle_cycles: int = 20  # after all drives report OPERATION ENABLED, before the first task
    enable_timeout_s: float = 2.0  # ENABLING longer than this (a drive that will not enable): FAULT
    ft_bias_on_start: bool = True
    # force tasks (controller/servo/force.py): the integral term's clamp, when a contact counts as
    # lost, and how long the sensor may be silent before a force task faults
    force_integral_limit_N: float = 10.0
    moment_integral_limit_Nm: float = 0.5  # aligning force tasks, per axis
    max_align_speed_rad_s: float = 0.5  # aligning force tasks: the face turns at most this fast
    # aligning force tasks: turned farther than this from the planned orientation is a FAULT (the
    # surface is not what the task said, or nothing holds the rotations it set free)
    max_align_angle_deg: float = 10.0
    # complying force tasks: the tool moves across the force at most this fast, and this far from
    # its reference (farther is a FAULT: nothing guides it where the task said)
    max_comply_speed_m_s: float = 0.02
    max_comply_m: float = 0.01
    contact_loss_s: float = 0.05
    ft_silence_fault_s: float = 0.02
    joint_pd_kp_Nm_rad: tuple[float, ...] = (2500.0, 4000.0, 1500.0, 200.0, 150.0, 100.0)
    joint_pd_kd_Nms_rad: tuple[float, ...] = (120.0, 200.0, 60.0, 6.0, 5.0, 3.0)
    task_record_batch: int = 50
    timing_batch: int = 100
    # limits used to validate tasks
    max_speed_m_s: float = 1.5
    max_angular_speed_rad_s: float = 3.0
    max_acceleration_m_s2: float = 15.0
    max_force_N: float = 100.0  # force tasks
    max_moment_Nm: float = 5.0  # force tasks: a desired moment (moment_Nm) at most this
    max_approach_speed_m_s: float = 0.1  # force tasks: the speed the tool may meet a surface at
    workspace_radius_m: float = 0.95  # from the shoulder (joint 2 axis)
    workspace_min_z_m: float = 0.15

    def __post_init__(self) -> None:
        if not self.feedback_loss_fault_s > 0:
            raise ConfigError("servo.feedback_loss_fault_s must be > 0")
        if not (math.isfinite(self.drive_heartbeat_timeout_periods) and self.drive_heartbeat_timeout_periods >= 0):
            raise ConfigError(f"servo.drive_heartbeat_timeout_periods: {self.drive_heartbeat_timeout_periods}; "
                              "allowed >= 0 (0 = off)")
        if not self.max_joint_speed_rad_s > 0 or not self.max_following_error_m > 0:
            raise ConfigError("servo.max_joint_speed_rad_s and servo.max_following_error_m must be > 0")
        if not (self.ft_range_N > 0 and self.ft_range_Nm > 0):
            raise ConfigError("servo.ft_range_N and servo.ft_range_Nm must be > 0")
        if not self.max_payload_kg > 0:
            raise ConfigError("servo.max_payload_kg must be > 0")
        if not (self.gains.ki_pos >= 0 and self.gains.ki_ori >= 0 and self.integral_limit_m_s2 >= 0
                and self.integral_limit_rad_s2 >= 0):
            raise ConfigError("servo.gains.ki_pos, servo.gains.ki_ori, servo.integral_limit_m_s2 and "
                              "servo.integral_limit_rad_s2 must be >= 0")
        if self.glitch_fault_samples < 1:
            raise ConfigError(f"servo.glitch_fault_samples: {self.glitch_fault_samples}; allowed >= 1 (1: the first faults)")
        if not 0.1 <= self.feedback_timeout_fraction <= 0.95:
            raise ConfigError("servo.feedback_timeout_fraction: allowed 0.1 to 0.95 of the period")
        if not (self.force_integral_limit_N >= 0 and self.moment_integral_limit_Nm >= 0 and self.contact_loss_s > 0
                and self.ft_silence_fault_s > 0):
            raise ConfigError("servo.force_integral_limit_N and servo.moment_integral_limit_Nm must be >= 0, "
                              "servo.contact_loss_s and servo.ft_silence_fault_s > 0")
        if not 0.0 < self.max_align_angle_deg <= 45.0 or not self.max_align_speed_rad_s > 0:
            raise ConfigError("servo.max_align_angle_deg: allowed above 0 and up to 45; servo.max_align_speed_rad_s "
                              "must be > 0")
        if not (self.max_comply_speed_m_s > 0 and 0 < self.max_comply_m <= 0.05):
            raise ConfigError("servo.max_comply_speed_m_s must be > 0, servo.max_comply_m above 0 and up to 0.05 m")
        if not (math.isfinite(self.start_timeout_s) and self.start_timeout_s > 0):
            raise ConfigError(f"servo.start_timeout_s: {self.start_timeout_s}; must be > 0 s")
        if not 0.05 <= self.pipelined_lead_fraction <= 0.5:
            raise ConfigError(f"servo.pipelined_lead_fraction: {self.pipelined_lead_fraction}; allowed 0.05 to 0.5 of "
                              "the period (the law and the feedback wait both need time before the next SYNC)")


@dataclass(frozen=True)
class ParamsConfig:
    frame: str = "tool"
    # deliberate model errors of the controller's model (robustness studies)
    model_payload_kg: float = 0.0
    model_mass_scale: float = 1.0
    singularity: SingularityPolicy = field(default_factory=SingularityPolicy)
    timing_batch: int = 20
    # evaluate at q + qd * lookahead_s, not at the latest q: the servo uses the coefficients from
    # (latency) to (latency + one update period) after their sample, so latency + half an update
    # period centres that window on the evaluation point. 12 ms: lockstep's 8 cycles + 5 at 1 kHz,
    # real time's ~7 ms SYNC -> used + 5 (docs/controller.md). 0: the paper's, at the latest q
    lookahead_s: float = 0.012
    # dJ/dq and dg/dq (half the evaluation's cost) for the servo's second-order estimator:
    # "auto" evaluates them when servo.estimator is "second_order" (params_derivatives)
    derivatives: Literal["auto", "on", "off"] = "auto"

    def __post_init__(self) -> None:
        if not (0.0 <= self.lookahead_s <= 0.1):
            raise ConfigError(f"params.lookahead_s: expected 0 to 0.1 s, got {self.lookahead_s!r}")


def servo_config(table: dict) -> ServoConfig:
    return from_mapping(ServoConfig, table, "servo")


def params_config(table: dict) -> ParamsConfig:
    return from_mapping(ParamsConfig, table, "params")


def params_derivatives(params: ParamsConfig, servo: ServoConfig) -> bool:
    """Whether the parameter level evaluates dJ/dq and dg/dq; an error if the servo needs them
    and they are switched off."""
    need = servo.estimator == "second_order"
    if params.derivatives == "off" and need:
        raise ConfigError("params.derivatives = 'off', but servo.estimator = 'second_order' needs dJ/dq and dg/dq")
    return need if params.derivatives == "auto" else params.derivatives == "on"
