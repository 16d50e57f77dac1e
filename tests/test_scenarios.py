"""Every example scenario in lockstep, and the controller's targets.

The scenario runs (``run_lockstep``) are lockstep runs in one process: the same compiled cores and
the same frames as the three processes, so the same report (tests/test_lockstep.py checks that,
example by example kind); what concerns the processes themselves - reproducibility across them,
frames from another member of the bus, overrides reaching every process - runs them. Each
scenario runs once per session (cached); several tests read the same report.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from bus import ids
from bus.factory import BusConfig, open_bus
from robots.package import load_package, package_dir
from tools.runner import RunRequest, run_scenario

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
CONTACT = EXAMPLES / "contact.toml"  # force tasks (active force control, sec. 4)
_CACHE: dict[tuple, dict] = {}
_OUT: dict[tuple, Path] = {}  # the run's directory (trace.npz), by the same key


def _key(path: Path, stack: dict) -> tuple:
    return str(path), json.dumps(stack, sort_keys=True)


@pytest.fixture(scope="session")
def run_lockstep(session_can_config, tmp_path_factory):
    def run(path: Path, **stack) -> dict:
        key = _key(path, stack)
        if key not in _CACHE:
            bus = {"interface": session_can_config.interface, "channel": session_can_config.channel}
            overrides = {"mode": "lockstep", **stack, "bus": {**bus, **stack.get("bus", {})}}
            out = tmp_path_factory.mktemp(path.stem)
            report, _ = run_scenario(RunRequest(path, None, overrides, out, echo=False, in_process=True))
            _CACHE[key], _OUT[key] = report, out
        return _CACHE[key]
    return run


def trace_of(path: Path, **stack) -> dict[str, np.ndarray]:
    """The trace of a run that ``run_lockstep`` made (same arguments)."""
    with np.load(_OUT[_key(path, stack)] / "trace.npz") as t:
        return dict(t)


def seg(report: dict, name: str) -> dict:
    return next(s for s in report["segments"] if s["name"] == name)


def assert_faulted(report: dict, reason_prefix: str) -> None:
    """Not ok, a fault whose reason starts with ``reason_prefix``, and every drive stopped."""
    assert not report["ok"]
    reasons = [f.get("reason", "") for f in report["faults"]]
    assert any(x.startswith(reason_prefix) for x in reasons), report["faults"]
    assert set(report["drives_at_end"].values()) <= {"SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON"}, report["drives_at_end"]


ROBOT_EXAMPLES = sorted(d for d in EXAMPLES.iterdir() if d.is_dir() and d.name != "campaigns")  # one per packaged arm


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.toml")) + [p for d in ROBOT_EXAMPLES for p in sorted(d.glob("*.toml"))],
                         ids=lambda p: p.stem if p.parent == EXAMPLES else f"{p.parent.name}/{p.stem}")
def test_example_scenario_is_ok_in_lockstep(run_lockstep, path):
    report = run_lockstep(path)
    assert report["schema"] == "opspace.report/1" and report["mode"] == "lockstep"
    assert report["ok"], json.dumps({k: report[k] for k in ("segments", "faults")}, indent=1)
    # stopped cleanly: every drive shut down (torque off, brakes on), none left enabled
    arm = "puma560" if path.parent == EXAMPLES else path.parent.name
    assert len(report["drives_at_end"]) == load_package(package_dir(arm)).nq
    assert set(report["drives_at_end"].values()) <= {"READY_TO_SWITCH_ON", "SWITCH_ON_DISABLED"}, report["drives_at_end"]
    for s in report["segments"]:
        assert s["cycles"] > 0 and not s["violations"]
        for key in ("pos_err_mm", "ori_err_deg"):
            assert math.isfinite(s[key]["rms"]) and math.isfinite(s[key]["max"])


def test_circle_targets(run_lockstep):
    c = seg(run_lockstep(EXAMPLES / "circle.toml"), "circle")
    assert c["pos_err_mm"]["rms"] <= 1.0 and c["pos_err_mm"]["max"] <= 3.0
    assert c["ori_err_deg"]["rms"] <= 0.5
    assert c["torque_saturated_cycles"] == 0


def test_pipelined_servo_tracks_as_the_same_cycle_one(run_lockstep):
    """The real-time default computes each torque from the observer's prediction to the SYNC
    (one period more latency); in lockstep (default: same-cycle) it must track the circle within
    the same targets, and no worse than 10 % of the same-cycle order."""
    same = seg(run_lockstep(EXAMPLES / "circle.toml"), "circle")
    report = run_lockstep(EXAMPLES / "circle.toml", servo={"pipelined": "on"})
    piped = seg(report, "circle")
    assert report["ok"] and piped["torque_saturated_cycles"] == 0
    assert piped["pos_err_mm"]["rms"] <= 1.1 * same["pos_err_mm"]["rms"]
    assert piped["pos_err_mm"]["max"] <= 1.1 * same["pos_err_mm"]["max"]
    assert piped["ori_err_deg"]["rms"] <= 1.1 * same["ori_err_deg"]["rms"] + 1e-3


def test_goto_final_error(run_lockstep):
    g = seg(run_lockstep(EXAMPLES / "goto.toml"), "goto")
    assert g["final_pos_err_mm"] < 0.5


def test_joint_goto_after_a_cartesian_goto_starts_where_the_arm_is(run_lockstep):
    """The joint reference of a joint_goto starts from the arm's configuration (the plan followed
    the Cartesian segments before it; the servo rebases on the measured q when it starts). It
    used to start from the scenario's initial q: a step in q after any Cartesian motion (hold,
    goto 0.11 m, joint_goto home: 104 saturated cycles, 92 mm error). Its recorded pose is the
    pose of the joint reference."""
    home = seg(run_lockstep(EXAMPLES / "goto.toml"), "home")
    assert home["kind"] == "joint_goto" and home["torque_saturated_cycles"] == 0
    assert home["pos_err_mm"]["max"] < 0.5 and home["final_pos_err_mm"] < 0.5


LATEST_Q = {"params": {"lookahead_s": 0.0}}  # the paper's parameter level: evaluated at the latest q
EVERY_CYCLE_RATE = {"params_rate_hz": 1000.0, "coefficient_delay_cycles": 1}  # a separate processor, every cycle
EVERY_CYCLE = {**EVERY_CYCLE_RATE, **LATEST_Q}
SECOND_ORDER = {"servo": {"estimator": "second_order"}}


@pytest.mark.xfail(strict=True, reason=(
    "not reproduced here: with the paper's first-order estimator and coefficients 8-17 cycles old, the circle's "
    "RMS is ~1.7x that with coefficients every cycle (which sits near the encoder-quantization floor, ~0.05 mm); "
    "the stale Jacobian in the velocity estimate dominates. It holds with the coefficients evaluated ahead "
    "(the default; test_rate_criterion_holds_with_coefficients_evaluated_ahead). See docs/controller.md."))
def test_rate_criterion_at_the_latest_q(run_lockstep):
    """This project's criterion for sec. 3's two-level architecture (the paper gives no figure):
    coefficients at 100 Hz (+ the estimator) cost at most 1.2x the RMS error of coefficients
    evaluated every servo cycle - both evaluated at the latest q, as in the paper."""
    slow = seg(run_lockstep(EXAMPLES / "circle.toml", **LATEST_Q), "circle")
    every = seg(run_lockstep(EXAMPLES / "circle.toml", **EVERY_CYCLE), "circle")
    ratio = slow["pos_err_mm"]["rms"] / every["pos_err_mm"]["rms"]
    print(f"circle RMS: 100 Hz coefficients {slow['pos_err_mm']['rms']} mm, every cycle {every['pos_err_mm']['rms']} mm, "
          f"ratio {ratio:.3f}")
    assert ratio <= 1.2


def test_coefficient_rate_and_estimator_order(run_lockstep):
    """What holds instead: fresh coefficients beat 100 Hz ones, and the second-order estimator
    (dJ/dq, dg/dq from the parameter level) recovers most of the difference."""
    first = seg(run_lockstep(EXAMPLES / "circle.toml", **LATEST_Q), "circle")["pos_err_mm"]["rms"]
    second = seg(run_lockstep(EXAMPLES / "circle.toml", **SECOND_ORDER, **LATEST_Q), "circle")["pos_err_mm"]["rms"]
    every = seg(run_lockstep(EXAMPLES / "circle.toml", **EVERY_CYCLE), "circle")["pos_err_mm"]["rms"]
    print(f"circle RMS: every cycle {every} mm, 100 Hz first-order estimator {first} mm ({first / every:.2f}x), "
          f"100 Hz second-order {second} mm ({second / every:.2f}x)")
    assert every < second < first


def test_coefficient_rate_alone_and_latency_alone(run_lockstep):
    """The claim's two factors apart (the default couples them: 100 Hz and 8 cycles late). The
    rate alone, coefficients at 100 Hz used as soon as evaluated, costs at most 1.2x with the
    second-order estimator; the latency is the larger factor."""
    every = seg(run_lockstep(EXAMPLES / "circle.toml", **EVERY_CYCLE), "circle")["pos_err_mm"]["rms"]
    fresh = {"params_rate_hz": 100.0, "coefficient_delay_cycles": 1, **LATEST_Q}
    rate_only_1 = seg(run_lockstep(EXAMPLES / "circle.toml", **fresh), "circle")["pos_err_mm"]["rms"]
    rate_only_2 = seg(run_lockstep(EXAMPLES / "circle.toml", **fresh, **SECOND_ORDER), "circle")["pos_err_mm"]["rms"]
    late_only = seg(run_lockstep(EXAMPLES / "circle.toml", params_rate_hz=1000.0, coefficient_delay_cycles=8, **LATEST_Q),
                    "circle")["pos_err_mm"]["rms"]
    print(f"circle RMS vs every cycle ({every} mm): rate alone {rate_only_1 / every:.2f}x (first order), "
          f"{rate_only_2 / every:.2f}x (second order); latency alone {late_only / every:.2f}x")
    assert rate_only_2 / every <= 1.2
    assert late_only > rate_only_1 > every


def lookahead(params_rate_hz: float, delay_cycles: int, servo_rate_hz: float = 1000.0) -> dict:
    """Coefficients evaluated ahead of their sample by the latency and half an update period,
    the middle of the window in which the servo uses them (params.lookahead_s)."""
    every = round(servo_rate_hz / params_rate_hz)
    return {"params": {"lookahead_s": (delay_cycles + every / 2) / servo_rate_hz}}


def test_rate_criterion_holds_with_coefficients_evaluated_ahead(run_lockstep):
    """With the parameter level evaluating at q + qd * (latency + half an update period), both
    sides by the same rule, the paper's first-order estimator with 100 Hz coefficients 8-17
    cycles old tracks the circle within 1.2x of coefficients evaluated every cycle - and better
    than at the latest q. The default lookahead (12 ms) is within 1.2x too."""
    plain = seg(run_lockstep(EXAMPLES / "circle.toml", **LATEST_Q), "circle")["pos_err_mm"]["rms"]
    slow = seg(run_lockstep(EXAMPLES / "circle.toml", **lookahead(100.0, 8)), "circle")
    default = seg(run_lockstep(EXAMPLES / "circle.toml"), "circle")["pos_err_mm"]["rms"]
    every = seg(run_lockstep(EXAMPLES / "circle.toml", **EVERY_CYCLE_RATE, **lookahead(1000.0, 1)), "circle")
    ratio = slow["pos_err_mm"]["rms"] / every["pos_err_mm"]["rms"]
    print(f"circle RMS, evaluated ahead: 100 Hz {slow['pos_err_mm']['rms']} mm, every cycle {every['pos_err_mm']['rms']} mm, "
          f"ratio {ratio:.3f}; 100 Hz at the latest q {plain} mm, default lookahead {default} mm")
    assert ratio <= 1.2
    assert default / every["pos_err_mm"]["rms"] <= 1.2
    assert slow["pos_err_mm"]["rms"] < 0.8 * plain
    assert slow["ori_err_deg"]["rms"] <= every["ori_err_deg"]["rms"] * 1.2 + 1e-3


def test_redundant_self_motion_decays_only_with_null_space_damping(run_lockstep):
    r = run_lockstep(EXAMPLES / "redundancy.toml")
    damped, undamped = seg(r, "damped")["self_motion"], seg(r, "undamped")["self_motion"]
    assert damped["final_rad_s"] < 0.1 * damped["peak_rad_s"]  # eq. 34: D(q) negative definite
    assert undamped["peak_rad_s"] > 0.1
    assert undamped["final_rad_s"] > 0.9 * undamped["peak_rad_s"]  # eq. 28-30: persists
    for name in ("damped", "undamped"):
        assert seg(r, name)["pos_err_mm"]["max"] < 1.0  # the end effector does not notice


def test_line_through_wrist_singularity(run_lockstep):
    r = run_lockstep(EXAMPLES / "singular_line.toml")
    line = seg(r, "line_opspace")
    assert line["singular_cycles"] > 0  # it really went through the singular region
    assert line["nonsingular_pos_err_mm"]["max"] <= 2.0
    assert line["torque_saturated_cycles"] == 0
    assert max(line["max_abs_torque_Nm"]) <= 97.0 and all(math.isfinite(t) for t in line["max_abs_torque_Nm"])
    pd = seg(r, "line_joint_pd")
    assert math.isfinite(pd["line_dev_mm"]["max"]) and math.isfinite(line["line_dev_mm"]["max"])
    print(f"line deviation: operational space {line['line_dev_mm']}, joint PD + gravity {pd['line_dev_mm']}")


def test_unhandled_lambda_saturates_at_the_singularity(run_lockstep):
    """The comparison of sec. 6: with the plain inverse the same line drives the wrist into its
    torque limits; with the singular split it does not."""
    handled = seg(run_lockstep(EXAMPLES / "singular_line.toml"), "line_opspace")
    raw = seg(run_lockstep(EXAMPLES / "singular_line.toml", params={"singularity": {"enabled": False}}), "line_opspace")
    print(f"saturated cycles: handled {handled['torque_saturated_cycles']}, unhandled {raw['torque_saturated_cycles']}; "
          f"wrist torque max handled {max(handled['max_abs_torque_Nm'][3:])}, unhandled {max(raw['max_abs_torque_Nm'][3:])}")
    assert raw["torque_saturated_cycles"] > 10 and handled["torque_saturated_cycles"] == 0
    assert max(raw["max_abs_torque_Nm"][3:]) > 2 * max(handled["max_abs_torque_Nm"][3:])


def test_lockstep_reports_are_reproducible(session_can_config, tmp_path):
    """The report and the per-cycle trace, every column bit for bit (the F/T sensor's wrench too:
    lockstep waits for each SYNC's sample, so which cycle records it never depends on the host).
    The contact scenario: its force tasks close a loop through that sensor."""
    bus = {"interface": session_can_config.interface, "channel": session_can_config.channel}
    reports, traces = [], []
    for i in range(2):
        report, _ = run_scenario(RunRequest(CONTACT, None, {"mode": "lockstep", "bus": bus},
                                            tmp_path / f"r{i}", echo=False))
        report.pop("wallclock")
        reports.append(report)
        traces.append(dict(np.load(tmp_path / f"r{i}" / "trace.npz")))
    differing = _differences(reports[0], reports[1])
    assert not differing, differing[:10]
    assert traces[0].keys() == traces[1].keys() and "wrench_S" in traces[0]
    assert np.isfinite(traces[0]["wrench_S"][-100:]).all()  # the sensor's samples, recorded
    differing = [k for k in traces[0] if not np.array_equal(traces[0][k], traces[1][k], equal_nan=True)]
    assert not differing, differing


def test_lockstep_with_a_late_drive_is_reproducible(session_can_config, tmp_path):
    """Drive 6's TPDO1s held back 5 ms (1.25 periods at 250 Hz) from 1 s on: each arrives after
    its SYNC's answer has closed and is taken, late, by the next cycle - the same in every run.
    The previous SYNC's F/T sample, read late, used to close the new SYNC's answer before any of
    its frames was read; which cycle then took the drives' frames depended on the host (one run
    0.53 mm, the next a fault on joint 4's velocity estimate, other drives' frames taken late)."""
    bus = {"interface": session_can_config.interface, "channel": session_can_config.channel}
    faults = [{"kind": "delay", "frame": "TPDO1", "node": 6, "at_s": 1.0, "latency_s": 0.005}]
    reports = []
    for i in range(2):
        report, _ = run_scenario(RunRequest(EXAMPLES / "goto.toml", None,
                                            {"mode": "lockstep", "bus": bus, "servo_rate_hz": 250.0,
                                             "plant": {"faults": faults}}, tmp_path / f"r{i}", echo=False))
        report.pop("wallclock")
        reports.append(report)
    differing = _differences(reports[0], reports[1])
    assert not differing, differing[:10]
    r = reports[0]
    assert r["ok"], (r["faults"], r["segments"])
    c = r["counters"]["servo"]
    # one late frame a cycle (drive 6's) once the delay runs, no other drive's
    assert 0.6 * c["cycles"] < c["late_feedback_frames"] <= c["feedback_incomplete"] + 1, c


def _differences(a, b, path: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _differences(a.get(k), b.get(k), f"{path}/{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def test_following_error_faults_cleanly(run_lockstep):
    """A plausibility bound crossed while running: the servo faults in that very cycle (quick
    stop, then disable) instead of computing on; the run reports it and no drive is left enabled."""
    r = run_lockstep(EXAMPLES / "goto.toml", servo={"max_following_error_m": 1e-6})
    assert_faulted(r, "following error")


def test_active_force_control_presses_slides_and_lets_go(run_lockstep):
    """examples/contact.toml against the emulator's true contact force (not the sensor's reading).
    The tool meets the table at the approach speed (contact after gap / speed), without an impact
    beyond the force asked, keeps the contact throughout, and after letting go lifts from where
    the table left it. The slide's lag is what the decoupled end effector yields to the table's
    friction: Lambda^-1 F / kp along x, from pinocchio at the slide's configuration."""
    from controller.params.quantities import ModelQuantities
    from controller.servo.law import Gains
    from controller.servo.tasks import load_scenario
    from robots.description import load_robot

    r = run_lockstep(CONTACT)
    sc = load_scenario(CONTACT)
    table = sc.stack["plant"]["contacts"][0]
    press, slide, unload, lift = (seg(r, n) for n in ("press", "slide", "unload", "lift"))
    robot = load_robot()
    q0 = np.array(sc.initial_q)
    mq = ModelQuantities(robot)
    z_start = mq.kinematics(q0)[0][2]
    gap = z_start - 0.01 - table["point_m"][2]  # after the 10 mm goto down
    assert press["force"]["contact_s"] == pytest.approx(gap / 0.02, rel=0.1)
    for s in (press, slide, unload):
        assert s["force"]["contacts_lost"] == 0 and s["force"]["regulated_cycles"] > 100
        assert s["force"]["peak_normal_force_N"] <= 1.1 * 20.0
        print(s["name"], s["force"], s["pos_err_mm"])
    c = mq.evaluate(q0)  # the slide's configuration, to within 0.1 m of travel
    mobility_xx = np.linalg.inv(c.Lambda6)[0, 0]
    predicted_mm = 1e3 * mobility_xx * table["friction"] * 20.0 / Gains().kp_pos
    print(f"slide lag: {slide['pos_err_mm']} mm, predicted {predicted_mm:.2f} mm")
    assert 0.7 * predicted_mm <= slide["pos_err_mm"]["max"] <= 1.1 * predicted_mm
    assert lift["final_pos_err_mm"] < 0.5
    assert r["counters"]["servo"]["contacts_made"] == 1 and r["counters"]["servo"]["ft_stale_cycles"] == 0


