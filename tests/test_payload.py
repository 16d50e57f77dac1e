"""Payload identification from the wrist F/T sensor: the compiled least squares
(core/src/servo_law.cpp, PayloadEstimator) against numpy's on the same regression, the payload's
wrench against the emulator's sensor model, the parameter level's model with an identified
payload against ``robots.with_payload``, and the lockstep target: 2 kg unknown at the tool found
within 5 % and 1 cm, then the circle within its 1 mm bound (examples/payload.toml)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import opspace_core as core
from controller.params.quantities import ModelQuantities
from controller.servo.law import exp_so3
from robots.description import load_robot, with_payload
from tests.test_scenarios import run_lockstep, seg  # noqa: F401 (the session's lockstep runs, cached)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
G_W = np.array([0.0, 0.0, -9.81])


def regression_oracle(wrenches: list[np.ndarray], rotations: list[np.ndarray]) -> np.ndarray:
    """x = (m, m c_S, offsets) by numpy's least squares of the stacked rows (the docstring of
    PayloadEstimator in core/include/opspace/servo_law.hpp)."""
    rows, rhs = [], []
    for w, R in zip(wrenches, rotations):
        g = R.T @ G_W
        H = np.zeros((6, 10))
        H[:3, 0] = g
        H[3:, 1:4] = -np.array([[0, -g[2], g[1]], [g[2], 0, -g[0]], [-g[1], g[0], 0]])
        H[:, 4:] = np.eye(6)
        rows.append(H)
        rhs.append(w)
    return np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]


def sensor_wrench_oracle(mass: float, com_S: np.ndarray, R_WS: np.ndarray) -> np.ndarray:
    """The emulator's (core/src/plant.cpp sensor_wrench): the weight at the centre of mass, in the
    sensor's axes, about its origin."""
    weight = mass * G_W
    return np.concatenate([R_WS.T @ weight, R_WS.T @ np.cross(R_WS @ com_S, weight)])


def test_the_payload_wrench_is_the_emulators_sensor_model():
    rng = np.random.default_rng(3)
    for _ in range(20):
        R = exp_so3(rng.normal(size=3))
        m, c = rng.uniform(0.1, 5), rng.normal(scale=0.1, size=3)
        assert np.allclose(core.payload_wrench_S(m, c, R, G_W), sensor_wrench_oracle(m, c, R), atol=1e-12)


def test_the_compiled_least_squares_is_numpys_and_finds_the_payload():
    rng = np.random.default_rng(4)
    m, c, offset = 2.0, np.array([0.02, -0.01, 0.06]), rng.normal(scale=[2, 2, 2, 0.1, 0.1, 0.1])
    est = core.PayloadEstimator()
    ws, Rs = [], []
    for axis in ((0, 0, 0), (0.7, 0, 0), (-0.7, 0, 0), (0, 0.7, 0), (0, -0.7, 0)):
        for _ in range(50):
            R = exp_so3(np.asarray(axis, float))
            w = sensor_wrench_oracle(m, c, R) + offset + rng.normal(scale=[0.05] * 3 + [0.002] * 3)
            est.add(w, R, G_W)
            ws.append(w)
            Rs.append(R)
    x = regression_oracle(ws, Rs)
    got = est.solve()
    assert got["samples"] == 250 and got["condition"] < 1e4
    assert got["mass_kg"] == pytest.approx(x[0], rel=1e-10)
    assert np.allclose(got["com_S"], x[1:4] / x[0], atol=1e-10)
    assert np.allclose(got["offset"], x[4:], atol=1e-9)
    assert abs(got["mass_kg"] - m) < 0.01 and np.abs(got["com_S"] - c).max() < 2e-3
    assert 0.01 < got["residual_rms"] < 0.05  # the noise's


def test_one_orientation_leaves_the_payload_unobservable():
    est = core.PayloadEstimator()
    for _ in range(100):
        est.add(sensor_wrench_oracle(2.0, np.array([0, 0, 0.05]), np.eye(3)), np.eye(3), G_W)
    assert est.solve()["condition"] > 1e12  # mass and offset along gravity cannot be told apart


