"""The scenario report (``report.json``) computed from a run's streams. Schema ``opspace.report/1``::

    {
      "schema": "opspace.report/1", "scenario": str, "mode": "lockstep" | "realtime",
      "servo_rate_hz": float, "params_rate_hz": float, "coefficient_delay_cycles": int, "ok": bool,
      "segments": [{"name", "kind", "space", "controller", "t_start_s", "t_end_s", "cycles",
                    "pos_err_mm": {"rms", "max"}, "ori_err_deg": {"rms", "max"}, "final_pos_err_mm",
                    "torque_saturated_cycles", "max_abs_torque_Nm": [...],
                    "line_dev_mm": {"rms", "max"}            (line segments),
                    "nonsingular_pos_err_mm": {"rms", "max"}, "singular_cycles"  (6-D segments),
                    "self_motion": {"peak_rad_s", "final_rad_s"}  (position-only segments: joint
                                   speed, peak in the first 0.3 s and at the end),
                    "payload": {"mass_kg", "com_m", "offset", "residual_rms", "condition", "samples"}
                               (identify_payload segments: the payload found, its centre of mass in
                               the tool frame, the sensor's offsets (N, N m), the fit's residual,
                               the normal equations' condition, the samples used),
                    "null_space": {"log_w6": {"start", "final", "min"}, "limit_margin_deg": {"start", "min"},
                                   "posture_err_deg": {"start", "final"}}  (segments with a null-space
                                   task: the log of the manipulability sqrt(det(J6 J6^T)), the
                                   smallest distance of any joint from its limit, |q - posture|),
                    "force": {"force_N", "contact_s", "regulated_cycles", "force_err_N": {"rms", "max"},
                              "peak_normal_force_N", "contacts_lost", "across_force_N": {"rms", "max"},
                              "align", "comply", "free_axis",
                              "moment_Nm": {"rms", "max"}, "peak_moment_Nm", "final_moment_Nm"}
                             (force segments: pos_err_mm is then the error across the force direction
                              only - and a free axis's; the force error is the true applied force along it minus the
                              reference, once the reference is force_N; contact_s from the segment's
                              start, null if none; moment_Nm the true applied moment about the tool
                              point across the force less the desired one (moment_Nm), once
                              regulated - peak_moment_Nm its largest in the segment, final_moment_Nm its
                              mean over the segment's last 0.1 s; aligning segments' ori_err_deg is
                              about the force direction only; across_force_N the true applied force
                              across the force direction (along the free axis, with one) once
                              regulated - a complying task's target is zero - and a complying
                              segment's pos_err_mm the displacement across
                              the force its compliance allowed),
                    "acceptance": {...}, "violations": [...]}],
      "timing": {"servo_period_us": {p50, p99, p999, max}, "wakeup_lateness_us": {...},
                 "deadline_misses": int, "skipped_cycles": int, "feedback_incomplete": int,
                 "coefficient_age_ms": {...}, "bus_load": {"mean", "max"}, "modelled_feedback_us": {...}},
      "faults": [...], "counters": {...},
      "drives_at_end": {"1": "READY_TO_SWITCH_ON", ...},   # each drive's CiA 402 state when the
                                # plant stopped; one left enabled is a fault and the run is not ok
      "wallclock": {...}      # measurements of the host (compute times, real latencies): never
    }                         # reproducible, so kept apart from everything else; in real time
                              # "host" too: its speed before and after, its steal (tools/host.py)

Errors are measured against ground truth: the emulator's true joint angles (debug topic) at each
SYNC, through the true model's forward kinematics, against the servo's desired pose of the same
cycle; forces against the emulator's true contact wrench of that SYNC (not the sensor's reading). In lockstep every number outside ``wallclock`` is a pure function of the scenario.
"""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pinocchio as pin

from bus.cia402 import LIVE
from controller.servo.force import ForcePhase
from controller.servo.law import exp_so3, log_so3
from controller.servo.tasks import Acceptance, NullSpaceSpec, Scenario, force_vectors_W, posture_of
from robots.description import TOOL_FRAME, RobotDescription

SCHEMA = "opspace.report/1"
LIVE_STATES = frozenset(s.name for s in LIVE)  # a drive left in one is not safe
FINAL_WINDOW_S = 0.1  # a force segment's final moment: its mean over this end of the segment


