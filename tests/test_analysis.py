"""The dynamic performance analysis (paper sec. 7-10) against independent computations.

* the exact inscribed radius (facet enumeration) against a search over directions and against
  closed forms;
* ``E = J A^-1`` against finite differences of pinocchio's forward dynamics (ABA, then the
  frame's classical acceleration), at rest and moving, where ``xdd = E (Gamma - B~[qd qd] -
  C~[qd^2] - g)`` must hold with the controller's own B~, C~ (eq. 46-47 rely on it);
* eq. 5, ``A = J^T Lambda J``, and ``E = [J^T Lambda]^-1`` for non-redundant arms;
* the sec. 10 table's targets, the optimizer's constraints, the CLI's JSON and figures.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pinocchio as pin
import pytest

from controller.params.quantities import ModelQuantities
from robots.description import TOOL_FRAME, load_robot
from tools.analysis import optimize as op
from tools.analysis import paper
from tools.analysis import twolink as tl
from tools.analysis.geometry import brute_force_radius, inscribed_radius, isotropic_force, zonogon_vertices
from tools.analysis.performance import POSITION, Actuators, TaskSpace, available_at_rest, available_at_speed, evaluate
from tools.cli import main

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
SIX_D = TaskSpace(tuple(range(6)), name="6-D")
PUMA_REGULAR = [np.array([0.3, -0.6, 0.4, 0.5, 0.8, -0.3]), np.array([-1.0, 0.9, -2.4, -0.7, 1.3, 0.6])]


@pytest.fixture(scope="module")
def puma() -> ModelQuantities:
    return ModelQuantities(load_robot(), TOOL_FRAME, tl.ANALYSIS_POLICY)


# --- geometry ---------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(2, 2), (2, 3), (2, 5), (3, 3), (3, 6), (4, 6)])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_inscribed_radius_matches_a_search_over_directions(shape, seed):
    M = np.random.default_rng(seed).normal(size=shape)
    exact = inscribed_radius(M)
    search = brute_force_radius(M, 20000, seed)
    # every direction's support is >= the minimum, so the search is an upper bound; sampled, then
    # descended from the best samples, it reaches the radius
    assert exact <= search * (1 + 1e-12)
    assert search - exact <= 1e-7 * exact


def test_the_inscribed_ball_touches_the_boundary_exactly():
    """The radius is attained: the support in the minimizing facet normal equals it, and the point
    r u lies on the boundary (its coefficients x with M x = r u reach |x_j| = 1)."""
    M = np.random.default_rng(7).normal(size=(2, 4))
    r = inscribed_radius(M)
    t = np.linspace(0, math.pi, 200001)
    u = np.stack([np.cos(t), np.sin(t)], axis=1)
    h = np.abs(u @ M).sum(axis=1)
    assert h.min() == pytest.approx(r, rel=1e-4)  # sampled: the support function has a kink there
    # the zonogon's vertices all lie at distance >= r and its edges' distance to the origin is r at minimum
    V = zonogon_vertices(M)
    edges = np.roll(V, -1, axis=0) - V
    normal = np.stack([edges[:, 1], -edges[:, 0]], axis=1) / np.linalg.norm(edges, axis=1, keepdims=True)
    assert np.abs((normal * V).sum(axis=1)).min() == pytest.approx(r, rel=1e-9)
    assert len(V) == 8  # 2n vertices for n generators in general position


def test_inscribed_radius_closed_forms_and_sentinels():
    assert inscribed_radius(np.diag([3.0, 2.0])) == pytest.approx(2.0)
    assert inscribed_radius(np.eye(3)) == pytest.approx(1.0)
    # rotated square of half-side 1: still 1; a rank-deficient matrix has an empty interior
    c, s = math.cos(0.3), math.sin(0.3)
    assert inscribed_radius(np.array([[c, -s], [s, c]])) == pytest.approx(1.0)
    assert inscribed_radius(np.array([[1.0, 2.0], [2.0, 4.0]])) == 0.0
    assert inscribed_radius(np.zeros((3, 6))) == 0.0


# --- force normalisation (eq. 40, 46-47) ------------------------------------------------------

@pytest.mark.parametrize("shape, seed", [((2, 2), 1), ((3, 3), 2), ((3, 6), 3), ((2, 4), 4)])
def test_the_isotropic_force_matches_a_search_over_directions(shape, seed):
    """eq. 35: the largest force along u the joints hold is min_i gamma_i / |J_i . u|; the
    isotropic force is its minimum over u - the closed form against a sampled search, and for a
    square J against the inscribed ball of J^-T (Gamma - g) over the torque box."""
    rng = np.random.default_rng(seed)
    J, gamma = rng.normal(size=shape), rng.uniform(5, 50, size=shape[1])
    u = rng.normal(size=(40000, shape[0]))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    reach = np.min(gamma / np.maximum(np.abs(u @ J), 1e-300), axis=1)
    f = isotropic_force(J, gamma)
    assert f <= reach.min() * (1 + 1e-12) and reach.min() <= f * 1.02
    if shape[0] == shape[1]:
        assert f == pytest.approx(inscribed_radius(np.linalg.inv(J).T * gamma), rel=1e-9)
    J[:, 0] = 0.0  # a joint that feels no force constrains nothing
    assert isotropic_force(J, gamma) == pytest.approx(np.min(gamma[1:] / np.linalg.norm(J[:, 1:], axis=0)))


def test_available_torque_at_rest_and_its_sentinel():
    act = Actuators.symmetric([10.0, 10.0, 10.0])
    g = np.array([3.0, -4.0, 12.0])
    # eq. 40 min(|lo - g|, |hi - g|); the third joint cannot even hold the arm: nothing available
    assert available_at_rest(g, act).tolist() == [7.0, 6.0, 0.0]


def test_available_torque_at_speed_subtracts_the_worst_coriolis_term():
    act = Actuators.symmetric([10.0, 10.0], at_velocity=0.7, qd_max_rad_s=2.0)  # +-7 N m at 2 rad/s
    g = np.array([1.0, 0.0])
    C = np.array([[0.0, 0.25], [-0.5, 0.0]])  # centrifugal C~[qd^2] = (1, -2) N m at 2 rad/s
    B = np.array([[-0.5], [0.125]])  # |B~| [qd1 qd2] = (2, 0.5) N m
    # joint 1: sigma = (7 - 2, 2 + 7) -> 5 - 2 = 3; joint 2: (7 + 2, -2 + 7) -> 5 - 0.5 = 4.5
    assert available_at_speed(g, B, C, act).tolist() == pytest.approx([3.0, 4.5])
    # Coriolis beyond the margin leaves nothing (eq. 46's |.| would give a positive number)
    assert available_at_speed(g, B * 10, C, act).tolist() == [0.0, 0.0]


# --- E against the forward dynamics -----------------------------------------------------------

def _tool_acceleration(mq: ModelQuantities, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """pinocchio ABA, then the tool point's classical acceleration (linear; angular), world axes."""
    m, d = mq.model, mq.model.createData()
    qdd = pin.aba(m, d, q, qd, tau)
    pin.forwardKinematics(m, d, q, qd, qdd)
    pin.updateFramePlacements(m, d)
    a = pin.getFrameClassicalAcceleration(m, d, mq.frame, LWA)
    return np.concatenate([a.linear, a.angular])


