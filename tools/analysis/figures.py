"""PNG figures in the style of the paper's Figures 2 and 3, and the PUMA 560 maps (matplotlib).

Two-link: for sample configurations over the workspace, the available-acceleration sets drawn
at the end-effector position they belong to, (a) D_a0 and (b) its largest inscribed circle at
zero velocity, (c) D_av and (d) its circle at the maximum operating velocity. Accelerations are
drawn to one scale (``SCALE_M_PER_M_S2`` metres of drawing per m/s^2) so the two designs compare.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # no pyplot: no global state, no display backend
from matplotlib.patches import Circle

from tools.analysis import twolink as tl
from tools.analysis.geometry import zonogon_vertices
from tools.analysis.performance import evaluate

SCALE_M_PER_M_S2 = 0.0012


def two_link_figure(name: str, design: tl.TwoLinkDesign, path: Path) -> Path:
    mq = tl.quantities(design)
    act = tl.actuators(design)
    fig = Figure(figsize=(10, 10))
    axes = fig.subplots(2, 2)
    reach = sum(design.l_m)
    samples = [(q1, q2) for q2 in np.radians([35, 70, 105, 140]) for q1 in np.radians(np.arange(-180, 180, 30))]
    for (q1, q2) in samples:
        q = np.array([q1, q2])
        p = evaluate(mq, q, act, tl.TASK)
        x, _, z = mq.kinematics(q)[0]
        for row, (M, r) in enumerate(((p.E0, p.a0), (p.Ev, p.av))):
            poly = zonogon_vertices(M) * SCALE_M_PER_M_S2 + [x, z]
            axes[row, 0].fill(poly[:, 0], poly[:, 1], alpha=0.25, color="tab:blue", lw=0.6, ec="tab:blue")
            axes[row, 1].add_patch(Circle((x, z), r * SCALE_M_PER_M_S2, color="tab:red", alpha=0.35))
    titles = ("(a) D_a0, zero velocity", "(b) isotropic a0, zero velocity",
              "(c) D_av, max. operating velocity", "(d) isotropic av, max. operating velocity")
    t = np.linspace(0, 2 * math.pi, 200)
    for ax, title in zip(axes.ravel(), titles):
        ax.plot(reach * np.cos(t), reach * np.sin(t), "k:", lw=0.8)
        ax.set_aspect("equal")
        ax.set_xlim(-1.3 * reach, 1.3 * reach)
        ax.set_ylim(-1.3 * reach, 1.3 * reach)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m), gravity -z")
    fig.suptitle(f"two-link arm, {name} design: l = {design.l_m} m, peak torques {design.peak_Nm} N m "
                 f"(drawn at {SCALE_M_PER_M_S2 * 1e3:.1f} mm per m/s^2)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def heatmap(values: np.ndarray, extent: tuple[float, float, float, float], title: str, path: Path,
            xlabel: str, ylabel: str, unit: str) -> Path:
    fig = Figure(figsize=(6, 5))
    ax = fig.subplots()
    im = ax.imshow(values.T, origin="lower", extent=extent, aspect="auto", cmap="viridis")
    fig.colorbar(im, ax=ax, label=unit)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path
