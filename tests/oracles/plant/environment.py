"""The contact environment: compliant planes the tool touches (pure functions).

Input: the tool's pose and twist in the world frame. Output: the wrench the environment exerts
on the tool, about the tool point, in world axes ``(f [N], tau [N m])``.

A plane with point ``p0`` and unit normal ``n`` (pointing into free space) pushes back on a
contact point ``p`` (velocity ``v``) that penetrates it by ``d = (p0 - p) . n > 0``:

    f_n = max(0, k d - c v.n) n                          (Hunt-Crossley style: it never pulls)
    f_t = -mu |f_n| v_t / max(|v_t|, 1 mm/s)              (regularised Coulomb friction)

The tool touches with its point alone (``face_radius_m = 0``: no moment about the tool point),
or with a flat round face in its x-y plane (``face_radius_m = r > 0``), modelled by four contact
points at ``r`` on the tool's +-x and +-y axes, each with a quarter of the plane's stiffness and
damping: pressed flush, the face is as stiff as the point; tilted by a small angle ``theta``
about a face axis with all four points in contact, it turns back with ``k r^2 theta / 2`` N m
(the moment a torque-controlled task aligns by, sec. 4 of the paper).

A plane may have a round hole at its point (a 45 deg chamfer around it, walls, a bottom): a
peg's tip meeting the chamfer is pushed up and towards the hole's axis, in the bore only the
walls and the bottom push (:func:`_hole_contacts`).

With no planes configured the arm moves in free space.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from plant_emulator.config import PlaneContact

_V_EPS = 1e-3


class ContactModel:
    """The planes and the tool's contact points, prepared once; :meth:`wrench_W` runs at every
    physics step (4 kHz), so it is plain float arithmetic: numpy's per-call overhead on 3-vectors
    made the face's four points cost 58 us a step (a quarter of a core in real time); this is ~4x
    less."""

    def __init__(self, planes: tuple[PlaneContact, ...], face_radius_m: float = 0.0) -> None:
        self.planes = []
        for plane in planes:
            n = np.asarray(plane.normal, dtype=float)
            n = n / np.linalg.norm(n)
            p0 = np.asarray(plane.point_m, dtype=float)
            hole = (tuple(p0.tolist()), plane.hole_radius_m, plane.hole_chamfer_m, plane.hole_depth_m) \
                if plane.hole_radius_m > 0 else None
            self.planes.append((float(p0 @ n), tuple(n.tolist()), plane.stiffness_N_m, plane.damping_Ns_m,
                                plane.friction, hole))
        r = face_radius_m
        # the face's points in the tool frame (+x, -x, +y, -y), or the tool point alone
        self.points_T = ((r, 0.0, 0.0), (-r, 0.0, 0.0), (0.0, r, 0.0), (0.0, -r, 0.0)) if r > 0.0 else ()
        self.share = 0.25 if r > 0.0 else 1.0
        self.face_reach_m = r  # the contact points' farthest distance from the tool point

    def clearance_m(self, p_W: np.ndarray) -> float:
        """A lower bound on how far every contact point (the tool point, or the face's points
        within its radius of it) is above every plane: none touches while it is positive. Nothing
        of a plane with a hole is solid above the plane (the chamfer, the walls and the bottom are
        all below it), so the plane's height bounds the hole's contacts too."""
        px, py, pz = p_W.tolist() if isinstance(p_W, np.ndarray) else p_W
        return min(((px * n[0] + py * n[1] + pz * n[2]) - offset for offset, n, *_ in self.planes),
                   default=math.inf) - self.face_reach_m

    def wrench_W(self, p_W: np.ndarray, v_W: np.ndarray, R_WT: np.ndarray | None = None,
                 w_W: np.ndarray | None = None) -> np.ndarray:
        """The environment's wrench on the tool about the tool point ``p_W`` (velocity ``v_W``),
        world axes; a face needs the tool's orientation ``R_WT`` and angular velocity ``w_W``."""
        return np.array(self.wrench(p_W.tolist(), v_W.tolist(), None if R_WT is None else R_WT.tolist(),
                                    None if w_W is None else w_W.tolist()))

    def wrench(self, p_W: Sequence[float], v_W: Sequence[float], R_WT: Sequence[Sequence[float]] | None = None,
               w_W: Sequence[float] | None = None) -> tuple[float, float, float, float, float, float]:
        """:meth:`wrench_W` from and to floats (the emulator's contact step, at every physics step)."""
        px, py, pz = p_W
        vx, vy, vz = v_W
        if self.points_T:
            R = R_WT
            wx, wy, wz = w_W
            arms = [(R[0][0] * a + R[0][1] * b, R[1][0] * a + R[1][1] * b, R[2][0] * a + R[2][1] * b)
                    for a, b, _ in self.points_T]  # tool point -> contact point, world axes (z_T = 0)
        else:
            wx = wy = wz = 0.0
            arms = [(0.0, 0.0, 0.0)]
        fx = fy = fz = mx = my = mz = 0.0
        share = self.share
        for offset, normal, k, c, mu, hole in self.planes:
            for ax, ay, az in arms:
                qx, qy, qz = px + ax, py + ay, pz + az
                if hole is None:
                    nx, ny, nz = normal
                    touches = ((offset - (qx * nx + qy * ny + qz * nz), nx, ny, nz),)
                else:
                    touches = _hole_contacts(hole, normal, qx, qy, qz)
                for depth, nx, ny, nz in touches:
                    if depth <= 0.0:
                        continue
                    # the point's velocity: v + w x arm
                    ux, uy, uz = vx + wy * az - wz * ay, vy + wz * ax - wx * az, vz + wx * ay - wy * ax
                    vn = ux * nx + uy * ny + uz * nz
                    fn = share * (k * depth - c * vn)
                    if fn <= 0.0:  # it never pulls
                        continue
                    tx, ty, tz = ux - vn * nx, uy - vn * ny, uz - vn * nz
                    scale = mu * fn / max(math.sqrt(tx * tx + ty * ty + tz * tz), _V_EPS)
                    gx, gy, gz = fn * nx - scale * tx, fn * ny - scale * ty, fn * nz - scale * tz
                    fx, fy, fz = fx + gx, fy + gy, fz + gz
                    mx, my, mz = mx + ay * gz - az * gy, my + az * gx - ax * gz, mz + ax * gy - ay * gx
        return fx, fy, fz, mx, my, mz