def test_an_aligning_press_turns_a_tilted_face_flush(run_lockstep):
    """examples/align.toml: a 30 mm tool face meets the table tilted by 4 deg. Held at the tilt,
    the face stands on its edge: the moment it pushes into the table is the static one of the
    emulator's four-point face (checked against that computation, independent of the run).
    Aligning (moments across the force controlled to zero), the moment goes and the true tilt
    with it; the unload and the lift keep the orientation the face found."""
    import pinocchio as pin

    from controller.servo.tasks import load_scenario
    from robots.description import TOOL_FRAME, load_robot

    path = EXAMPLES / "align.toml"
    r = run_lockstep(path)
    sc = load_scenario(path)
    held, aligned, unload, lift = (seg(r, n) for n in ("press_held", "press_aligned", "unload", "lift"))
    k, radius = sc.stack["plant"]["contacts"][0]["stiffness_N_m"], sc.stack["plant"]["tool_face_radius_m"]
    # statics of the tilted face pressing 20 N: the high point off the table, the low one deeper
    # by r sin(tilt) than the two on the axis; f = k/4 (3 d + r sin) = 20 N, moment r cos f_low
    tilt = math.radians(4.0)
    d = (4 * 20.0 / k - radius * math.sin(tilt)) / 3
    predicted = radius * math.cos(tilt) * k / 4 * (d + radius * math.sin(tilt))
    print(f"held moment {held['force']['final_moment_Nm']} N m, static prediction {predicted:.4f}")
    assert held["force"]["final_moment_Nm"] == pytest.approx(predicted, rel=0.05)
    assert aligned["force"]["final_moment_Nm"] < 0.05 * held["force"]["final_moment_Nm"]
    assert unload["force"]["moment_Nm"]["max"] < 0.05
    for s in (held, aligned, unload):
        assert s["force"]["contacts_lost"] == 0 and s["force"]["force_err_N"]["rms"] < 1.0

    robot = load_robot()
    data = robot.model.createData()
    frame = robot.frame_id(TOOL_FRAME)
    t = trace_of(path)

    def tilt_deg(segment_name: str) -> float:  # the true tool axis against the table's normal, at its end
        index = [s["name"] for s in r["segments"]].index(segment_name)  # no live tasks: the scenario's order
        i = int(np.flatnonzero(t["segment"] == index)[-1])
        pin.framesForwardKinematics(robot.model, data, t["q_true_rad"][i])
        return math.degrees(math.acos(min(1.0, -data.oMf[frame].rotation[2, 2])))

    assert tilt_deg("press_held") == pytest.approx(4.0, abs=0.2)
    assert tilt_deg("press_aligned") < 0.1
    assert tilt_deg("lift") < 0.2  # the aligned orientation kept: no turn back to the planned tilt
    assert lift["ori_err_deg"]["max"] < 0.5 and lift["final_pos_err_mm"] < 0.5