def _finite_difference_E(mq, q, qd, rows, eps=1.0):
    tau0 = np.zeros(mq.n)
    cols = []
    for i in range(mq.n):
        e = np.eye(mq.n)[i] * eps
        cols.append((_tool_acceleration(mq, q, qd, tau0 + e) - _tool_acceleration(mq, q, qd, tau0 - e))[rows] / (2 * eps))
    return np.column_stack(cols)


@pytest.mark.parametrize("case", ["puma-6d-a", "puma-6d-b", "puma-position", "twolink"])
def test_E_matches_finite_differences_of_the_forward_dynamics(case, puma):
    if case == "twolink":
        mq, q, task = tl.quantities(tl.INITIAL), np.array([0.4, 1.1]), tl.TASK
    else:
        mq, q = puma, PUMA_REGULAR[1 if case.endswith("b") else 0]
        task = POSITION if case == "puma-position" else SIX_D
    rows = list(task.rows)
    act = Actuators.symmetric(mq.robot.drives.torque_limit_Nm)
    E = evaluate(mq, q, act, task).E
    fd = _finite_difference_E(mq, q, np.zeros(mq.n), rows)
    assert np.abs(E - fd).max() <= 1e-7 * np.abs(fd).max()
    # the same sensitivity while moving: the dynamics are affine in the torque at any velocity
    fd_moving = _finite_difference_E(mq, q, np.linspace(-1.0, 1.0, mq.n), rows)
    assert np.abs(E - fd_moving).max() <= 1e-7 * np.abs(fd).max()