@pytest.mark.parametrize("mass, com", [(2.0, (0.02, -0.01, 0.06)), (0.5, (0.0, 0.0, 0.0))])
def test_the_models_payload_is_with_payloads(mass, com):
    """The parameter level's model with a payload set (an identification's) against the model
    built with it (robots.with_payload); setting 0 kg gives the bare arm back."""
    robot = load_robot()
    mq, built, bare = ModelQuantities(robot), ModelQuantities(with_payload(robot, mass, com)), ModelQuantities(robot)
    mq.set_payload(mass, com)
    rng = np.random.default_rng(5)
    for q in (rng.uniform(robot.q_min_rad, robot.q_max_rad) for _ in range(10)):
        a, b = mq.evaluate(q, derivatives=False), built.evaluate(q, derivatives=False)
        for f in ("A", "g", "Lambda6", "B6", "C6", "Cj"):
            x, y = getattr(a, f), getattr(b, f)
            assert np.abs(x - y).max() <= 1e-9 * max(1.0, np.abs(y).max()), f
    mq.set_payload(0.0)
    q = np.full(6, 0.3)
    assert np.array_equal(mq.evaluate(q, derivatives=False).A, bare.evaluate(q, derivatives=False).A)
    with pytest.raises(ValueError, match="mass must be >= 0"):
        mq.set_payload(-1.0)


def test_an_unknown_payload_is_identified_and_the_circle_meets_its_bound(run_lockstep):
    """2 kg the controller's model does not have: the same circle before (the error the model
    leaves) and after identify_payload (found within 5 % and 1 cm; the model carries it)."""
    r = run_lockstep(EXAMPLES / "payload.toml")
    assert r["ok"], [(s["name"], s["violations"]) for s in r["segments"]]
    found = seg(r, "identify")["payload"]
    print(f"identified {found}; circle before {seg(r, 'circle_unknown')['pos_err_mm']}, "
          f"after {seg(r, 'circle')['pos_err_mm']}")
    assert abs(found["mass_kg"] - 2.0) <= 0.05 * 2.0
    assert np.linalg.norm(np.array(found["com_m"]) - [0.02, -0.01, 0.06]) <= 0.01
    assert seg(r, "circle")["pos_err_mm"]["rms"] <= 1.0 and seg(r, "circle")["pos_err_mm"]["max"] <= 3.0
    assert seg(r, "circle_unknown")["pos_err_mm"]["rms"] > 5 * seg(r, "circle")["pos_err_mm"]["rms"]


def test_the_integral_term_takes_out_what_the_model_leaves(run_lockstep):
    """0.5 kg unknown at the tool, no identification: the operational-space integral term
    (servo.gains.ki_pos, ki_ori) brings the circle back under its bound."""
    load = {"plant": {"payload_kg": 0.5, "payload_com_m": [0.0, 0.0, 0.05]}}
    plain = seg(run_lockstep(EXAMPLES / "circle.toml", **load), "circle")["pos_err_mm"]
    with_i = seg(run_lockstep(EXAMPLES / "circle.toml", **load, servo={"gains": {"ki_pos": 6000.0, "ki_ori": 6000.0}}),
                 "circle")["pos_err_mm"]
    print(f"circle with 0.5 kg unknown: {plain} without the integral term, {with_i} with it")
    assert plain["rms"] > 1.0 and with_i["rms"] <= 1.0 and with_i["rms"] < 0.25 * plain["rms"]


def test_a_force_task_after_the_identification_takes_the_payloads_wrench_out(run_lockstep, tmp_path):
    """1 kg at the tool, the sensor tared at the start pose, a press with the tool tilted 35 deg
    (examples/payload_press.toml): with the payload identified the force is regulated; without,
    the weight's change under the tare reads as contact force."""
    path = EXAMPLES / "payload_press.toml"
    with_id = seg(run_lockstep(path), "press")["force"]["force_err_N"]
    variant = tmp_path / "payload_press_unidentified.toml"
    text = path.read_text()
    task = '[[task]]\nkind = "identify_payload"\nname = "identify"\ntilt_deg = 30.0\n\n'
    assert task in text
    variant.write_text(text.replace(task, ""))
    without = seg(run_lockstep(variant), "press")["force"]["force_err_N"]
    print(f"tilted press, force error: {with_id} N identified, {without} N not")
    assert with_id["rms"] <= 1.0 and without["rms"] > 2 * with_id["rms"] + 1.0