def test_an_alignment_beyond_its_bound_faults(run_lockstep):
    """The 4 deg alignment of examples/align.toml against a 2 deg servo.max_align_angle_deg: the
    servo faults naming the task (a surface not as the task said, or a point contact that holds
    nothing about the rotations the task set free) and stops the drives."""
    r = run_lockstep(EXAMPLES / "align.toml", servo={"max_align_angle_deg": 2.0})
    assert_faulted(r, "force task press_aligned: aligning turned the tool 2.0 deg")


def test_a_complying_press_inserts_a_peg_off_its_hole(run_lockstep):
    """examples/insert.toml: the peg touches the chamfer 1.5 mm off the hole's axis; complying
    (free across the force), the chamfer guides it over the bore, it drops (the one lost contact),
    the guarded approach takes it down the bore, and the force is regulated on the bottom (true
    position from the emulator: at the bottom's depth plus 10 N of penetration, within the
    clearance of the axis; no impact). The lift out follows the axis the peg found."""
    from controller.servo.tasks import load_scenario

    path = EXAMPLES / "insert.toml"
    r = run_lockstep(path)
    table = load_scenario(path).stack["plant"]["contacts"][0]
    insert, unload, out = (seg(r, n) for n in ("insert", "unload", "out"))
    f = insert["force"]
    assert f["comply"] and f["contacts_lost"] == 1 and r["counters"]["servo"]["contacts_made"] == 2
    assert f["peak_normal_force_N"] <= 1.1 * 10.0 and f["force_err_N"]["rms"] < 0.5
    assert f["regulated_cycles"] > 500 and f["across_force_N"]["rms"] < 1.5  # the bottom's friction, 0.1 x 10 N
    t = trace_of(path)
    names = [s["name"] for s in r["segments"]]
    hole = np.array(table["point_m"])
    bottom = table["hole_chamfer_m"] + table["hole_depth_m"]

    def tip_at_end(name: str) -> np.ndarray:
        return t["p_true_m"][np.flatnonzero(t["segment"] == names.index(name))[-1]] - hole

    tip = tip_at_end("insert")
    print(f"inserted: tip {np.round(1e3 * tip, 3)} mm from the hole's centre")
    assert tip[2] == pytest.approx(-(bottom + 10.0 / table["stiffness_N_m"]), abs=2e-4)
    assert np.linalg.norm(tip[:2]) <= table["hole_radius_m"] + 5e-5
    lifted = tip_at_end("out")
    assert lifted[2] > 0.01 and np.linalg.norm(lifted[:2]) <= table["hole_radius_m"] + 5e-5  # out along the axis
    assert out["final_pos_err_mm"] < 0.5 and unload["force"]["contacts_lost"] == 0