@pytest.mark.parametrize("case", ["puma-6d", "twolink"])
def test_task_acceleration_is_E_times_the_torque_minus_the_velocity_and_gravity_terms(case, puma):
    """xdd = E (Gamma - B~[qd qd] - C~[qd^2] - g) for a non-redundant arm (the form eq. 46-47's
    velocity terms are taken in), with the controller's coefficients and the true dynamics."""
    if case == "twolink":
        mq, q, qd, rows, key = tl.quantities(tl.OPTIMIZED), np.array([-0.7, 2.0]), np.array([1.5, -2.0]), [0, 2], 3
    else:
        mq, q, qd, rows, key = puma, PUMA_REGULAR[0], np.array([0.6, -0.4, 0.9, 1.2, -0.8, 0.5]), list(range(6)), 6
    c = mq.evaluate(q, derivatives=False)
    B, C = (c.B3, c.C3) if key == 3 else (c.B6, c.C6)
    i, j = np.triu_indices(mq.n, 1)
    tau = np.random.default_rng(3).normal(size=mq.n) * 5.0
    predicted = c.J6[rows] @ c.A_inv @ (tau - B @ (qd[i] * qd[j]) - C @ (qd * qd) - c.g)
    actual = _tool_acceleration(mq, q, qd, tau)[rows]
    assert np.abs(predicted - actual).max() <= 1e-9 * max(1.0, np.abs(actual).max())


@pytest.mark.parametrize("q", PUMA_REGULAR, ids=["a", "b"])
def test_eq5_A_equals_Jt_Lambda_J_and_E_is_the_inverse_of_Jt_Lambda(q, puma):
    c = puma.evaluate(q, derivatives=False)
    A = c.J6.T @ c.Lambda6 @ c.J6
    assert np.abs(A - c.A).max() <= 1e-9 * np.abs(c.A).max()
    E = evaluate(puma, q, Actuators.symmetric(puma.robot.drives.torque_limit_Nm), SIX_D).E
    assert np.abs(E @ (c.J6.T @ c.Lambda6) - np.eye(6)).max() <= 1e-9


def test_eq5_for_the_planar_arm_with_the_position_task():
    """The planar arm's 3-D position task has an identically-zero row (y); the controller's Lambda3
    drops it as a singular direction, and J^T Lambda J is still A."""
    for d in (tl.INITIAL, tl.OPTIMIZED):
        mq = tl.quantities(d)
        for q in (np.array([0.2, 0.9]), np.array([-2.5, 2.6])):
            c = mq.evaluate(q, derivatives=False)
            J3 = c.J6[:3]
            assert np.abs(J3.T @ c.Lambda3 @ J3 - c.A).max() <= 1e-8 * np.abs(c.A).max()


def test_an_arm_stretched_straight_has_no_isotropic_acceleration():
    mq = tl.quantities(tl.INITIAL)
    p = evaluate(mq, np.array([0.3, 0.0]), tl.actuators(tl.INITIAL), tl.TASK)
    assert p.a0 == 0.0 and p.av == 0.0 and p.yoshikawa == pytest.approx(0.0, abs=1e-15)
    assert p.kappa0 > 1e12  # numerically rank 1


# --- the sec. 10 table ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def table() -> dict:
    return paper.table(("initial", "optimized"), 48, 24)


def test_two_link_averages_are_within_the_targets_of_the_paper(table):
    for name in ("initial", "optimized"):
        r = table[name]
        assert abs(r["a0_bar"] / tl.PAPER[name]["a0_bar"] - 1) <= 0.05, (name, r)
        assert abs(r["av_bar"] / tl.PAPER[name]["av_bar"] - 1) <= 0.20, (name, r)