def pct(values: np.ndarray, scale: float = 1.0, digits: int = 3) -> dict[str, float]:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"p50": math.nan, "p99": math.nan, "p999": math.nan, "max": math.nan, "n": 0}
    q = np.percentile(v, [50, 99, 99.9])
    return {"p50": round(float(q[0]) * scale, digits), "p99": round(float(q[1]) * scale, digits),
            "p999": round(float(q[2]) * scale, digits), "max": round(float(v.max()) * scale, digits), "n": int(v.size)}


def rms_max(x: np.ndarray, digits: int = 4) -> dict[str, float]:
    x = np.asarray(x, float)
    if x.size == 0:
        return {"rms": math.nan, "max": math.nan}
    return {"rms": round(float(np.sqrt(np.mean(x * x))), digits), "max": round(float(np.max(np.abs(x))), digits)}


class TruthKinematics:
    def __init__(self, robot: RobotDescription) -> None:
        self.model = robot.model
        self.data = self.model.createData()
        self.frame = robot.frame_id(TOOL_FRAME)
        self.named_q = robot.named_configurations

    def pose_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.frame)
        X = self.data.oMf[self.frame]
        J = pin.getFrameJacobian(self.model, self.data, self.frame, pin.LOCAL_WORLD_ALIGNED)
        return X.translation.copy(), X.rotation.copy(), J.copy()


def _violations(seg: dict, acc: Acceptance) -> list[str]:
    out = []
    checks = [("pos_err_mm", "rms", acc.max_pos_rms_mm, "max_pos_rms_mm"), ("pos_err_mm", "max", acc.max_pos_max_mm, "max_pos_max_mm"),
              ("ori_err_deg", "rms", acc.max_ori_rms_deg, "max_ori_rms_deg"), ("ori_err_deg", "max", acc.max_ori_max_deg, "max_ori_max_deg"),
              ("nonsingular_pos_err_mm", "max", acc.max_nonsingular_pos_max_mm, "max_nonsingular_pos_max_mm")]
    for key, stat, bound, name in checks:
        if math.isfinite(bound):
            v = seg.get(key, {}).get(stat, math.nan)
            if not (v <= bound):
                out.append(f"{name}: {v} > {bound}")
    if math.isfinite(acc.max_final_pos_err_mm) and not (seg.get("final_pos_err_mm", math.nan) <= acc.max_final_pos_err_mm):
        out.append(f"max_final_pos_err_mm: {seg.get('final_pos_err_mm')} > {acc.max_final_pos_err_mm}")
    force = seg.get("force")
    for key, stat, bound, name in (("force_err_N", "rms", acc.max_force_err_rms_N, "max_force_err_rms_N"),
                                   ("force_err_N", "max", acc.max_force_err_max_N, "max_force_err_max_N"),
                                   ("moment_Nm", "rms", acc.max_moment_rms_Nm, "max_moment_rms_Nm"),
                                   ("moment_Nm", "max", acc.max_moment_max_Nm, "max_moment_max_Nm"),
                                   ("final_moment_Nm", None, acc.max_final_moment_Nm, "max_final_moment_Nm")):
        if math.isfinite(bound) and force is not None:
            v = force[key] if stat is None else force[key][stat]
            if not (v <= bound):  # NaN too: the force never reached its reference
                out.append(f"{name}: {v} > {bound}" if math.isfinite(v) else f"{name}: the force never reached force_N")
    if seg["torque_saturated_cycles"] > acc.max_torque_saturated_cycles:
        out.append(f"max_torque_saturated_cycles: {seg['torque_saturated_cycles']} > {acc.max_torque_saturated_cycles}")
    return out


def force_metrics(cols: dict, rows: list[int], w_true_applied_W: np.ndarray, spec) -> dict:
    """A force segment's figures (see the schema above); ``w_true_applied_W`` (force, moment about
    the tool point) per row of ``rows``."""
    t = cols["t_s"][rows]
    f_d, m_d, axis = force_vectors_W(spec, exp_so3(cols["r_des"][rows[0]]))
    n = f_d / np.linalg.norm(f_d)
    phase = cols["force_phase"][rows]
    f_n = w_true_applied_W[:, :3] @ n
    m = w_true_applied_W[:, 3:]
    m_t = np.linalg.norm(m - np.outer(m @ n, n) - (0.0 if m_d is None else m_d), axis=1)  # from the desired moment
    f_t = np.abs(w_true_applied_W[:, :3] @ axis) if axis is not None else \
        np.linalg.norm(w_true_applied_W[:, :3] - np.outer(f_n, n), axis=1)
    regulated = phase == float(ForcePhase.REGULATE)
    err = f_n[regulated] - cols["f_des_W"][rows][regulated] @ n
    contact = np.where(phase >= float(ForcePhase.RAMP))[0]
    return {"force_N": round(float(np.linalg.norm(spec.force_N)), 4),
            "contact_s": round(float(t[contact[0]] - t[0]), 6) if contact.size else None,
            "regulated_cycles": int(regulated.sum()), "force_err_N": rms_max(err),
            "peak_normal_force_N": round(float(f_n.max()), 4),
            "contacts_lost": int(np.sum((phase[1:] == float(ForcePhase.APPROACH)) & (phase[:-1] >= float(ForcePhase.RAMP)))),
            "across_force_N": rms_max(f_t[regulated]),
            "align": bool(spec.align), "comply": bool(spec.comply), "free_axis": axis is not None,
            "moment_Nm": rms_max(m_t[regulated]),
            "peak_moment_Nm": round(float(m_t.max()), 4),
            "final_moment_Nm": round(float(np.mean(m_t[t >= t[-1] - FINAL_WINDOW_S])), 4)}