def test_a_compliance_beyond_its_bound_faults(run_lockstep):
    """The insertion's 1.3 mm of guided motion against a 1 mm servo.max_comply_m: FAULT, naming
    the task, drives stopped."""
    r = run_lockstep(EXAMPLES / "insert.toml", servo={"max_comply_m": 0.001})
    assert_faulted(r, "force task insert: complying moved the tool 1.0 mm")


def test_a_silent_force_sensor_faults_a_force_task(run_lockstep):
    """The wrist sensor's frames lost while pressing: the last sample is held and counted, then
    past servo.ft_silence_fault_s the servo faults (no force from a stale measurement) and stops
    the drives."""
    faults = [{"kind": "drop", "frame": "FT", "at_s": 3.0, "probability": 1.0}]
    r = run_lockstep(CONTACT, plant={"faults": faults})
    assert_faulted(r, "force task: no F/T sample for 21 cycles")
    assert r["counters"]["servo"]["ft_stale_cycles"] == 21


def test_a_press_that_finds_no_surface_faults(run_lockstep):
    """The table left out of the emulator: the press's guarded approach finds nothing, and the
    servo faults when the press ends rather than slide along a surface it has not found (an
    approach longer than approach_limit_m faults too: tests/test_force_control.py)."""
    r = run_lockstep(CONTACT, plant={"contacts": []})
    assert_faulted(r, "force task press ended without contact")
    press = seg(r, "press")
    assert press["force"]["contact_s"] is None and press["force"]["peak_normal_force_N"] == 0.0