def test_the_elbow_actuators_mass_slows_both_designs_and_leaves_the_shoulder_alone(table):
    """sec. 10's actuator masses: the elbow's (0.02 kg per N m, assumed) at the end of link 1 lowers
    every average and keeps the optimized design ahead; the force the tool can apply at rest is
    bounded by the elbow joint, which the mass on link 1 does not load."""
    heavy = table["with_actuator_mass"]
    assert heavy["elbow_actuator_kg"] == {"initial": 4.0, "optimized": 2.6}
    for name in ("initial", "optimized"):
        assert heavy[name]["a0_bar"] < table[name]["a0_bar"] and heavy[name]["av_bar"] < table[name]["av_bar"]
        assert heavy[name]["f0_bar"] == pytest.approx(table[name]["f0_bar"])
        assert table[name]["f0_bar"] > 0
    assert heavy["optimized"]["a0_bar"] > heavy["initial"]["a0_bar"]
    d = tl.with_elbow_actuator(tl.INITIAL, 0.02)
    assert d.m_kg[0] == pytest.approx(16.5) and d.r_m[0] == pytest.approx((12.5 * 0.25 + 4.0 * 0.5) / 16.5)


def test_two_link_qualitative_pattern_holds(table):
    i, o, g = table["initial"], table["optimized"], table["gains"]
    assert o["a0_bar"] > i["a0_bar"] and o["av_bar"] > i["av_bar"]
    assert i["av_bar"] < i["a0_bar"] and o["av_bar"] < o["a0_bar"]
    assert g["av_gain_percent"] > g["a0_gain_percent"] > 0
    # the optimized design is also the more isotropic one (lower average condition number)
    assert o["kappa0_bar"] < i["kappa0_bar"]


def test_the_average_converges_with_the_grid():
    coarse = paper.averages(tl.INITIAL, 48, 24)
    fine = paper.averages(tl.INITIAL, 96, 48)
    assert abs(coarse["a0_bar"] / fine["a0_bar"] - 1) < 2e-3
    assert abs(coarse["av_bar"] / fine["av_bar"] - 1) < 2e-3


def test_sensitivity_variants_move_the_numbers_the_expected_way():
    base = paper.averages(tl.INITIAL, 24, 12)
    no_gravity = paper.averages(tl.INITIAL, 24, 12, gravity=False)
    about_joint = paper.averages(tl.INITIAL, 24, 12, inertia_about="joint")
    box = paper.averages(tl.INITIAL, 24, 12, velocity_terms="box")
    assert no_gravity["a0_bar"] > base["a0_bar"]  # gravity eats torque
    assert about_joint["a0_bar"] > base["a0_bar"]  # smaller link inertia
    assert box["av_bar"] <= base["av_bar"] and box["a0_bar"] == base["a0_bar"]  # a worse worst case, at speed only


# --- the design optimization ------------------------------------------------------------------

def test_scaling_model_reproduces_the_initial_design_and_predicts_the_optimized_one():
    model = op.ScalingModel()
    d = model.design(model.eta_of(tl.INITIAL))
    assert np.allclose(d.m_kg, tl.INITIAL.m_kg) and np.allclose(d.I_kgm2, tl.INITIAL.I_kgm2)
    p = model.design(model.eta_of(tl.OPTIMIZED))
    assert p.m_kg[0] == pytest.approx(tl.OPTIMIZED.m_kg[0], rel=0.01)
    assert p.I_kgm2[1] == pytest.approx(tl.OPTIMIZED.I_kgm2[1], rel=0.05)