_SQRT_HALF = math.sqrt(0.5)


def _hole_contacts(hole: tuple, normal: tuple, qx: float, qy: float, qz: float) -> tuple:
    """The (depth, contact normal) pairs of a point against a plane with a chamfered round hole
    (none when it is in free space).

    In the hole's axisymmetric terms - ``h`` the height above the plane along its normal, ``rho``
    the distance from the hole's axis, ``c`` the hole's radius, ``w`` the chamfer's width - the
    solid is ``h < 0`` beyond the chamfer (``rho >= c + w``), below the chamfer's 45 deg cone
    ``h < rho - c - w`` over it, ``rho > c`` along the walls below it, and ``h < -(w + depth)`` at
    the bottom. A point inside is pushed out through the nearest of the top, the chamfer and the
    wall, and by the bottom as well when below it (the corner where a peg stands against the
    wall: penalty contact, the depths stay a fraction of a millimetre)."""
    (cx, cy, cz), c, w, depth = hole
    nx, ny, nz = normal
    rx, ry, rz = qx - cx, qy - cy, qz - cz
    h = rx * nx + ry * ny + rz * nz
    if h >= 0.0:
        return ()
    below = -(w + depth) - h  # under the bottom's level by this much
    floor = ((below, nx, ny, nz),) if below > 0.0 else ()
    sx, sy, sz = rx - h * nx, ry - h * ny, rz - h * nz  # radial, in the plane
    rho = math.sqrt(sx * sx + sy * sy + sz * sz)
    if rho < c:  # over the bore: only its bottom
        return floor
    inside = h < 0.0 if rho >= c + w else h < rho - c - w
    if not inside:  # over the chamfer, above its cone
        return ()
    ux, uy, uz = sx / rho, sy / rho, sz / rho  # away from the axis (rho >= c > 0)
    best, out = math.inf, (nx, ny, nz)
    if rho >= c + w:  # the plane's top
        best = -h
    if w > 0.0 and 0.0 <= (rho - c) + (h + w) <= 2.0 * w:  # the chamfer faces up and towards the axis
        d = (rho - c - w - h) * _SQRT_HALF
        if d < best:
            best, out = d, ((nx - ux) * _SQRT_HALF, (ny - uy) * _SQRT_HALF, (nz - uz) * _SQRT_HALF)
    if h <= -w and rho - c < best:  # the wall faces the axis
        best, out = rho - c, (-ux, -uy, -uz)
    if best == math.inf:  # inside, but nearest to an edge of the chamfer
        return floor
    return ((best, out[0], out[1], out[2]),) + floor


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross costs ~20 us a call; this is the hot path of every SYNC)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def sensor_wrench_S(wrench_tool_W: np.ndarray, R_WS: np.ndarray, p_WS: np.ndarray, p_WT: np.ndarray,
                    payload_weight_W: np.ndarray | None = None, p_W_payload: np.ndarray | None = None) -> np.ndarray:
    """The wrench the tool side exerts on the sensor, in sensor frame S, about its origin.

    Contact forces at the tool point (and a payload's weight at its centre of mass, if any) are
    carried through the rigid tool to the sensor."""
    f = wrench_tool_W[:3].copy()
    tau = wrench_tool_W[3:] + cross(p_WT - p_WS, wrench_tool_W[:3])
    if payload_weight_W is not None and p_W_payload is not None:
        f += payload_weight_W
        tau += cross(p_W_payload - p_WS, payload_weight_W)
    return np.concatenate([R_WS.T @ f, R_WS.T @ tau])