def test_a_drive_fault_is_named_by_its_emcy_and_stops_every_drive(run_lockstep):
    """Drive 3 faults in the emulator (an injected excess-torque fault): its EMCY, encoded with
    bus/cia402.py's codes by one role and decoded by the other, ends the run with the code, its
    meaning and what tripped, and the other five drives are brought down too."""
    faults = [{"kind": "drive_fault", "node": 3, "at_s": 2.0, "code": 0x8311}]
    r = run_lockstep(EXAMPLES / "goto.toml", plant={"faults": faults})
    assert not r["ok"]
    assert r["faults"][0]["reason"] == "EMCY from drive 3: 0x8311 excess torque (source: injected), register 0x01"
    # drive 3 stays in FAULT (torque off, brake on: only a master's reset leaves it), the rest off
    assert r["drives_at_end"] == {"1": "SWITCH_ON_DISABLED", "2": "SWITCH_ON_DISABLED", "3": "FAULT",
                                  "4": "SWITCH_ON_DISABLED", "5": "SWITCH_ON_DISABLED", "6": "SWITCH_ON_DISABLED"}


def goto_with_a_third_node(can_config: BusConfig, out: Path, can_id: int, data: bytes) -> dict:
    """The lockstep goto with a third node on its bus, which sends one frame once the servo says
    its drives are enabled; the run's report."""
    bus = {"interface": can_config.interface, "channel": can_config.channel}

    def send_once_enabled() -> None:
        log = out / "servo.log"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (log.exists() and "servo: enabled" in log.read_text()):
            time.sleep(0.02)
        with open_bus(BusConfig(**bus)) as third:
            third.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    t = threading.Thread(target=send_once_enabled, daemon=True)
    t.start()
    report, _ = run_scenario(RunRequest(EXAMPLES / "goto.toml", None, {"mode": "lockstep", "bus": bus}, out, echo=False))
    t.join(5)
    return report