def null_space_metrics(ns: NullSpaceSpec, q: np.ndarray, log_w6: np.ndarray, kin: TruthKinematics) -> dict:
    """A segment with a null-space task: what it chose (see the schema above), from the true q."""
    lo, hi = kin.model.lowerPositionLimit, kin.model.upperPositionLimit
    margin = np.minimum(q - lo, hi - q).min(axis=1)
    out = {"log_w6": {"start": round(float(log_w6[0]), 5), "final": round(float(log_w6[-1]), 5),
                      "min": round(float(log_w6.min()), 5)},
           "limit_margin_deg": {"start": round(math.degrees(margin[0]), 4), "min": round(math.degrees(margin.min()), 4)}}
    q_p = posture_of(ns, kin.named_q)  # the planner accepted it: a known name
    if q_p is not None:
        err = np.degrees(np.linalg.norm(q - q_p, axis=1))
        out["posture_err_deg"] = {"start": round(float(err[0]), 4), "final": round(float(err[-1]), 4)}
    return out


def segment_metrics(cols: dict, truth_idx: dict[int, int], truth_q: list, truth_qd: list, kin: TruthKinematics,
                    segments: list[dict], scenario: Scenario, period_s: float,
                    truth_f_ext: list | None = None) -> list[dict]:
    out = []
    if not cols:
        return out
    cycles = cols["cycle"].astype(int)
    seg_of = cols["segment"].astype(int)
    for s in segments:
        i = s["index"]
        spec = scenario.tasks[i] if i < len(scenario.tasks) else None
        sel = np.where(seg_of == i)[0]
        entry = {"name": s["name"], "kind": s["kind"], "space": spec.space if spec else "pose",
                 "controller": spec.controller if spec else "opspace", "cycles": int(sel.size)}
        rows = [r for r in sel if int(cycles[r]) in truth_idx]
        if not rows:
            entry.update(missing=True, torque_saturated_cycles=0, violations=["no samples"])
            out.append(entry)
            continue
        entry["t_start_s"] = round(float(cols["t_s"][rows[0]]), 6)
        entry["t_end_s"] = round(float(cols["t_s"][rows[-1]]) + period_s, 6)
        pos_err, ori_err, ns_err, line_dev, log_w6, qs = [], [], [], [], [], []
        singular = 0
        p_start, p_end = cols["p_des_m"][rows[0]], cols["p_des_m"][rows[-1]]
        axis = p_end - p_start
        axis_n = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-9 else None
        forced = s["kind"] == "force" and spec is not None and spec.force_N is not None
        f_d, _, free_axis = force_vectors_W(spec, exp_so3(cols["r_des"][rows[0]])) if forced else (None, None, None)
        n_f = f_d / np.linalg.norm(f_d) if forced else None
        aligning = forced and spec.align  # the rotations across the force are the moments' to decide
        for r in rows:
            q = truth_q[truth_idx[int(cycles[r])]]
            p, R, J = kin.pose_and_jacobian(q)
            e = p - cols["p_des_m"][r]
            if n_f is not None:  # along the force direction the force decides the position
                e = e - (e @ n_f) * n_f
                if free_axis is not None:  # and along a free axis the contact does
                    e = e - (e @ free_axis) * free_axis
            pos_err.append(np.linalg.norm(e))
            e_rot = log_so3(R @ exp_so3(cols["r_des"][r]).T)
            ori_err.append(abs(float(e_rot @ n_f)) if aligning else np.linalg.norm(e_rot))
            if s["kind"] == "line" and axis_n is not None:
                d = p - p_start
                line_dev.append(np.linalg.norm(d - (d @ axis_n) * axis_n))
            U, sv, _ = np.linalg.svd(J)
            qs.append(q)
            log_w6.append(float(np.sum(np.log(sv))))  # log sqrt(det(J J^T))
            if sv[-1] / sv[0] < 1e-2:
                singular += 1
                u_p = U[:3, -1]
                if np.linalg.norm(u_p) > 0.05:
                    u_p = u_p / np.linalg.norm(u_p)
                    e = e - (e @ u_p) * u_p
            ns_err.append(np.linalg.norm(e))
        pos = np.array(pos_err) * 1e3
        entry["pos_err_mm"] = rms_max(pos)
        entry["ori_err_deg"] = rms_max(np.degrees(ori_err))
        entry["final_pos_err_mm"] = round(float(pos[-1]), 4)
        entry["nonsingular_pos_err_mm"] = rms_max(np.array(ns_err) * 1e3)
        entry["singular_cycles"] = singular
        if line_dev:
            entry["line_dev_mm"] = rms_max(np.array(line_dev) * 1e3)
        if spec is not None and spec.null_space is not None:
            entry["null_space"] = null_space_metrics(spec.null_space, np.array(qs), np.array(log_w6), kin)
        sat = cols["saturated"][sel]
        entry["torque_saturated_cycles"] = int(np.sum(sat > 0.5))
        entry["max_abs_torque_Nm"] = np.round(np.abs(cols["tau_Nm"][sel]).max(axis=0), 3).tolist()
        if entry["space"] == "position":
            speed = np.linalg.norm(np.array([truth_qd[truth_idx[int(cycles[r])]] for r in rows]), axis=1)
            early = speed[: max(1, int(round(0.3 / period_s)))]
            entry["self_motion"] = {"peak_rad_s": round(float(early.max()), 5), "final_rad_s": round(float(speed[-1]), 5)}
        if forced and truth_f_ext:
            w_app = -np.array([truth_f_ext[truth_idx[int(cycles[r])]] for r in rows])
            entry["force"] = force_metrics(cols, rows, w_app, spec)
        acc = spec.acceptance if spec and spec.acceptance else scenario.acceptance
        entry["acceptance"] = {k: v for k, v in asdict(acc).items() if isinstance(v, (int, float)) and math.isfinite(v)
                               and v < 1e9}
        entry["violations"] = _violations(entry, acc)
        out.append(entry)
    return out


