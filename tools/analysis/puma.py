"""Isotropic end-effector acceleration maps of an arm (a robot package's model and torque limits;
the PUMA 560 by default).

The map is over the shoulder and elbow angles (q2, q3) within their joint limits; q1 does not
change the dynamics (the base rotation only rotates the sets), and the other joints are held at
a named configuration's (the PUMA's qn: the wrist away from its singularity). The task is the
3-D position of the tool point, so with six or more joints the available-acceleration sets are
zonotopes (n > m = 3);
the average uses the joint-uniform measure (the Cartesian one needs a square Jacobian). Torques
at the maximum operating velocity are taken as in sec. 10: ``at_speed`` (70 %) of the peak at
``qd_max`` (2 rad/s on every joint) - the paper gives no PUMA figures, so both are options.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from controller.params.quantities import ModelQuantities
from robots.description import TOOL_FRAME, RobotDescription, load_robot
from tools.analysis.performance import POSITION, Actuators
from tools.analysis.twolink import ANALYSIS_POLICY
from tools.analysis.workspace import JointRange, Workspace, survey

def maps(robot: RobotDescription | None = None, n2: int = 41, n3: int = 41, qd_max_rad_s: float = 2.0,
         at_speed: float = 0.7, pose: str = "qn") -> dict:
    robot = robot or load_robot()
    mq = ModelQuantities(robot, TOOL_FRAME, ANALYSIS_POLICY)
    act = Actuators.symmetric(robot.drives.torque_limit_Nm, at_speed, qd_max_rad_s)
    q_fixed = robot.configuration(pose)  # q2, q3 from the grid, the others from the pose
    ws = Workspace((JointRange(1, float(robot.q_min_rad[1]), float(robot.q_max_rad[1]), n2),
                    JointRange(2, float(robot.q_min_rad[2]), float(robot.q_max_rad[2]), n3)), q_fixed, "joint", 0.0)
    res = survey(mq, act, ws, POSITION)
    out: dict = {"robot": robot.name, "task": f"tool position (3-D), zonotopes of {robot.nq} generators",
                 "torque_limits_Nm": robot.drives.torque_limit_Nm.tolist(), "qd_max_rad_s": qd_max_rad_s,
                 "at_speed_fraction": at_speed, "pose": pose, "q_fixed_rad": q_fixed.round(6).tolist(),
                 "q2_rad": ws.ranges[0].midpoints().round(4).tolist(), "q3_rad": ws.ranges[1].midpoints().round(4).tolist(),
                 "summary": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.summary().items()}}
    for key in ("a0", "av", "yoshikawa", "f0"):
        grid = res.grid(key)
        out[f"{key}_map"] = grid.round(4).tolist()
    for key in ("a0", "av"):
        grid = res.grid(key)
        best, worst = np.unravel_index(np.argmax(grid), grid.shape), np.unravel_index(np.argmin(grid), grid.shape)
        for label, idx in (("best", best), ("worst", worst)):
            q = q_fixed.copy()
            q[1], q[2] = ws.ranges[0].midpoints()[idx[0]], ws.ranges[1].midpoints()[idx[1]]
            out.setdefault(label, {})[key] = {"value_m_s2": round(float(grid[idx]), 3), "q_rad": q.round(4).tolist()}
    a0, ys = res.grid("a0").ravel(), res.grid("yoshikawa").ravel()
    out["rank_correlation_a0_vs_yoshikawa"] = round(_spearman(a0, ys), 3)
    return out


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def figures(result: dict, out_dir: Path) -> list[Path]:
    from tools.analysis.figures import heatmap
    q2, q3 = np.degrees(result["q2_rad"]), np.degrees(result["q3_rad"])
    extent = (q2[0], q2[-1], q3[0], q3[-1])
    paths = []
    for key, title, unit in (("a0", "isotropic acceleration at zero velocity", "m/s^2"),
                             ("av", f"isotropic acceleration at {result['qd_max_rad_s']} rad/s", "m/s^2"),
                             ("yoshikawa", "Yoshikawa dynamic manipulability of E = J A^-1", ""),
                             ("f0", "isotropic applied force at zero velocity (eq. 35)", "N")):
        paths.append(heatmap(np.array(result[f"{key}_map"]), extent, f"{result['robot']}: {title}",
                             out_dir / f"{result['robot']}-{key}.png", "q2 (deg)", "q3 (deg)", unit))
    return paths


def render(result: dict) -> str:
    s = result["summary"]
    lines = [f"{result['robot']}: isotropic tool acceleration over (q2, q3), the other joints at {result['pose']} "
             f"{result['q_fixed_rad']} rad, torque limits {result['torque_limits_Nm']} N m:",
             f"  zero velocity: mean {s['a0_bar']:.2f}, min {s['a0_min']:.2f}, max {s['a0_max']:.2f} m/s^2",
             f"  {result['qd_max_rad_s']} rad/s ({100 * result['at_speed_fraction']:.0f} % torque): mean {s['av_bar']:.2f}, "
             f"min {s['av_min']:.2f}, max {s['av_max']:.2f} m/s^2"]
    for label in ("best", "worst"):
        for key in ("a0", "av"):
            v = result[label][key]
            lines.append(f"  {label:5} {key}: {v['value_m_s2']:.2f} m/s^2 at q = {v['q_rad']}")
    lines.append(f"  rank correlation of a0 with Yoshikawa's measure: {result['rank_correlation_a0_vs_yoshikawa']}")
    f0 = np.array(result["f0_map"])
    i = np.unravel_index(np.argmin(f0), f0.shape)
    lines.append(f"  isotropic applied force at rest (eq. 35): mean {s['f0_bar']:.1f}, min {s['f0_min']:.1f}, max "
                 f"{s['f0_max']:.1f} N; weakest at q2 = {result['q2_rad'][i[0]]}, q3 = {result['q3_rad'][i[1]]} rad")
    return "\n".join(lines)