def test_an_emcy_from_the_sensor_is_counted_and_named_and_the_servo_runs_on(session_can_config, tmp_path):
    """A third party on the bus sends the F/T sensor a malformed command once the drives are
    enabled: the emulated sensor answers with its EMCY (0x8210, PDO length), and the servo - for
    which a sensor's EMCY is no fault of the drives - counts it, names it in an event and runs the
    goto to its end within its bounds; the report lists the EMCY among the run's faults, as it
    does every EMCY on the bus, so the run is not ok."""
    out = tmp_path / "out"
    report = goto_with_a_third_node(session_can_config, out, ids.RPDO1_BASE + ids.FT_NODE, b"\x02\x00\x00")
    assert [f["code"] for f in report["faults"]] == ["0x8210"] and report["faults"][0]["node"] == 7
    assert not report["ok"]
    assert all(not s["violations"] and not s.get("missing") for s in report["segments"]), report["segments"]
    assert set(report["drives_at_end"].values()) == {"READY_TO_SWITCH_ON"}  # stopped cleanly, not faulted
    assert report["counters"]["servo"]["other_node_emcy"] == 1
    assert 'servo: other_node_emcy {"node": 7, "what": "0x8210 PDO length (source: pdo_length), register 0x11"}' in \
        (out / "servo.log").read_text()


def test_a_drive_whose_feedback_stops_faults_after_the_loss_time(run_lockstep):
    """Drive 4's TPDO1s lost from 2 s on (its heartbeats still come): the observer predicts and
    counts for servo.feedback_loss_fault_s (40 ms: 40 cycles at 1 kHz), then the servo faults,
    naming the drive, and stops every drive."""
    faults = [{"kind": "drop", "frame": "TPDO1", "node": 4, "at_s": 2.0}]
    r = run_lockstep(EXAMPLES / "goto.toml", plant={"faults": faults})
    assert_faulted(r, "feedback lost from drive 4 for 40 cycles")
    assert r["counters"]["servo"]["stale_feedback_torque"] >= 39


