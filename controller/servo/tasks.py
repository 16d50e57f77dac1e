"""Tasks and trajectories of the servo level, from a scenario file or sent live over zenoh.

A task is a :class:`TaskSpec` (``kind`` = hold | goto | line | circle | joint_goto | force |
identify_payload), optionally with a null-space task (:class:`NullSpaceSpec`); a scenario is a
sequence of them. Each spec is planned into a :class:`Segment` starting where the previous
one ends (its *desired* end pose), and validated before anything moves:

* positions inside the workspace (a ball around the shoulder, above a floor height),
* Cartesian speed, angular speed and acceleration under the configured bounds,
* joint targets inside the joint limits (with a margin),
* force tasks: the force under ``max_force_N``, the approach speed under ``max_approach_speed_m_s``,
  motion only across the force direction, and a force task that moves along the surface only
  after one along the same direction that made the contact (a press, then a slide); a free axis
  or a desired moment across the force,
* null-space tasks: a posture of the arm's length inside its limits, gains >= 0, some term,
* identify_payload: tilts the planner's IK can make away from singularities and limits,

A spec that fails is rejected with :class:`TaskRejected`, whose message says which field of
which task is wrong and what is allowed.

Profiles: ``goto`` and ``joint_goto`` follow a minimum-jerk (quintic) profile; ``line`` and
``circle`` a smooth trapezoid (C2: the speed ramps with a smoothstep, cruises, ramps down), so a
line can cross a region (e.g. the wrist singularity) at constant speed. Orientation moves by
constant-axis interpolation on SO(3) with the same profile. A ``force`` task (active force
control, sec. 4; controller/servo/force.py) applies ``force_N`` (world axes) along its direction
and holds, or moves along a line across it (``offset_m``/``position_m`` as a line), with the
orientation held - or, ``align = true``, with the tool's face turning flush with the surface
(the moments across the force controlled to zero, the rotation about it held).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from bus.errors import ConfigError, OpspaceError
from bus.settings import from_mapping
from controller.servo.force import ForceSpec
from controller.servo.law import Reference, exp_so3, log_so3


class TaskRejected(OpspaceError, ValueError):
    """A task failed validation; nothing was executed."""


@dataclass(frozen=True)
class Acceptance:
    """Bounds a scenario (or one segment) declares; ``ok`` in the report means they all hold."""

    max_pos_rms_mm: float = math.inf
    max_pos_max_mm: float = math.inf
    max_ori_rms_deg: float = math.inf
    max_ori_max_deg: float = math.inf
    max_final_pos_err_mm: float = math.inf
    max_torque_saturated_cycles: int = 1_000_000_000
    max_nonsingular_pos_max_mm: float = math.inf
    max_force_err_rms_N: float = math.inf  # force tasks, once the force has reached its reference
    max_force_err_max_N: float = math.inf
    max_moment_rms_Nm: float = math.inf  # force tasks: the applied moment across the force, once regulated
    max_moment_max_Nm: float = math.inf
    max_final_moment_Nm: float = math.inf  # force tasks: its mean over the segment's last 0.1 s


@dataclass(frozen=True)
class NullSpaceSpec:
    """A task's null-space task (eq. 24, ``[task.null_space]``): the joint acceleration ``a_0``
    whose ``Gamma_0 = A a_0`` the servo applies through ``N^T``, so that it chooses among the
    configurations the task leaves free without disturbing the task. Each term is optional (a gain
    of 0 leaves it out): a posture, one-sided springs ``limit_margin_deg`` inside the joint limits,
    and the climb of the manipulability's log (the distance from singularities, the wrist's too)."""

    posture: str | tuple[float, ...] = ""  # a named configuration of the robot, or joint angles (rad)
    posture_deg: tuple[float, ...] | None = None  # or in degrees
    kp_posture: float = 25.0  # 1/s^2, with a posture
    kp_limits: float = 0.0  # 1/s^2
    limit_margin_deg: float = 15.0
    kp_singularity: float = 0.0  # rad/s^2 per unit of d log(w) / dq
    max_accel_rad_s2: float = 20.0  # per joint, the sum of the terms


@dataclass(frozen=True)
class NullSpacePlan:
    """A :class:`NullSpaceSpec` resolved against the robot: the posture (None: no posture term)
    and the limits moved inwards by the margin (tests/oracles/servo/law.py has its law)."""

    q_posture: np.ndarray | None
    kp_posture: float
    q_lo: np.ndarray
    q_hi: np.ndarray
    kp_limits: float
    kp_singularity: float
    max_accel: float


@dataclass(frozen=True)
class TaskSpec:
    kind: Literal["hold", "goto", "line", "circle", "joint_goto", "force", "identify_payload"]
    name: str = ""
    duration_s: float = 0.0
    position_m: tuple[float, float, float] | None = None  # goto/line target (world)
    offset_m: tuple[float, float, float] | None = None  # or relative to the segment's start
    rpy_deg: tuple[float, float, float] | None = None  # goto target orientation (fixed-axis XYZ)
    rotate_deg: tuple[float, float, float] | None = None  # or a rotation vector applied at the start
    speed_m_s: float = 0.0  # line: cruise speed (0: from duration_s)
    ramp_s: float = 0.0  # line/circle: speed ramp time (0: a quarter of the motion)
    radius_m: float = 0.1  # circle
    period_s: float = 4.0
    revolutions: float = 1.0
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)  # circle plane normal
    center_direction: tuple[float, float, float] = (-1.0, 0.0, 0.0)  # from the start point to the centre
    q_rad: tuple[float, ...] | None = None  # joint_goto target
    q_deg: tuple[float, ...] | None = None
    space: Literal["pose", "position"] = "pose"  # 6-D task, or redundant 3-D position task
    controller: Literal["opspace", "joint_pd"] = "opspace"  # joint_pd: the baseline for comparison
    kvq: float | None = None  # null-space damping for this segment (None: the servo's gains)
    settle_s: float = 0.0  # hold the final reference this long within the segment
    perturb_qd_rad_s: tuple[float, ...] | None = None  # redundancy demo: a null-space velocity kick at the start
    force_N: tuple[float, float, float] | None = None  # force: applied by the tool, world axes
    approach_speed_m_s: float = 0.02  # force: the guarded move's speed until contact
    force_ramp_s: float = 0.5  # force: from the force at contact to force_N
    contact_N: float = 2.0  # force: a normal force above this is a contact
    approach_limit_m: float = 0.05  # force: no contact within this much approach is a fault
    align: bool = False  # force: in contact, control the moments about the axes across the force to zero
    comply: bool = False  # force: after a contact, control the forces across the force direction to zero
    free_axis: tuple[float, float, float] | None = None  # force: or only along this axis across the force
    moment_Nm: tuple[float, float, float] | None = None  # force, aligning: the moment to apply across the force
    frame: Literal["world", "tool"] = "world"  # force: the axes of force_N, free_axis, moment_Nm (tool: at the start)
    frame_rpy_deg: tuple[float, float, float] | None = None  # force: those axes turned by this (fixed-axis XYZ)
    null_space: NullSpaceSpec | None = None  # a null-space task (posture, joint limits, singularities)
    tilt_deg: float = 40.0  # identify_payload: the tool tilted this much about world x and y, both ways
    move_s: float = 1.0  # identify_payload: each turn to the next orientation
    dwell_s: float = 1.0  # identify_payload: each stay, of which the last measure_s is measured
    measure_s: float = 0.5
    acceptance: Acceptance | None = None

    def __post_init__(self) -> None:
        if self.duration_s < 0 or self.settle_s < 0:
            raise ConfigError(f"task {self.name or self.kind}: durations must be >= 0")


@dataclass(frozen=True)
class Scenario:
    name: str
    tasks: tuple[TaskSpec, ...]
    acceptance: Acceptance = field(default_factory=Acceptance)
    initial_q: str | tuple[float, ...] = ""  # plant initial configuration ("" = the stack default)
    description: str = ""
    stack: dict = field(default_factory=dict)  # overrides merged into the stack configuration
    report_baseline_of: str = ""  # informative: name of the segment this scenario compares against


def read_scenario(path: Path) -> dict:
    """A scenario file's tables, as written (``scenario_of`` makes the :class:`Scenario`)."""
    try:
        return tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"scenario: cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scenario: {path} is not valid TOML: {exc}") from exc