def trace_arrays(collector, robot: RobotDescription) -> dict[str, np.ndarray]:
    """Per-cycle arrays of a run (``DIR/trace.npz``): desired vs true pose, torques, segment."""
    cols = collector.task_columns()
    idx = collector.truth_by_sync()
    if not cols:
        return {}
    kin = TruthKinematics(robot)
    keep = [r for r in range(cols["cycle"].size) if int(cols["cycle"][r]) in idx]
    p_true = np.zeros((len(keep), 3))
    ori = np.zeros(len(keep))
    q_true = np.zeros((len(keep), robot.nq))
    f_true = np.zeros((len(keep), 3))
    for i, r in enumerate(keep):
        if collector.truth_f_ext:
            f_true[i] = -collector.truth_f_ext[idx[int(cols["cycle"][r])]][:3]
        q = collector.truth_q[idx[int(cols["cycle"][r])]]
        p, R, _ = kin.pose_and_jacobian(q)
        p_true[i], q_true[i] = p, q
        ori[i] = np.linalg.norm(log_so3(R @ exp_so3(cols["r_des"][r]).T))
    out = {k: v[keep] for k, v in cols.items()}
    out.update(p_true_m=p_true, q_true_rad=q_true, ori_err_true_rad=ori, f_applied_true_W=f_true)
    return out