def test_without_a_sensor_a_lost_frame_is_lost_not_a_stall(run_lockstep):
    """The same loss with no F/T sensor, whose sample would close each SYNC's answer: the
    emulator's answer note says drive 4 sent nothing, so lockstep counts the loss as real time
    does and faults after the same 40 cycles, naming the drive (it waited
    servo.lockstep_stall_timeout_s for the frame and faulted on a stall), and every drive is
    stopped. The stall rule is left for an emulator that goes silent (here never)."""
    faults = [{"kind": "drop", "frame": "TPDO1", "node": 4, "at_s": 2.0}]
    r = run_lockstep(EXAMPLES / "goto.toml", plant={"faults": faults, "ft_sensor": {"enabled": False}},
                     servo={"lockstep_stall_timeout_s": 1.0})
    assert_faulted(r, "feedback lost from drive 4 for 40 cycles")
    assert r["faults"][0]["cycle"] == 2000 + 39, r["faults"]
    assert r["counters"]["servo"]["cycles"] > 2000 + 100  # the fault's cycles ran after it


def test_random_frame_loss_of_every_kind_is_bridged_in_lockstep(run_lockstep):
    """1 % of every frame lost from 50 ms on (SYNCs, RPDOs, TPDOs, the sensor's, heartbeats):
    each is counted, the observer predicts across it as in real time, and the circle holds its
    bounds; it ended the run at cycle 49 ("lockstep: feedback did not arrive within the stall
    timeout"). The truth is told by the SYNCs on the wire: a SYNC the drives did not take does
    not shift the ground truth against the servo's cycles (it read 4.6 mm RMS off a 0.05 mm circle)."""
    faults = [{"kind": "drop", "frame": "any", "probability": 0.01, "at_s": 0.05}]
    r = run_lockstep(EXAMPLES / "circle.toml", plant={"faults": faults})
    assert r["ok"], r["faults"]
    assert not r["faults"] and r["counters"]["servo"]["feedback_incomplete"] > 200
    assert seg(r, "circle")["pos_err_mm"]["rms"] < 0.1


def test_an_encoder_jump_that_persists_is_named_in_the_cycle_of_its_third_sample(run_lockstep):
    """Drive 4 reports 1000 increments too many (0.083 rad) from 2 s on: its first two samples
    are discarded as implausible (counted, the observer predicts across them), the third in a row
    is the fault, in its own cycle, naming the joint, and every drive is stopped. (A single such
    sample faulted the arm; before that rule, a cycle later on "joint 4 velocity estimate 16
    rad/s", which sent a user looking at the law.)"""
    faults = [{"kind": "encoder_glitch", "node": 4, "at_s": 2.0, "duration_s": 0.2, "offset_inc": 1000}]
    r = run_lockstep(EXAMPLES / "goto.toml", plant={"faults": faults})
    assert_faulted(r, "joint 4: its sample is +0.082")  # 1000 increments, less the joint's own motion
    assert r["faults"][0]["cycle"] == 2002 and r["faults"][0]["reason"].endswith(
        "from the prediction after 3.0 ms, beyond the 0.0620 rad that 10 rad/s allows (an encoder jump?) "
        "- 3 such samples in a row"), r["faults"][0]
    assert r["counters"]["servo"]["rejected_samples"] == 2


def test_a_single_implausible_sample_is_discarded_and_counted_not_a_fault(run_lockstep):
    """The same jump for one sample only (2 ms at 1 kHz: two samples, fewer than three in a row):
    discarded and counted, the arm tracks on; with servo.glitch_fault_samples = 1 the first
    faults, as before the rule."""
    faults = [{"kind": "encoder_glitch", "node": 4, "at_s": 2.0, "duration_s": 0.0015, "offset_inc": 1000}]
    r = run_lockstep(EXAMPLES / "goto.toml", plant={"faults": faults})
    assert r["ok"] and not r["faults"], r["faults"]
    assert r["counters"]["servo"]["rejected_samples"] == 2
    strict = run_lockstep(EXAMPLES / "goto.toml", plant={"faults": faults}, servo={"glitch_fault_samples": 1})
    assert_faulted(strict, "joint 4: its sample is +0.082")
    assert strict["faults"][0]["cycle"] == 2000


def test_random_corrupted_drive_frames_are_discarded_not_the_end_of_the_run(run_lockstep):
    """2 % of the drives' TPDO1s with a random bit flipped (a frame that passed the CRC with
    wrong data): the implausible ones are discarded and counted, the rest are within what real
    motion does and pass, as they would on any master (it faulted at cycle 16 on one sample).
    Those that pass still kick the velocity estimate (the torque saturates for a few cycles):
    the goto ends 0.54 mm off against 0.07 mm without, over its 0.5 mm bound."""
    faults = [{"kind": "corrupt", "frame": "TPDO1", "probability": 0.02, "at_s": 0.05}]
    r = run_lockstep(EXAMPLES / "goto.toml", plant={"faults": faults})
    assert not r["faults"] and all(not s.get("missing") for s in r["segments"]), r["faults"]
    assert r["counters"]["servo"]["rejected_samples"] > 20
    assert all(s["pos_err_mm"]["rms"] < 0.5 for s in r["segments"]), r["segments"]