def scenario_of(data: dict, name: str, where: str = "scenario") -> Scenario:
    """The :class:`Scenario` of a scenario file's tables (``name`` if it names none)."""
    data = dict(data)
    tasks = data.pop("task", [])
    if not tasks:
        raise ConfigError(f"{where}: needs at least one [[task]]")
    data.setdefault("name", name)
    data["tasks"] = [dict(t) for t in tasks]
    return from_mapping(Scenario, data, "scenario")


def load_scenario(path: Path) -> Scenario:
    return scenario_of(read_scenario(path), Path(path).stem, f"scenario {path}")


def parse_task(table: dict, where: str = "task") -> TaskSpec:
    return from_mapping(TaskSpec, table, where)


# --- profiles ----------------------------------------------------------------------------------

def min_jerk(tau: float) -> tuple[float, float, float]:
    """s, ds/dtau, d2s/dtau2 of the quintic 10t^3 - 15t^4 + 6t^5 on [0, 1]."""
    t = min(1.0, max(0.0, tau))
    return (t ** 3 * (10 - 15 * t + 6 * t * t), 30 * t * t * (1 - t) ** 2, 60 * t * (1 - t) * (1 - 2 * t))


def min_jerk_at(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`min_jerk` at many times at once (validation; the loop keeps the scalar one)."""
    t = np.clip(tau, 0.0, 1.0)
    return (t ** 3 * (10 - 15 * t + 6 * t * t), 30 * t * t * (1 - t) ** 2, 60 * t * (1 - t) * (1 - 2 * t))


@dataclass(frozen=True)
class SmoothTrapezoid:
    """Distance ``D`` at cruise speed ``v``, speed ramps (smoothstep) of ``T_r`` at both ends."""

    distance: float
    v: float
    t_ramp: float

    @property
    def duration(self) -> float:
        return self.t_ramp + max(0.0, self.distance - self.v * self.t_ramp) / self.v + self.t_ramp if self.v > 0 else 0.0

    def __call__(self, t: float) -> tuple[float, float, float]:
        """(s, ds/dt, d2s/dt2) at time t."""
        if self.v <= 0:
            return 0.0, 0.0, 0.0
        T, v, Tr = self.duration, self.v, self.t_ramp
        t = min(max(t, 0.0), T)
        if t < Tr:
            u = t / Tr
            return v * Tr * (u ** 3 - u ** 4 / 2), v * (3 * u * u - 2 * u ** 3), v / Tr * (6 * u - 6 * u * u)
        if t > T - Tr:
            s_end, _, _ = self(T - Tr)
            u = (t - (T - Tr)) / Tr
            # mirror of the start ramp
            return (s_end + v * Tr * (u - (u ** 3 - u ** 4 / 2)), v * (1 - (3 * u * u - 2 * u ** 3)),
                    -v / Tr * (6 * u - 6 * u * u))
        return v * Tr / 2 + v * (t - Tr), v, 0.0

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``self(t)`` at many times at once (validation; the loop keeps the scalar call)."""
        t = np.asarray(t, float)
        if self.v <= 0:
            return np.zeros_like(t), np.zeros_like(t), np.zeros_like(t)
        T, v, Tr = self.duration, self.v, self.t_ramp
        t = np.clip(t, 0.0, T)
        u = t / Tr
        u2 = (t - (T - Tr)) / Tr
        s_end = self(T - Tr)[0]
        start, end = t < Tr, t > T - Tr
        s = np.where(start, v * Tr * (u ** 3 - u ** 4 / 2),
                     np.where(end, s_end + v * Tr * (u2 - (u2 ** 3 - u2 ** 4 / 2)), v * Tr / 2 + v * (t - Tr)))
        ds = np.where(start, v * (3 * u * u - 2 * u ** 3), np.where(end, v * (1 - (3 * u2 * u2 - 2 * u2 ** 3)), v))
        dds = np.where(start, v / Tr * (6 * u - 6 * u * u), np.where(end, -v / Tr * (6 * u2 - 6 * u2 * u2), 0.0))
        return s, ds, dds


def trapezoid_for(distance: float, duration: float, speed: float, ramp: float) -> SmoothTrapezoid:
    if speed <= 0:
        if duration <= 0:
            raise ConfigError("line/circle: give duration_s or speed_m_s")
        ramp = ramp or duration / 4
        speed = distance / (duration - ramp)
    ramp = ramp or 0.25 * distance / speed
    return SmoothTrapezoid(distance, speed, min(ramp, distance / speed))


# --- segments ----------------------------------------------------------------------------------

@dataclass
class Segment:
    """A planned task: references as a function of the time since the segment started."""

    spec: TaskSpec
    index: int
    duration: float
    p0: np.ndarray
    R0: np.ndarray
    p1: np.ndarray
    R1: np.ndarray
    q0: np.ndarray | None = None
    q1: np.ndarray | None = None
    joint_plan: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # t, q, qd for the baseline
    force: ForceSpec | None = None  # force segments
    null_space: NullSpacePlan | None = None
    poses: list[np.ndarray] | None = None  # identify_payload: the orientations visited, in order
    _circle: dict | None = None
    _profile: SmoothTrapezoid | None = None

    @property
    def name(self) -> str:
        return self.spec.name or f"{self.spec.kind}{self.index}"

    @property
    def m(self) -> int:
        return 3 if self.spec.space == "position" else 6

    @property
    def slides(self) -> bool:
        """A force task that moves across its force (it needs the contact a press made)."""
        return self.force is not None and self._profile is not None

    @property
    def joint_space(self) -> bool:
        return self.spec.kind == "joint_goto"

    def reference(self, t: float) -> Reference:
        k = self.spec.kind
        zero = np.zeros(3)
        motion_T = self.duration - self.spec.settle_s
        if k == "hold" or motion_T <= 0:
            return Reference(self.p1, zero, zero, self.R1, zero, zero)
        if k == "circle":
            return self._circle_reference(t)
        if k == "line" or (k == "force" and self._profile is not None):
            s, ds, dds = self._profile(t)
            d = self.p1 - self.p0
            L = float(np.linalg.norm(d))
            u = d / L if L > 0 else zero
            return Reference(self.p0 + s * u, ds * u, dds * u, self.R0, zero, zero)
        if k == "force":  # no motion: hold across the force direction
            return Reference(self.p1, zero, zero, self.R1, zero, zero)
        if k == "identify_payload":
            return self._identify_reference(t)
        # goto: min-jerk on position and orientation
        s, ds, dds = min_jerk(t / motion_T)
        ds, dds = ds / motion_T, dds / motion_T ** 2
        d = self.p1 - self.p0
        rot = log_so3(self.R1 @ self.R0.T)
        return Reference(self.p0 + s * d, ds * d, dds * d, exp_so3(s * rot) @ self.R0, ds * rot, dds * rot)

    def _identify_reference(self, t: float) -> Reference:
        """Stay at ``poses[0]``, then for each next pose turn to it (min-jerk, constant axis) and
        stay there: dwell_s, (move_s + dwell_s) for each pose after the first."""
        spec, zero = self.spec, np.zeros(3)
        k, u = self.identify_phase(t)
        if u is None:
            return Reference(self.p0, zero, zero, self.poses[k], zero, zero)
        s, ds, dds = min_jerk(u)
        rot = log_so3(self.poses[k] @ self.poses[k - 1].T)
        return Reference(self.p0, zero, zero, exp_so3(s * rot) @ self.poses[k - 1], ds / spec.move_s * rot,
                         dds / spec.move_s ** 2 * rot)

    def identify_phase(self, t: float) -> tuple[int, float | None]:
        """(the pose index, the fraction of the turn to it, or None while staying at it)."""
        spec = self.spec
        if t < spec.dwell_s:
            return 0, None
        step = spec.move_s + spec.dwell_s
        k = min(int((t - spec.dwell_s) // step) + 1, len(self.poses) - 1)
        into = t - spec.dwell_s - (k - 1) * step
        return (k, into / spec.move_s) if into < spec.move_s else (k, None)

    def _circle_reference(self, t: float) -> Reference:
        c = self._circle
        th, dth, ddth = self._profile(t)
        u, v, r = c["u"], c["v"], c["r"]
        radial = math.cos(th) * u + math.sin(th) * v
        tangent = -math.sin(th) * u + math.cos(th) * v
        p = c["center"] - r * radial
        vel = -r * dth * tangent
        acc = -r * ddth * tangent + r * dth * dth * radial
        zero = np.zeros(3)
        return Reference(p, vel, acc, self.R0, zero, zero)

    def motion_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The reference's position, velocity, angular velocity and acceleration (each N x 3) at the
        times ``t``: what :meth:`reference` gives at each, for validating a whole segment at once
        (a minute's circle sampled every 20 ms: 3000 references, 40 ms one by one)."""
        t = np.asarray(t, float)
        k = self.spec.kind
        zero = np.zeros((t.size, 3))
        motion_T = self.duration - self.spec.settle_s
        if k == "hold" or motion_T <= 0 or (k == "force" and self._profile is None):
            return np.broadcast_to(self.p1, (t.size, 3)), zero, zero, zero
        if k == "circle":
            c = self._circle
            th, dth, ddth = self._profile.at(t)
            radial = np.cos(th)[:, None] * c["u"] + np.sin(th)[:, None] * c["v"]
            tangent = -np.sin(th)[:, None] * c["u"] + np.cos(th)[:, None] * c["v"]
            r = c["r"]
            return (c["center"] - r * radial, -r * dth[:, None] * tangent,
                    zero, -r * ddth[:, None] * tangent + r * (dth * dth)[:, None] * radial)
        if k == "identify_payload":
            refs = [self._identify_reference(float(x)) for x in t]
            return (np.array([r.p_m for r in refs]), np.array([r.v_m_s for r in refs]),
                    np.array([r.w_rad_s for r in refs]), np.array([r.a_m_s2 for r in refs]))
        if k in ("line", "force"):
            s, ds, dds = self._profile.at(t)
            d = self.p1 - self.p0
            L = float(np.linalg.norm(d))
            u = d / L if L > 0 else np.zeros(3)
            return self.p0 + s[:, None] * u, ds[:, None] * u, zero, dds[:, None] * u
        s, ds, dds = min_jerk_at(t / motion_T)  # goto
        ds, dds = ds / motion_T, dds / motion_T ** 2
        d = self.p1 - self.p0
        rot = log_so3(self.R1 @ self.R0.T)
        return self.p0 + s[:, None] * d, ds[:, None] * d, ds[:, None] * rot, dds[:, None] * d

    def joint_reference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, qd_d, qdd_d) for joint-space segments and the baseline controller."""
        if self.spec.kind == "joint_goto":
            T = self.duration - self.spec.settle_s
            s, ds, dds = min_jerk(t / T if T > 0 else 1.0)
            d = self.q1 - self.q0
            return self.q0 + s * d, (ds / T) * d if T > 0 else 0 * d, (dds / T ** 2) * d if T > 0 else 0 * d
        ts, qs, qds = self.joint_plan
        i = int(np.clip(np.searchsorted(ts, t) - 1, 0, len(ts) - 2))
        a = (t - ts[i]) / (ts[i + 1] - ts[i])
        a = min(max(a, 0.0), 1.0)
        return qs[i] + a * (qs[i + 1] - qs[i]), qds[i] + a * (qds[i + 1] - qds[i]), np.zeros_like(qs[i])


@dataclass(frozen=True)
class Limits:
    max_speed: float
    max_angular_speed: float
    max_acceleration: float
    max_force_N: float
    max_approach_speed_m_s: float
    workspace_radius: float
    min_z: float
    shoulder: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    force_sensing: bool = False  # a wrist F/T sensor sampling at every SYNC, in the controller's model
    named_q: dict[str, np.ndarray] = field(default_factory=dict)  # the robot's named configurations
    max_moment_Nm: float = 5.0


def rpy_matrix(rpy_deg) -> np.ndarray:
    r, p, y = np.deg2rad(rpy_deg)
    return exp_so3(np.array([0, 0, y])) @ exp_so3(np.array([0, p, 0])) @ exp_so3(np.array([r, 0, 0]))


def _unit(v, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    if n < 1e-9:
        raise TaskRejected(f"{what}: must be a non-zero vector")
    return v / n


def plan(spec: TaskSpec, index: int, p0: np.ndarray, R0: np.ndarray, q0: np.ndarray, limits: Limits,
         ik=None, servo_period_s: float = 0.001, previous: Segment | None = None) -> Segment:
    """Plan ``spec`` from the pose (p0, R0) / configuration q0 (the end of ``previous``, if any);
    validate it; raise TaskRejected."""
    name = spec.name or f"{spec.kind}{index}"
    where = f"task {index} ({name})"
    k = spec.kind
    p0 = np.asarray(p0, float)
    seg = Segment(spec, index, 0.0, p0, R0, p0, R0, q0=np.asarray(q0, float))
    if (spec.align or spec.comply or spec.free_axis is not None or spec.moment_Nm is not None
            or spec.frame_rpy_deg is not None) and k != "force":
        raise TaskRejected(f"{where}: align, comply, free_axis, moment_Nm and frame_rpy_deg are for force tasks (a flat tool face "
                           "pressed on a surface; an insertion)")
    if k == "hold":
        if spec.duration_s <= 0:
            raise TaskRejected(f"{where}: hold needs duration_s > 0")
        seg.duration = spec.duration_s
    elif k in ("goto", "line"):
        if spec.position_m is not None and spec.offset_m is not None:
            raise TaskRejected(f"{where}: give position_m or offset_m, not both")
        target = np.asarray(spec.position_m, float) if spec.position_m is not None else \
            p0 + np.asarray(spec.offset_m if spec.offset_m is not None else (0, 0, 0), float)
        R1 = R0
        if spec.rpy_deg is not None:
            R1 = rpy_matrix(spec.rpy_deg)
        elif spec.rotate_deg is not None:
            R1 = exp_so3(np.deg2rad(spec.rotate_deg)) @ R0
        if k == "line" and (spec.rpy_deg is not None or spec.rotate_deg is not None):
            raise TaskRejected(f"{where}: a line keeps its orientation; use goto to rotate")
        seg.p1, seg.R1 = target, R1
        if k == "goto":
            if spec.duration_s <= 0:
                raise TaskRejected(f"{where}: goto needs duration_s > 0")
            seg.duration = spec.duration_s + spec.settle_s
        else:
            L = float(np.linalg.norm(target - p0))
            if L <= 0:
                raise TaskRejected(f"{where}: a line needs a target different from its start")
            seg._profile = trapezoid_for(L, spec.duration_s, spec.speed_m_s, spec.ramp_s)
            seg.duration = seg._profile.duration + spec.settle_s
    elif k == "circle":
        n = _unit(spec.normal, f"{where}: normal")
        cdir = np.asarray(spec.center_direction, float)
        cdir = cdir - (cdir @ n) * n
        u = _unit(cdir, f"{where}: center_direction (in the circle's plane)")
        if spec.radius_m <= 0 or spec.period_s <= 0 or spec.revolutions <= 0:
            raise TaskRejected(f"{where}: radius_m, period_s and revolutions must be > 0")
        # angle 0 is the start point: p = centre - r (cos th u + sin th v)
        seg._circle = {"center": p0 + spec.radius_m * u, "u": u, "v": np.cross(n, u), "r": spec.radius_m}
        omega = 2 * math.pi / spec.period_s
        total = 2 * math.pi * spec.revolutions
        ramp = spec.ramp_s or spec.period_s / 4
        seg._profile = SmoothTrapezoid(total, omega, ramp)
        seg.duration = seg._profile.duration + spec.settle_s
    elif k == "force":
        _plan_force(seg, where, limits, previous)
    elif k == "identify_payload":
        _plan_identify(seg, where, limits, ik, servo_period_s)
    elif k == "joint_goto":
        if spec.null_space is not None:
            raise TaskRejected(f"{where}: a joint_goto has no null space (it controls every joint)")
        if spec.q_rad is None and spec.q_deg is None:
            raise TaskRejected(f"{where}: joint_goto needs q_rad or q_deg")
        q1 = np.asarray(spec.q_rad if spec.q_rad is not None else np.deg2rad(spec.q_deg), float)
        if q1.size != q0.size:
            raise TaskRejected(f"{where}: q has {q1.size} values, the arm has {q0.size} joints")
        margin = 0.02
        bad = np.where((q1 < limits.q_min + margin) | (q1 > limits.q_max - margin))[0]
        if bad.size:
            j = int(bad[0])
            raise TaskRejected(f"{where}: joint {j + 1} target {math.degrees(q1[j]):.1f} deg is outside its limits "
                               f"[{math.degrees(limits.q_min[j]):.1f}, {math.degrees(limits.q_max[j]):.1f}] deg")
        if spec.duration_s <= 0:
            raise TaskRejected(f"{where}: joint_goto needs duration_s > 0")
        seg.q1 = q1
        seg.duration = spec.duration_s + spec.settle_s
        if ik is not None:
            seg.p1, seg.R1 = ik.forward(q1)
        _validate_joint_speed(seg, where, limits)
        return seg
    _validate_cartesian(seg, where, limits, servo_period_s)
    if spec.null_space is not None:
        if spec.controller == "joint_pd":
            raise TaskRejected(f"{where}: null_space is for operational space tasks (controller = 'opspace')")
        seg.null_space = plan_null_space(spec.null_space, f"{where}: null_space", limits, q0.size)
    if spec.controller == "joint_pd":
        if ik is None:
            raise TaskRejected(f"{where}: the joint_pd baseline needs a kinematic model to plan joint references")
        seg.joint_plan = ik.plan(seg, q0)
    return seg


def posture_of(ns: NullSpaceSpec, named_q: dict[str, np.ndarray], where: str = "null_space") -> np.ndarray | None:
    """The posture a null-space task asks for, in radians (None: no posture)."""
    if isinstance(ns.posture, str) and ns.posture:
        if ns.posture not in named_q:
            raise TaskRejected(f"{where}.posture = {ns.posture!r}: not a named configuration of the robot; "
                               f"known: {sorted(named_q)}")
        return np.asarray(named_q[ns.posture], float)
    if not isinstance(ns.posture, str):
        return np.asarray(ns.posture, float)
    return np.deg2rad(np.asarray(ns.posture_deg, float)) if ns.posture_deg is not None else None


def plan_null_space(ns: NullSpaceSpec, where: str, limits: Limits, n: int) -> NullSpacePlan:
    """``ns`` resolved against the robot (TaskRejected naming the field)."""
    for name in ("kp_posture", "kp_limits", "kp_singularity"):
        if getattr(ns, name) < 0:
            raise TaskRejected(f"{where}.{name} = {getattr(ns, name)}: must be >= 0")
    if not ns.max_accel_rad_s2 > 0:
        raise TaskRejected(f"{where}.max_accel_rad_s2 = {ns.max_accel_rad_s2}: must be > 0")
    if ns.posture != "" and ns.posture_deg is not None:
        raise TaskRejected(f"{where}: give posture or posture_deg, not both")
    q_p = posture_of(ns, limits.named_q, where)
    if q_p is not None:
        if q_p.size != n:
            raise TaskRejected(f"{where}.posture: {q_p.size} values, the arm has {n} joints")
        out = np.where((q_p < limits.q_min) | (q_p > limits.q_max))[0]
        if out.size:
            j = int(out[0])
            raise TaskRejected(f"{where}.posture: joint {j + 1} at {math.degrees(q_p[j]):.1f} deg is outside its limits "
                               f"[{math.degrees(limits.q_min[j]):.1f}, {math.degrees(limits.q_max[j]):.1f}] deg")
    margin = math.radians(ns.limit_margin_deg)
    half = float(np.min(limits.q_max - limits.q_min)) / 2
    if not 0.0 <= margin < half:
        raise TaskRejected(f"{where}.limit_margin_deg = {ns.limit_margin_deg}: allowed from 0 to below half the "
                           f"narrowest joint range ({math.degrees(half):.1f} deg)")
    if (q_p is None or ns.kp_posture == 0) and ns.kp_limits == 0 and ns.kp_singularity == 0:
        raise TaskRejected(f"{where}: no term - give a posture (with kp_posture > 0), kp_limits > 0 or "
                           "kp_singularity > 0")
    return NullSpacePlan(q_p if ns.kp_posture > 0 else None, ns.kp_posture, limits.q_min + margin,
                         limits.q_max - margin, ns.kp_limits, ns.kp_singularity, ns.max_accel_rad_s2)


def _plan_identify(seg: Segment, where: str, limits: Limits, ik, servo_period_s: float) -> None:
    """The orientations a payload identification visits: from the start, the tool tilted by
    tilt_deg about world x (both ways) and world y (both ways), each turn taken from where the
    last one ended and kept only if the arm can make it (the planner's differential IK along it
    stays inside the joint limits and away from singular configurations), then back to the start.
    It needs a tilt about each axis: gravity then turns in all three of the sensor's axes, and
    the mass, the centre of mass and the sensor's six offsets are all observable (PayloadEstimator,
    core/include/opspace/servo_law.hpp)."""
    spec = seg.spec
    if not limits.force_sensing:
        raise TaskRejected(f"{where}: identify_payload needs the wrist F/T sensor sampling at every SYNC "
                           "(TPDO1 transmission type 1) and its frame in the controller's model; this servo has not")
    if not 10.0 <= spec.tilt_deg <= 60.0:
        raise TaskRejected(f"{where}: tilt_deg = {spec.tilt_deg}; allowed from 10 (gravity must turn in the "
                           "sensor's axes for the centre of mass to show) to 60 deg")
    if not spec.move_s > 0 or not 0.0 < spec.measure_s <= spec.dwell_s:
        raise TaskRejected(f"{where}: needs move_s > 0 and 0 < measure_s <= dwell_s (the last measure_s of each "
                           "stay is measured)")
    if spec.space != "pose" or spec.controller != "opspace":
        raise TaskRejected(f"{where}: identify_payload is a 6-D operational space task")
    if ik is None:
        raise TaskRejected(f"{where}: identify_payload needs the kinematic model to choose its orientations")
    tilt = math.radians(spec.tilt_deg)
    R, q = seg.R0, seg.q0
    poses, axes = [seg.R0], []
    for axis in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)):
        target = exp_so3(tilt * np.asarray(axis, float)) @ seg.R0
        q_end = _turn_feasible(seg.p0, R, target, q, spec.move_s, limits, ik, servo_period_s)
        if q_end is not None:
            poses.append(target)
            axes.append(axis)
            R, q = target, q_end
    if not any(a[0] for a in axes) or not any(a[1] for a in axes) or \
            _turn_feasible(seg.p0, R, seg.R0, q, spec.move_s, limits, ik, servo_period_s) is None:
        raise TaskRejected(f"{where}: from this pose the arm cannot tilt the tool {spec.tilt_deg} deg about both "
                           f"world x and y and come back (tilts it can make: {axes}); a smaller tilt_deg or "
                           "another pose")
    seg.poses = poses + [seg.R0]
    seg.duration = spec.dwell_s + (len(seg.poses) - 1) * (spec.move_s + spec.dwell_s)


def _turn_feasible(p: np.ndarray, R0: np.ndarray, R1: np.ndarray, q0: np.ndarray, move_s: float, limits: Limits, ik,
                   servo_period_s: float) -> np.ndarray | None:
    """The configuration a turn from R0 to R1 about the point p ends in, or None if the planner's
    IK along it leaves the joint limits (less 5 deg) or nears a singular configuration (the
    Jacobian's smallest singular value under 2 % of its largest)."""
    turn = TaskSpec("goto", duration_s=move_s, rotate_deg=tuple(np.degrees(log_so3(R1 @ R0.T))))
    try:
        seg = plan(turn, 0, p, R0, q0, limits, None, servo_period_s)
    except TaskRejected:
        return None
    _, qs, _ = ik.plan(seg, q0)
    margin = math.radians(5.0)
    if ((qs < limits.q_min + margin) | (qs > limits.q_max - margin)).any():
        return None
    for q in qs[:: max(1, len(qs) // 50)]:
        sv = np.linalg.svd(ik.mq.kinematics(q)[2], compute_uv=False)
        if sv[-1] < 0.02 * sv[0]:
            return None
    return qs[-1]


def _plan_force(seg: Segment, where: str, limits: Limits, previous: Segment | None) -> None:
    spec = seg.spec
    if spec.force_N is None:
        raise TaskRejected(f"{where}: a force task needs force_N (the force the tool applies, world axes, N)")
    if not limits.force_sensing:
        raise TaskRejected(f"{where}: a force task needs the wrist F/T sensor sampling at every SYNC (TPDO1 "
                           "transmission type 1) and its frame in the controller's model; this servo has not")
    mag = float(np.linalg.norm(spec.force_N))
    if not 0.0 < mag <= limits.max_force_N:
        raise TaskRejected(f"{where}: force_N magnitude {mag:.1f} N; allowed above 0 and up to {limits.max_force_N} N")
    if not 0.0 < spec.approach_speed_m_s <= limits.max_approach_speed_m_s:
        raise TaskRejected(f"{where}: approach_speed_m_s {spec.approach_speed_m_s}; allowed above 0 and up to "
                           f"{limits.max_approach_speed_m_s} m/s")
    if not 0.0 < spec.contact_N < mag:
        raise TaskRejected(f"{where}: contact_N {spec.contact_N}; allowed above 0 and below the force ({mag:.1f} N)")
    if spec.force_ramp_s < 0:
        raise TaskRejected(f"{where}: force_ramp_s must be >= 0")
    if not 0.0 < spec.approach_limit_m <= 0.2:
        raise TaskRejected(f"{where}: approach_limit_m {spec.approach_limit_m}; allowed above 0 and up to 0.2 m")
    if spec.controller != "opspace":
        raise TaskRejected(f"{where}: a force task is an operational space task (controller = 'opspace')")
    if spec.space == "position" and (spec.align or spec.moment_Nm is not None):
        raise TaskRejected(f"{where}: the 3-D position task (space = 'position') does not control the orientation, "
                           "so it cannot align or apply a moment")
    if spec.rpy_deg is not None or spec.rotate_deg is not None:
        raise TaskRejected(f"{where}: a force task keeps its orientation; use goto to rotate")
    f, m_d, axis = force_vectors_W(spec, seg.R0)
    n = f / mag
    if axis is not None:
        if spec.comply:
            raise TaskRejected(f"{where}: give comply (both translations across the force free) or free_axis (one), "
                               "not both")
        if abs(float(axis @ n)) > 1e-6:
            raise TaskRejected(f"{where}: free_axis is {math.degrees(math.acos(min(1.0, abs(float(axis @ n))))):.1f} "
                               "deg from the force direction; it must be across it (90 deg)")
    if m_d is not None:
        if not spec.align:
            raise TaskRejected(f"{where}: moment_Nm needs align = true (the moments across the force are then "
                               "torque-controlled)")
        if abs(float(m_d @ n)) > 1e-6 * max(1.0, float(np.linalg.norm(m_d))):
            raise TaskRejected(f"{where}: moment_Nm has {float(m_d @ n):.3f} N m about the force direction; only the "
                               "moments about the axes across it are controlled (the rotation about it is held)")
        if float(np.linalg.norm(m_d)) > limits.max_moment_Nm:
            raise TaskRejected(f"{where}: moment_Nm magnitude {float(np.linalg.norm(m_d)):.2f} N m; allowed up to "
                               f"{limits.max_moment_Nm} N m (servo.max_moment_Nm)")
    seg.force = ForceSpec(f, spec.approach_speed_m_s, spec.force_ramp_s, spec.contact_N, spec.approach_limit_m,
                          spec.align, spec.comply, axis, m_d)
    _validate_point(seg.p0 + spec.approach_limit_m * n, f"{where}: the farthest the approach may go,", limits)
    if spec.position_m is None and spec.offset_m is None:
        if spec.duration_s <= 0:
            raise TaskRejected(f"{where}: a force task without motion needs duration_s > 0")
        seg.duration = spec.duration_s
        return
    if spec.position_m is not None and spec.offset_m is not None:
        raise TaskRejected(f"{where}: give position_m or offset_m, not both")
    d = np.asarray(spec.position_m, float) - seg.p0 if spec.position_m is not None else np.asarray(spec.offset_m, float)
    along = float(d @ n)
    if abs(along) > 1e-3:
        raise TaskRejected(f"{where}: the motion has {1e3 * along:.1f} mm along the force direction; a force task "
                           "moves only across it (the force decides where the tool is along it)")
    d = d - along * n
    if seg.force.free_axis_W is not None and abs(float(d @ seg.force.free_axis_W)) > 1e-3:
        raise TaskRejected(f"{where}: the motion has {1e3 * float(d @ seg.force.free_axis_W):.1f} mm along the free "
                           "axis; that translation is the contact's to decide (move across both)")
    if spec.comply:
        raise TaskRejected(f"{where}: a complying force task does not move (its translations across the force "
                           "are free); give it a duration_s")
    if previous is None or previous.force is None or not np.allclose(previous.force.n, n, atol=1e-6):
        raise TaskRejected(f"{where}: a force task that moves must follow a force task along the same direction "
                           "(one without motion, that makes the contact first)")
    if previous.force.complies:
        raise TaskRejected(f"{where}: a force task that moves cannot follow a complying one (where the compliance "
                           "left the tool across the force is known only then)")
    L = float(np.linalg.norm(d))
    if L <= 0:
        raise TaskRejected(f"{where}: a moving force task needs a target different from its start")
    seg.p1 = seg.p0 + d
    seg._profile = trapezoid_for(L, spec.duration_s, spec.speed_m_s, spec.ramp_s)
    seg.duration = seg._profile.duration + spec.settle_s


def force_vectors_W(spec: TaskSpec, R0: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A force task's ``force_N``, ``moment_Nm`` and unit ``free_axis`` in world axes: as given
    (``frame = "world"``) or in the tool's axes at the task's start, ``R0`` (``frame = "tool"``),
    either turned by ``frame_rpy_deg`` (the paper's S_f = S_r, a rotation of the frame)."""
    S = R0 if spec.frame == "tool" else np.eye(3)
    if spec.frame_rpy_deg is not None:
        S = S @ rpy_matrix(spec.frame_rpy_deg)
    m_d = S @ np.asarray(spec.moment_Nm, float) if spec.moment_Nm is not None else None
    axis = _unit(S @ np.asarray(spec.free_axis, float), "free_axis") if spec.free_axis is not None else None
    return S @ np.asarray(spec.force_N, float), m_d, axis


def _validate_point(p: np.ndarray, what: str, limits: Limits) -> None:
    rel = p - limits.shoulder
    if np.linalg.norm(rel) > limits.workspace_radius:
        raise TaskRejected(f"{what} {np.round(p, 3).tolist()} is {np.linalg.norm(rel):.3f} m from the shoulder; "
                           f"the workspace radius is {limits.workspace_radius} m")
    if p[2] < limits.min_z:
        raise TaskRejected(f"{what} z = {p[2]:.3f} m is below the floor limit {limits.min_z} m")


def rebase_joint_goto(seg: Segment, q_now: np.ndarray, limits: Limits) -> None:
    """A joint_goto about to start: from the arm's configuration, not the plan's estimate of it
    (re-validated; TaskRejected if the motion from there is too fast)."""
    seg.q0 = np.asarray(q_now, float).copy()
    _validate_joint_speed(seg, f"task {seg.index} ({seg.name}) from the arm's configuration", limits)


def _validate_joint_speed(seg: Segment, where: str, limits: Limits) -> None:
    T = seg.duration - seg.spec.settle_s
    peak = np.abs(seg.q1 - seg.q0).max() * 1.875 / T  # min-jerk peak speed factor
    if peak > 3.0:
        raise TaskRejected(f"{where}: peak joint speed {peak:.2f} rad/s exceeds 3.0 rad/s; make duration_s longer")


def _validate_cartesian(seg: Segment, where: str, limits: Limits, dt: float) -> None:
    motion = max(seg.duration - seg.spec.settle_s, 0.0)
    times = np.linspace(0.0, motion, max(2, int(motion / 0.02) + 1))
    p, v, w, a = seg.motion_at(times)
    outside = (np.linalg.norm(p - limits.shoulder, axis=1) > limits.workspace_radius) | (p[:, 2] < limits.min_z)
    if outside.any():
        i = int(np.argmax(outside))  # the first point out, as it would be met
        _validate_point(p[i], f"{where}: point at t = {times[i]:.2f} s", limits)
    vmax, wmax, amax = (float(np.linalg.norm(x, axis=1).max()) for x in (v, w, a))
    if vmax > limits.max_speed:
        raise TaskRejected(f"{where}: peak speed {vmax:.3f} m/s exceeds {limits.max_speed} m/s; slow it down")
    if wmax > limits.max_angular_speed:
        raise TaskRejected(f"{where}: peak angular speed {wmax:.3f} rad/s exceeds {limits.max_angular_speed} rad/s")
    if amax > limits.max_acceleration:
        raise TaskRejected(f"{where}: peak acceleration {amax:.2f} m/s^2 exceeds {limits.max_acceleration} m/s^2")


def plan_all(specs: tuple[TaskSpec, ...], p0: np.ndarray, R0: np.ndarray, q0: np.ndarray, limits: Limits,
             ik=None, servo_period_s: float = 0.001) -> list[Segment]:
    """Plan a whole sequence; each segment starts at the previous one's desired end."""
    out: list[Segment] = []
    p, R, q = p0, R0, q0
    since_q = 0  # out[since_q:] are Cartesian segments after the configuration q
    for i, spec in enumerate(specs):
        if spec.kind == "joint_goto" and ik is not None:
            for s in out[since_q:]:  # where the Cartesian segments before it leave the arm
                q = ik.plan(s, q)[1][-1]
        seg = plan(spec, i, p, R, q, limits, ik, servo_period_s, out[-1] if out else None)
        out.append(seg)
        p, R = seg.p1, seg.R1
        if seg.q1 is not None:
            q, since_q = seg.q1, i + 1
        elif seg.joint_plan is not None:
            q, since_q = seg.joint_plan[1][-1], i + 1
    return out


__all__ = ["Acceptance", "Limits", "NullSpacePlan", "NullSpaceSpec", "Scenario", "Segment", "TaskRejected", "TaskSpec", "load_scenario", "parse_task",
           "plan", "plan_all", "plan_null_space", "posture_of", "rebase_joint_goto", "replace"]