def build_report(*, scenario: Scenario, mode: str, servo_rate_hz: float, params_rate_hz: float, delay: int,
                 collector, servo_result: dict | None, plant_status: dict | None, params_result: dict | None,
                 robot: RobotDescription) -> dict:
    period = 1.0 / servo_rate_hz
    lockstep = mode == "lockstep"
    cols = collector.task_columns()
    truth_idx = collector.truth_by_sync()
    segments = (servo_result or {}).get("segments", [])
    seg = segment_metrics(cols, truth_idx, collector.truth_q, collector.truth_qd, TruthKinematics(robot), segments,
                          scenario, period, collector.truth_f_ext)
    for ev in collector.events:  # what an identify_payload segment found
        if ev.get("type") == "payload_identified" and 0 <= int(ev.get("segment", -1)) < len(seg):
            seg[int(ev["segment"])]["payload"] = {k: ev[k] for k in ("mass_kg", "com_m", "offset", "residual_rms",
                                                                    "condition", "samples")}
    tim = collector.timing_columns("servo")
    counters = (servo_result or {}).get("counters", {})
    timing: dict = {"deadline_misses": int(counters.get("deadline_misses", 0)),
                    "skipped_cycles": int(counters.get("skipped_cycles", 0)),
                    "feedback_incomplete": int(counters.get("feedback_incomplete", 0))}
    wall: dict = {}
    if tim:
        if lockstep:
            timing["servo_period_us"] = {"p50": period * 1e6, "p99": period * 1e6, "p999": period * 1e6,
                                         "max": period * 1e6, "virtual": True}
            timing["wakeup_lateness_us"] = {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0, "virtual": True}
            wall["servo_cycle_us"] = pct(tim["period_s"][1:], 1e6)
            if loop_s := (servo_result or {}).get("loop_s"):
                # the servo loop's wall time, first cycle to last (not the processes' start-up)
                wall["cycles_s"] = round(loop_s, 3)
                wall["realtime_factor"] = round(int(counters.get("cycles", 0)) * period / loop_s, 1)
        else:
            timing["servo_period_us"] = pct(tim["period_s"][1:], 1e6)
            timing["wakeup_lateness_us"] = pct(tim["woke_s"] - tim["scheduled_s"], 1e6)
        timing["coefficient_age_ms"] = pct(tim["coeff_age_s"], 1e3)
        wall["compute_us"] = pct(tim["compute_s"], 1e6)
        wall["cycle_cpu_us"] = pct(tim["cpu_s"], 1e6)
        wall["feedback_latency_us"] = pct(tim["feedback_latency_s"], 1e6)
        wall["command_latency_us"] = pct(tim["command_latency_s"], 1e6)
    ptim = collector.timing_columns("params")
    if ptim:
        wall["params_eval_us"] = pct(ptim["compute_s"], 1e6)
        wall["params_eval_cpu_us"] = pct(ptim["cpu_s"], 1e6)
    load = collector.load_columns()
    if load:
        timing["bus_load"] = {"mean": round(float(np.mean(load["load"])), 4), "max": round(float(np.max(load["load"])), 4)}
        timing["modelled_feedback_us"] = pct(load["feedback_done_s"][load["feedback_done_s"] > 0], 1e6)
    faults = list((servo_result or {}).get("faults", []))
    for ev in collector.events:
        if ev.get("type") == "emcy":
            faults.append({"process": "plant", "node": ev.get("node"), "code": f"0x{int(ev.get('code', 0)):04X}",
                           "source": ev.get("source"), "t_s": ev.get("t_s")})
    faults += [{"rejection": r} for r in (servo_result or {}).get("rejections", [])]
    # how the drives were left: a run that ends with a drive still enabled (torque on, brakes
    # open, nobody producing SYNC) did not stop cleanly, whatever else it achieved
    drives_at_end = {node: d.get("state") for node, d in sorted((plant_status or {}).get("drives", {}).items())}
    left_enabled = [int(n) for n, st in drives_at_end.items() if st in LIVE_STATES]
    if left_enabled:
        faults.append({"process": "plant", "drives_left_enabled": left_enabled})
    # a scenario must have run every task; a live run (no scenario tasks) whatever it was sent
    complete = all(not s.get("missing") for s in seg) and (len(seg) == len(scenario.tasks) if scenario.tasks else True)
    ok = bool(servo_result and servo_result.get("ok")) and not faults and complete and \
        all(not s["violations"] for s in seg)
    report = {
        "schema": SCHEMA, "scenario": scenario.name, "mode": mode, "servo_rate_hz": servo_rate_hz,
        "params_rate_hz": params_rate_hz, "coefficient_delay_cycles": delay if lockstep else None, "ok": ok,
        "segments": seg, "timing": timing, "faults": faults, "drives_at_end": drives_at_end,
        "counters": {"servo": counters, "plant": (plant_status or {}).get("counters", {}),
                     "params": params_result or {}},
        "wallclock": wall,
    }
    if not lockstep:
        report["counters"]["plant"] = dict(report["counters"]["plant"])
    else:
        # lockstep: the plant's physics time, SYNC count and frame counters are deterministic, but
        # a run's params/plant stop times are not: keep only what is a function of the scenario
        report["wallclock"]["params"] = report["counters"].pop("params")
        plant = report["counters"]["plant"]
        report["wallclock"]["plant_counters"] = plant
        report["counters"]["plant"] = {}
    return report
