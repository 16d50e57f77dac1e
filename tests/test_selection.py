"""The selections of eq. 14-19 a force task can ask beyond a plain press, in lockstep on the
emulated table (examples/selection.toml): a desired moment about a tool axis, one free tangent
with the normal force regulated, and a press on the redundant 3-D position task (eq. 25)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from controller.servo.tasks import TaskSpec, force_vectors_W
from tests.test_scenarios import run_lockstep, seg  # noqa: F401 (the session's lockstep runs, cached)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_force_vectors_in_the_tools_axes_are_turned_into_the_worlds():
    R0 = np.array([[-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]])  # the tool's z down
    spec = TaskSpec("force", frame="tool", force_N=(0, 0, 20.0), moment_Nm=(0, 0.2, 0), free_axis=(2.0, 0, 0))
    f, m, a = force_vectors_W(spec, R0)
    assert np.allclose(f, [0, 0, -20]) and np.allclose(m, [0, 0.2, 0]) and np.allclose(a, [-1, 0, 0])
    f, m, a = force_vectors_W(TaskSpec("force", force_N=(0, 0, -20.0)), R0)
    assert np.allclose(f, [0, 0, -20]) and m is None and a is None
    # a rotation of the selection frame: the tool's axes turned 90 deg about their z
    spec = TaskSpec("force", frame="tool", frame_rpy_deg=(0, 0, 90.0), force_N=(0, 0, 20.0), free_axis=(1.0, 0, 0))
    f, m, a = force_vectors_W(spec, R0)
    assert np.allclose(f, [0, 0, -20]) and np.allclose(a, R0 @ [0, 1.0, 0]) and np.allclose(a, [0, 1, 0])


def test_a_desired_moment_a_free_tangent_and_a_press_on_the_position_task_track_their_references(run_lockstep):
    r = run_lockstep(EXAMPLES / "selection.toml")
    assert r["ok"], [(s["name"], s["violations"]) for s in r["segments"]]
    moment, slide, press3 = (seg(r, n)["force"] for n in ("press_moment", "slide_free", "press_position"))
    print({n: seg(r, n)["force"] for n in ("press_moment", "slide_free", "press_position")})
    # 0.2 N m about the tool's y, 0 about its x: the moment's error from it, once regulated
    assert moment["regulated_cycles"] > 1000 and moment["moment_Nm"]["rms"] <= 0.1
    assert moment["force_err_N"]["rms"] <= 1.0
    # the tool's x free: the normal force regulated while it slides 40 mm along y
    assert slide["free_axis"] and slide["force_err_N"]["rms"] <= 1.0 and slide["contacts_lost"] == 0
    assert seg(r, "slide_free")["pos_err_mm"]["rms"] <= 1.0
    # eq. 25: the 3-D task's force along n, its position across it
    assert press3["force_err_N"]["rms"] <= 1.0 and seg(r, "press_position")["pos_err_mm"]["max"] <= 3.0