def test_random_corrupted_sensor_frames_are_discarded_and_a_sensor_corrupted_for_good_faults(run_lockstep):
    """5 % of the F/T sensor's frames with a bit flipped while pressing and sliding: the samples
    flagged saturated or faulty, or beyond the sensor's range, are discarded and counted (the
    last one held), so the force task runs to its end (one such sample faulted it); every frame
    corrupted from 3 s on: flagged samples three in a row are the fault they always were."""
    faults = [{"kind": "corrupt", "frame": "FT", "probability": 0.05, "at_s": 0.05}]
    r = run_lockstep(EXAMPLES / "contact.toml", plant={"faults": faults})
    assert not r["faults"] and all(not s.get("missing") for s in r["segments"]), r["faults"]
    assert r["counters"]["servo"]["rejected_wrenches"] > 20
    always = [{"kind": "corrupt", "frame": "FT", "probability": 1.0, "at_s": 3.0}]
    r = run_lockstep(EXAMPLES / "contact.toml", plant={"faults": always})
    assert_faulted(r, "force task: the F/T sensor reports status 0x")
    assert r["counters"]["servo"]["rejected_wrenches"] >= 2


def test_an_emulator_gone_bus_off_in_lockstep_is_a_declared_fault_and_its_drives_trip(run_lockstep):
    """The emulator's CAN controller bus-off for 0.1 s from 2 s (it sends and hears nothing):
    the servo faults on the silence (its answer notes say nothing was sent: feedback lost, after
    40 cycles, as in real time), the drives trip
    on their SYNC watchdog (EMCY 0x8100) while bus-off and say so once back (0x8140), and none is
    left enabled. In lockstep the emulator's time followed only the SYNCs it took: bus-off, it
    took none, the window never ended, and the run closed with all six drives enabled."""
    faults = [{"kind": "bus_off", "at_s": 2.0, "duration_s": 0.1}]
    r = run_lockstep(EXAMPLES / "goto.toml", plant={"faults": faults}, servo={"lockstep_stall_timeout_s": 1.0})
    assert not r["ok"] and r["faults"][0]["reason"] == "feedback lost from drive 1 for 40 cycles", r["faults"]
    emcys = {(f["node"], f["code"]) for f in r["faults"] if f.get("process") == "plant" and "code" in f}
    assert emcys >= {(n, code) for n in range(1, 7) for code in ("0x8100", "0x8140")}, r["faults"]
    assert set(r["drives_at_end"].values()) == {"FAULT"}  # torque off, brakes on


def test_a_drive_whose_heartbeat_stops_faults_naming_it(run_lockstep):
    """The servo consumes the drives' heartbeats: drive 2's lost from 1 s on (its PDOs still
    flow) is a fault after three of its producer periods (0x1017 = 100 ms, read at start)."""
    faults = [{"kind": "drop", "frame": "HEARTBEAT", "node": 2, "at_s": 1.0}]
    r = run_lockstep(EXAMPLES / "goto.toml", plant={"faults": faults})
    assert not r["ok"]
    reason = r["faults"][0]["reason"]
    assert reason.startswith("drive 2: no heartbeat for 3") and reason.endswith(" ms (its producer time 100 ms)"), reason
    assert 300 < int(reason.split("for ")[1].split(" ms")[0]) <= 310, reason  # judged every 10 ms
    assert set(r["drives_at_end"].values()) <= {"SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON"}


def test_a_heartbeat_that_says_a_drive_left_operational_faults(session_can_config, tmp_path):
    """A heartbeat of drive 3 reporting NMT stopped once the drives run (a drive reset or stopped
    by another party, here sent by a third node on the bus): the servo faults, naming it."""
    report = goto_with_a_third_node(session_can_config, tmp_path / "out", ids.HEARTBEAT_BASE + 3,
                                    bytes([ids.NmtState.STOPPED]))
    assert not report["ok"]
    assert report["faults"][0]["reason"] == "drive 3: its heartbeat reports NMT STOPPED", report["faults"]


def test_overrides_win_over_the_scenarios_stack_table_in_every_process(session_can_config, tmp_path):
    """defaults <- --config <- the scenario's [stack] <- overrides, in the processes too: the
    runner hands them the resolved configuration and the servo only the scenario's tasks (it was
    given the scenario itself, re-applied its [stack] over the overrides, and `opspace run S
    --servo-rate 1000` ran at S's 500 Hz while the report said 1000)."""
    scenario = tmp_path / "rate.toml"
    scenario.write_text('name = "rate"\ninitial_q = "qn"\n[stack]\nservo_rate_hz = 500.0\n'
                        '[[task]]\nkind = "hold"\nname = "hold"\nduration_s = 0.3\n')
    bus = {"interface": session_can_config.interface, "channel": session_can_config.channel}
    report, _ = run_scenario(RunRequest(scenario, None, {"mode": "lockstep", "servo_rate_hz": 1000.0, "bus": bus},
                                        tmp_path / "out", echo=False))
    assert report["ok"] and report["servo_rate_hz"] == 1000.0
    assert abs(seg(report, "hold")["cycles"] - 300) <= 1  # 0.3 s at 1 kHz (150 at the scenario's 500 Hz)
    assert "lockstep, 1000 Hz" in (tmp_path / "out" / "servo.log").read_text()
