"""The contact environment: compliant planes the tool point touches (pure functions).

Input: the tool point's position and linear velocity in the world frame. Output: the wrench the
environment exerts on the tool, at the tool point, in world axes ``(f [N], tau [N m])``.

A plane with point ``p0`` and unit normal ``n`` (pointing into free space) pushes back when the
tool penetrates by ``d = (p0 - p) . n > 0``:

    f_n = max(0, k d - c v.n) n                          (Hunt-Crossley style: it never pulls)
    f_t = -mu |f_n| v_t / max(|v_t|, 1 mm/s)              (regularised Coulomb friction)

With no planes configured the arm moves in free space.
"""

from __future__ import annotations

import numpy as np

from plant_emulator.config import PlaneContact

_V_EPS = 1e-3


def contact_wrench_W(planes: tuple[PlaneContact, ...], p_W: np.ndarray, v_W: np.ndarray) -> np.ndarray:
    wrench = np.zeros(6)
    for plane in planes:
        n = np.asarray(plane.normal, dtype=float)
        n = n / np.linalg.norm(n)
        depth = float((np.asarray(plane.point_m) - p_W) @ n)
        if depth <= 0.0:
            continue
        vn = float(v_W @ n)
        fn = max(0.0, plane.stiffness_N_m * depth - plane.damping_Ns_m * vn)
        vt = v_W - vn * n
        speed = float(np.linalg.norm(vt))
        ft = -plane.friction * fn * vt / max(speed, _V_EPS)
        wrench[:3] += fn * n + ft
    return wrench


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
