"""The compiled servo's parameters and segments, from the ``[servo]`` table, what the master learned
of each drive by SDO, and the planner's segments (``controller/servo/tasks.py``): resolved once,
in Python, and handed to the core (``opspace_core.ServoParams``, ``opspace_core.Segment``)."""

from __future__ import annotations

import numpy as np

import opspace_core as core
from bus.cia402 import EMCY_NAMES
from controller.config import ServoConfig
from controller.servo.law import Gains
from controller.servo.tasks import Segment
from robots.description import FT_SENSOR_FRAME, TOOL_FRAME, RobotDescription

_FRICTION = {"off": 0, "desired": 1, "measured": 2}
_KINDS = {k: getattr(core.Segment.Kind, k)
          for k in ("hold", "goto", "line", "circle", "joint_goto", "force", "identify_payload")}


def sensor_placement(robot: RobotDescription) -> tuple[np.ndarray, np.ndarray] | None:
    """``(R_TS, p_TS)``, the wrist F/T sensor's axes and origin in the tool frame, from the
    controller's model (both frames are fixed to the last link); None when the model has no such
    frames (no force tasks)."""
    model = robot.model
    if not (model.existFrame(FT_SENSOR_FRAME) and model.existFrame(TOOL_FRAME)):
        return None
    S, T = model.frames[model.getFrameId(FT_SENSOR_FRAME)], model.frames[model.getFrameId(TOOL_FRAME)]
    if S.parentJoint != T.parentJoint:
        return None
    X_TS = T.placement.inverse() * S.placement
    return X_TS.rotation.copy(), X_TS.translation.copy()


def core_gains(g: Gains) -> core.Gains:
    out = core.Gains()
    for name in g.__dataclass_fields__:
        setattr(out, name, float(getattr(g, name)))
    return out


def servo_params(cfg: ServoConfig, robot: RobotDescription, *, period_s: float, lockstep: bool, params_every: int,
                 coefficient_delay: int, has_scenario: bool, duration_s: float | None, drives: list[core.DriveInfo],
                 ft_present: bool, ft_every_sync: bool, fd: bool, host_clock_timestamps: bool) -> core.ServoParams:
    p = core.ServoParams()
    p.n, p.period_s, p.lockstep = robot.nq, period_s, lockstep
    p.params_every, p.coefficient_delay = params_every, coefficient_delay
    p.has_scenario, p.duration_s = has_scenario, -1.0 if duration_s is None else float(duration_s)
    p.gains = core_gains(cfg.gains)
    for name in ("feedback_timeout_fraction", "pipelined_lead_fraction",
                 "feedback_loss_fault_s", "coefficient_max_age_s", "start_timeout_s", "lockstep_stall_timeout_s",
                 "velocity_filter_hz", "observer_model_acceleration", "use_drive_velocity", "heartbeat_period_ms",
                 "drive_heartbeat_timeout_periods", "safe_hold_kp", "safe_hold_kv", "stop_timeout_s",
                 "max_joint_speed_rad_s", "max_following_error_m", "glitch_fault_samples", "ft_range_N", "ft_range_Nm",
                 "settle_cycles", "enable_timeout_s", "max_payload_kg", "integral_limit_m_s2", "integral_limit_rad_s2",
                 "force_integral_limit_N", "moment_integral_limit_Nm", "max_align_speed_rad_s", "max_align_angle_deg",
                 "max_comply_speed_m_s", "max_comply_m", "contact_loss_s", "ft_silence_fault_s"):
        setattr(p, name, getattr(cfg, name))
    p.second_order = cfg.estimator == "second_order"
    p.pipelined = cfg.pipelined == "on" or (cfg.pipelined == "auto" and not lockstep)
    p.friction_mode = _FRICTION[cfg.friction_compensation]
    n = robot.nq
    p.joint_pd_kp = np.resize(np.asarray(cfg.joint_pd_kp_Nm_rad, float), n)
    p.joint_pd_kd = np.resize(np.asarray(cfg.joint_pd_kd_Nms_rad, float), n)
    d = robot.drives
    p.set_friction(d.viscous_link_Nms.astype(float), d.coulomb_pos_link_Nm.astype(float),
                   np.abs(d.coulomb_neg_link_Nm).astype(float), 0.01)
    p.drives = drives
    p.ft_present, p.ft_every_sync = ft_present, ft_every_sync
    placement = sensor_placement(robot)
    p.has_sensor_placement = placement is not None
    if placement is not None:
        p.R_TS, p.p_TS = placement
    p.gravity_W = np.asarray(robot.model.gravity.linear, float)
    p.fd, p.host_clock_timestamps = fd, host_clock_timestamps
    p.emcy_names = {int(k): v for k, v in EMCY_NAMES.items()}
    return p