def test_the_optimizer_lowers_the_cost_under_the_constraints():
    model = op.ScalingModel()
    r = op.optimize(model, grid=(12, 6), final_grid=(24, 12), maxiter=12, multistart=False)
    assert r["cost"]["found"] < r["cost"]["start"]
    f = r["found"]
    assert sum(f["l_m"]) == pytest.approx(model.l_max_m, abs=1e-6)
    assert sum(f["peak_Nm"]) <= model.torque_budget_Nm + 1e-3
    for v in f["l_m"]:
        assert model.l_bounds_m[0] - 1e-9 <= v <= model.l_bounds_m[1] + 1e-9
    for r_m, l_m in zip(f["r_m"], f["l_m"]):
        assert model.com_fraction[0] - 1e-6 <= r_m / l_m <= model.com_fraction[1] + 1e-6
    assert r["found_averages"]["a0_bar"] > r["start_averages"]["a0_bar"]


# --- PUMA 560 maps, CLI, figures --------------------------------------------------------------

def test_puma_maps_are_finite_and_best_beats_worst():
    from tools.analysis import puma as pm
    r = pm.maps(n2=7, n3=7, qd_max_rad_s=1.0)
    a0 = np.array(r["a0_map"])
    assert a0.shape == (7, 7) and np.isfinite(a0).all() and (a0 >= 0).all()
    assert r["best"]["a0"]["value_m_s2"] > r["worst"]["a0"]["value_m_s2"] >= 0
    assert r["summary"]["av_bar"] < r["summary"]["a0_bar"]
    assert -1.0 <= r["rank_correlation_a0_vs_yoshikawa"] <= 1.0
    f0 = np.array(r["f0_map"])
    assert f0.shape == (7, 7) and (f0 > 0).all() and r["summary"]["f0_min"] <= r["summary"]["f0_bar"]


def test_cli_twolink_prints_the_table_with_and_without_the_actuator_mass(capsys):
    assert main(["analyze", "twolink", "--grid", "8"]) == 0
    out = capsys.readouterr().out
    assert "f0-bar" in out and "with the elbow actuator's mass at the elbow (0.02 kg per N m" in out
    rows = [line.split()[0] for line in out.splitlines() if line.startswith("  ")]
    assert rows.count("initial") == 2 and rows.count("optimized") == 2
    assert main(["analyze", "twolink", "--grid", "8", "--actuator-kg-per-nm", "0"]) == 0
    assert "elbow actuator" not in capsys.readouterr().out


def test_cli_twolink_json_and_figures(capsys, tmp_path):
    assert main(["analyze", "twolink", "--grid", "16", "--json", "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    for name in ("initial", "optimized"):
        assert {"a0_bar", "av_bar"} <= out[name].keys()
        assert out[name]["a0_bar"] > 0 and out[name]["av_bar"] > 0
    assert json.loads((tmp_path / "twolink.json").read_text())["initial"]["a0_bar"] == out["initial"]["a0_bar"]
    import matplotlib.image as mpimg
    for name in ("initial", "optimized"):
        png = tmp_path / f"twolink-{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(png)
        assert img.shape[0] > 200 and img.shape[1] > 200
        assert img[..., :3].std() > 0.05  # not a blank canvas


def test_cli_puma_writes_maps(capsys, tmp_path):
    assert main(["analyze", "puma560", "--grid", "5", "--out", str(tmp_path)]) == 0
    assert "best" in capsys.readouterr().out
    data = json.loads((tmp_path / "puma560.json").read_text())
    assert np.array(data["a0_map"]).shape == (5, 5)
    assert all((tmp_path / f"puma560-{k}.png").stat().st_size > 1000 for k in ("a0", "av", "yoshikawa", "f0"))


def test_cli_rejects_a_bad_grid(capsys):
    with pytest.raises(SystemExit) as info:
        main(["analyze", "twolink", "--grid", "2"])
    assert info.value.code == 2
    assert "--grid" in capsys.readouterr().err


def test_cli_maps_any_packaged_arm(capsys, tmp_path):
    assert main(["analyze", "arm", "--robot", "ur5", "--grid", "5", "--json", "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["robot"] == "ur5" and out["pose"] == "ready" and np.array(out["a0_map"]).shape == (5, 5)
    assert (tmp_path / "ur5.json").exists() and (tmp_path / "ur5-f0.png").stat().st_size > 1000
    assert main(["analyze", "arm", "--robot", "panda", "--grid", "5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["task"] == "tool position (3-D), zonotopes of 7 generators" and out["summary"]["a0_bar"] > 0
