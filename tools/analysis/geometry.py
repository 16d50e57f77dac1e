"""Geometry of the available-acceleration sets (pure numpy, no model).

``D = M [-1, 1]^n`` for an ``m x n`` matrix ``M`` (n >= m, rank m) is a zonotope: a
parallelepiped when ``n = m`` (the non-redundant arm), a zonotope with more facets when ``n > m``
(the redundant case). Its support function is ``h(u) = sum_j |u . M_j|``, and, being centrally
symmetric about the origin, the largest ball inscribed in it is centred at the origin with radius
``min_u h(u)`` over unit ``u``, a minimum attained at a facet normal. Every facet is parallel to
m - 1 linearly independent generators, so the radius is computed exactly by enumerating those
subsets (:func:`inscribed_radius`); :func:`brute_force_radius` searches directions instead and
is the independent check.
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def _facet_normals(M: np.ndarray) -> np.ndarray:
    """Unit normals (rows) of the facets of ``M [-1, 1]^n``, one per independent (m-1)-subset."""
    m, n = M.shape
    if m == 1:
        return np.ones((1, 1))
    if m == 2:
        u = np.stack([-M[1], M[0]], axis=1)
    elif m == 3:
        pairs = np.array(list(itertools.combinations(range(n), 2)))
        u = np.cross(M[:, pairs[:, 0]].T, M[:, pairs[:, 1]].T)
    else:
        rows = []
        for subset in itertools.combinations(range(n), m - 1):
            U, s, _ = np.linalg.svd(M[:, subset], full_matrices=True)
            if s[-1] > 1e-12 * max(s[0], 1e-300):
                rows.append(U[:, -1])
        u = np.array(rows) if rows else np.zeros((0, m))
    norms = np.linalg.norm(u, axis=1)
    scale = max(np.abs(M).max(), 1e-300)
    keep = norms > 1e-12 * scale ** (m - 1)
    return u[keep] / norms[keep, None]


def inscribed_radius(M: np.ndarray) -> float:
    """Radius of the largest ball inscribed in ``M [-1, 1]^n`` (0 when M loses rank)."""
    M = np.asarray(M, dtype=float)
    if np.linalg.matrix_rank(M) < M.shape[0]:
        return 0.0
    normals = _facet_normals(M)
    return float(np.abs(normals @ M).sum(axis=1).min())


def brute_force_radius(M: np.ndarray, directions: int = 20000, seed: int = 0, refine: int = 8) -> float:
    """``min_u h(u)`` over many unit directions, then a Nelder-Mead descent from the ``refine``
    best of them: an upper bound on the radius that never looks at a facet."""
    M = np.asarray(M, dtype=float)
    m = M.shape[0]
    if m == 2:
        t = np.linspace(0.0, math.pi, directions, endpoint=False)
        u = np.stack([np.cos(t), np.sin(t)], axis=1)
    else:
        u = np.random.default_rng(seed).normal(size=(directions, m))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
    h = np.abs(u @ M).sum(axis=1)
    best = float(h.min())
    if refine:
        from scipy.optimize import minimize

        def support(x: np.ndarray) -> float:
            return float(np.abs(x @ M).sum() / np.linalg.norm(x))

        for k in np.argsort(h)[:refine]:
            sol = minimize(support, u[k], method="Nelder-Mead", options={"xatol": 1e-12, "fatol": 1e-14,
                                                                       "maxiter": 4000 * m})
            best = min(best, float(sol.fun))
    return best


def zonogon_vertices(M: np.ndarray) -> np.ndarray:
    """Vertices, counter-clockwise, of the planar zonotope ``M [-1, 1]^n`` (M is 2 x n)."""
    G = np.asarray(M, dtype=float).T.copy()
    G = G[np.linalg.norm(G, axis=1) > 0]
    G[(G[:, 1] < 0) | ((G[:, 1] == 0) & (G[:, 0] < 0))] *= -1  # all generators in the upper half plane
    G = G[np.argsort(np.arctan2(G[:, 1], G[:, 0]))]
    start = -G.sum(axis=0)
    walk = np.vstack([G, -G])
    return start + np.vstack([np.zeros(2), np.cumsum(2 * walk, axis=0)[:-1]])


def norm_and_condition(M: np.ndarray) -> tuple[float, float]:
    """``(||M||, kappa(M))``: largest singular value and its ratio to the smallest (sec. 9)."""
    s = np.linalg.svd(np.asarray(M, dtype=float), compute_uv=False)
    return float(s[0]), float(s[0] / s[-1]) if s[-1] > 0 else math.inf


def isotropic_force(J: np.ndarray, gamma: np.ndarray) -> float:
    """Radius of the largest ball of end-effector forces ``F`` the joints can apply statically,
    eq. 35 read as the set ``{F : |(J^T F)_i| <= gamma_i}`` (``J``: m x n, the task's rows;
    ``gamma``: each joint's torque amplitude left after gravity, eq. 40): for a square J exactly
    ``J^-T (Gamma - g)`` over the torque box, for a redundant arm the forces every joint can hold.
    The set is the intersection of the slabs ``|J_i . F| <= gamma_i`` (``J_i`` joint i's column),
    so the radius is ``min_i gamma_i / |J_i|`` over the joints that feel a force at all."""
    J, gamma = np.asarray(J, dtype=float), np.asarray(gamma, dtype=float)
    norms = np.linalg.norm(J, axis=0)
    felt = norms > 1e-12 * max(1.0, float(norms.max(initial=0.0)))
    return float(np.min(gamma[felt] / norms[felt])) if felt.any() else math.inf


def yoshikawa_measure(E: np.ndarray) -> float:
    """Yoshikawa's dynamic manipulability ``sqrt(det(E E^T))`` with ``E = J A^-1``."""
    return float(math.sqrt(max(np.linalg.det(E @ E.T), 0.0)))