def core_segment(seg: Segment) -> core.Segment:
    """A planned segment as the core samples it (controller/servo/tasks.py's Segment.reference
    and joint_reference are its oracle)."""
    spec = seg.spec
    out = core.Segment()
    out.kind, out.index, out.name = _KINDS[spec.kind], seg.index, seg.name
    out.duration, out.settle_s = float(seg.duration), float(spec.settle_s)
    out.p0, out.p1 = np.asarray(seg.p0, float), np.asarray(seg.p1, float)
    out.R0, out.R1 = np.asarray(seg.R0, float), np.asarray(seg.R1, float)
    if seg.q0 is not None:
        out.q0 = np.asarray(seg.q0, float)
    if seg.q1 is not None:
        out.q1 = np.asarray(seg.q1, float)
    out.m = seg.m
    out.joint_pd = spec.controller == "joint_pd"
    if spec.kvq is not None:
        out.has_kvq, out.kvq = True, float(spec.kvq)
    if spec.perturb_qd_rad_s is not None:
        out.has_perturb, out.perturb_qd = True, np.asarray(spec.perturb_qd_rad_s, float)
    if seg._profile is not None:
        tp = core.Trapezoid()
        tp.distance, tp.v, tp.t_ramp = float(seg._profile.distance), float(seg._profile.v), float(seg._profile.t_ramp)
        out.has_profile, out.profile = True, tp
    if seg._circle is not None:
        c = seg._circle
        out.circle_center, out.circle_u, out.circle_v, out.circle_r = c["center"], c["u"], c["v"], float(c["r"])
    if seg.joint_plan is not None:
        ts, qs, qds = seg.joint_plan
        out.plan_t = [float(t) for t in ts]
        out.plan_q = [np.asarray(q, float) for q in qs]
        out.plan_qd = [np.asarray(q, float) for q in qds]
    if seg.force is not None:
        f = seg.force
        fs = core.ForceSpec()
        fs.f_d_W, fs.n = np.asarray(f.f_d_W, float), np.asarray(f.n, float)
        fs.approach_speed_m_s, fs.ramp_s, fs.contact_N = f.approach_speed_m_s, f.ramp_s, f.contact_N
        fs.approach_limit_m, fs.align, fs.comply = f.approach_limit_m, f.align, f.comply
        if f.free_axis_W is not None:
            fs.has_free_axis, fs.free_axis = True, np.asarray(f.free_axis_W, float)
        if f.m_d_W is not None:
            fs.m_d_W = np.asarray(f.m_d_W, float)
        out.has_force, out.force = True, fs
    if seg.poses is not None:
        out.poses = [np.asarray(R, float) for R in seg.poses]
        out.move_s, out.dwell_s, out.measure_s = float(spec.move_s), float(spec.dwell_s), float(spec.measure_s)
    if seg.null_space is not None:
        ns, t = seg.null_space, core.NullSpaceTask()
        t.active = True
        if ns.q_posture is not None:
            t.has_posture, t.q_posture = True, np.asarray(ns.q_posture, float)
        t.kp_posture, t.kp_limits, t.kp_singularity = float(ns.kp_posture), float(ns.kp_limits), float(ns.kp_singularity)
        t.q_lo, t.q_hi, t.max_accel = np.asarray(ns.q_lo, float), np.asarray(ns.q_hi, float), float(ns.max_accel)
        out.null_space = t
    return out
