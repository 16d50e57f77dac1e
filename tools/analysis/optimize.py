"""The design optimization of eq. 50-51 for the two-link arm, under sec. 10's kinds of constraint.

Design parameters ``eta = (l1, l2, r1/l1, r2/l2, F01, F02)``; the masses and inertias follow from
them through a scaling model. The paper defers its constraint functions to [Khatib and Burdick
1985]; this model is reconstructed from the two published designs and says so:

* link masses scale as ``l^(5/3)`` (a solid cylinder whose radius is sized by the bending stress
  of a tip load, ``rho ~ (f_max l / zeta)^(1/3)``, so ``m ~ rho^2 l ~ l^(5/3)``), from the initial
  design: it predicts the optimized design's m1 = 16.93 kg (paper 16.92) and m2 = 6.55 (6.09);
* inertia about the COM = the cylinder's ``m l^2 / 12`` plus an actuator term proportional to the
  joint's peak torque, ``k_i F0_i``, with ``k_i`` from the initial design (k1 = 2.68e-3,
  k2 = 2.33e-3 kg m^2 / N m): it predicts I1 = 2.15 (paper 1.93) and I2 = 0.39 (0.39);
* the torques at the maximum operating velocity are 70 % of the peak (sec. 10);
* equality constraint (u): ``l1 + l2 = l_max = 1.0 m``; bounds: ``l_i in [0.3, 0.7] m``, the COM
  in the middle third of its link, peak torques in [50, 1000] N m; inequality (v): the total
  peak torque at most the paper's optimized design's (742 N m, "only 6.0 % higher" than the
  initial 700 N m).

The cost is eq. 51 averaged over the workspace with the Cartesian measure (eq. 50 with w = 1):
``1/||E0|| + alpha0 kappa(E0) + wv (1/||Ev|| + alphav kappa(Ev))``, minimized by SLSQP
(scipy) in scaled variables, on a coarse grid; the result is re-evaluated on the fine grid.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.optimize import minimize

from tools.analysis import twolink as tl
from tools.analysis.paper import averages
from tools.analysis.workspace import survey


@dataclass(frozen=True)
class ScalingModel:
    reference: tl.TwoLinkDesign = tl.INITIAL
    l_max_m: float = 1.0
    l_bounds_m: tuple[float, float] = (0.3, 0.7)
    com_fraction: tuple[float, float] = (1.0 / 3.0, 2.0 / 3.0)
    peak_bounds_Nm: tuple[float, float] = (50.0, 1000.0)
    torque_budget_Nm: float = 742.0
    mass_exponent: float = 5.0 / 3.0
    at_speed: float = 0.7

    def actuator_inertia_per_Nm(self) -> np.ndarray:
        r = self.reference
        return np.array([(r.I_kgm2[i] - r.m_kg[i] * r.l_m[i] ** 2 / 12.0) / r.peak_Nm[i] for i in range(2)])

    def design(self, eta: np.ndarray) -> tl.TwoLinkDesign:
        l1, l2, f1, f2, F1, F2 = (float(v) for v in eta)
        r = self.reference
        k = self.actuator_inertia_per_Nm()
        l, F = (l1, l2), (F1, F2)
        m = tuple(r.m_kg[i] * (l[i] / r.l_m[i]) ** self.mass_exponent for i in range(2))
        inertia = tuple(m[i] * l[i] ** 2 / 12.0 + k[i] * F[i] for i in range(2))
        return tl.TwoLinkDesign(l, m, (f1 * l1, f2 * l2), inertia, F, (self.at_speed * F1, self.at_speed * F2))

    def eta_of(self, d: tl.TwoLinkDesign) -> np.ndarray:
        return np.array([d.l_m[0], d.l_m[1], d.r_m[0] / d.l_m[0], d.r_m[1] / d.l_m[1], d.peak_Nm[0], d.peak_Nm[1]])

    def bounds(self) -> list[tuple[float, float]]:
        return [self.l_bounds_m] * 2 + [self.com_fraction] * 2 + [self.peak_bounds_Nm] * 2


@dataclass(frozen=True)
class CostWeights:
    alpha0: float = 0.01  # isotropy vs magnitude at zero velocity (kappa ~ 1-10, 1/||E0|| ~ 0.01 s^2/m)
    alphav: float = 0.01
    wv: float = 1.0  # importance of the high-velocity performance


Objective = Literal["eq51", "isotropic"]


def cost(d: tl.TwoLinkDesign, weights: CostWeights, n1: int, n2: int, objective: Objective = "eq51"
         ) -> tuple[float, dict]:
    """eq. 50-51: the workspace average of C(q, eta) (``objective="eq51"``), or the reciprocal of
    the figures sec. 10 reports, ``1/a0-bar + wv/av-bar`` (``"isotropic"``); and the averages."""
    res = survey(tl.quantities(d), tl.actuators(d), tl.workspace(n1, n2), tl.TASK)
    a0, av = res.average("a0"), res.average("av")
    k0, kv = res.average("kappa0"), res.average("kappav")
    if objective == "eq51":
        inv0 = res.average_of(lambda p: 1.0 / p.norm0 if p.norm0 > 0 else np.inf)
        invv = res.average_of(lambda p: 1.0 / p.normv if p.normv > 0 else np.inf)
        c = inv0 + weights.alpha0 * k0 + weights.wv * (invv + weights.alphav * kv)
    else:
        c = 1.0 / max(a0, 1e-9) + weights.wv / max(av, 1e-9)
    return float(c), {"a0_bar": a0, "av_bar": av, "kappa0_bar": k0, "kappav_bar": kv}


# Deterministic starts besides the initial design, spread over the box (l1, COM fractions,
# torque split of the budget); the cost has kinks (min over facets, clamps), so SLSQP alone
# stops at the nearest local minimum.
STARTS = ((0.4, 0.5, 0.5, 0.7), (0.6, 0.4, 0.6, 0.8), (0.65, 0.5, 0.4, 0.9))


def optimize(model: ScalingModel = ScalingModel(), weights: CostWeights = CostWeights(), objective: Objective = "eq51",
             start: tl.TwoLinkDesign = tl.INITIAL, grid: tuple[int, int] = (16, 8),
             final_grid: tuple[int, int] = (96, 48), maxiter: int = 60, multistart: bool = True) -> dict:
    x_init = model.eta_of(start)
    scale = np.abs(x_init)
    starts = [x_init]
    if multistart:
        for l1, f1, f2, split in STARTS:
            budget = model.torque_budget_Nm
            starts.append(np.array([l1, model.l_max_m - l1, f1, f2, split * budget, (1 - split) * budget]))
    history: list[float] = []

    def f(x: np.ndarray) -> float:
        c, _ = cost(model.design(x * scale), weights, *grid, objective)
        history.append(c)
        return c

    cons = [{"type": "eq", "fun": lambda x: (x[0] * scale[0] + x[1] * scale[1]) - model.l_max_m},
            {"type": "ineq", "fun": lambda x: model.torque_budget_Nm - (x[4] * scale[4] + x[5] * scale[5])}]
    bounds = [(lo / s, hi / s) for (lo, hi), s in zip(model.bounds(), scale)]
    t0 = time.perf_counter()
    runs = []
    for x0 in starts:
        sol = minimize(f, x0 / scale, method="SLSQP", bounds=bounds, constraints=cons,
                       options={"maxiter": maxiter, "ftol": 1e-7, "eps": 1e-3})
        feasible = abs(cons[0]["fun"](sol.x)) < 1e-6 and cons[1]["fun"](sol.x) > -1e-6
        runs.append((sol.fun if feasible else np.inf, sol))
    best_cost, sol = min(runs, key=lambda r: r[0])
    found = model.design(sol.x * scale)
    seconds = time.perf_counter() - t0
    out = {"objective": objective, "start": start.to_dict(), "found": _rounded(found),
           "paper_optimized": tl.OPTIMIZED.to_dict(),
           "model_applied_to_paper_optimized": _rounded(model.design(model.eta_of(tl.OPTIMIZED))),
           "cost": {"start": cost(start, weights, *grid, objective)[0], "found": float(best_cost),
                    "paper_optimized_eta_in_model": cost(model.design(model.eta_of(tl.OPTIMIZED)), weights, *grid,
                                                         objective)[0],
                    "per_start": [float(c) for c, _ in runs]},
           "weights": vars(weights), "converged": bool(sol.success), "message": str(sol.message),
           "iterations": int(sol.nit), "evaluations": len(history), "seconds": round(seconds, 1),
           "grid": list(grid), "constraints": {"l1 + l2 (m)": round(sum(found.l_m), 4),
                                               "total peak torque (N m)": round(sum(found.peak_Nm), 1),
                                               "budget (N m)": model.torque_budget_Nm}}
    for label, d in (("start", start), ("found", found), ("paper_optimized", tl.OPTIMIZED),
                     ("paper_eta_in_model", model.design(model.eta_of(tl.OPTIMIZED)))):
        s = averages(d, *final_grid)
        out[f"{label}_averages"] = {"a0_bar": round(s["a0_bar"], 2), "av_bar": round(s["av_bar"], 2),
                                    "kappa0_bar": round(s["kappa0_bar"], 2)}
    return out


def _rounded(d: tl.TwoLinkDesign) -> dict:
    return {k: [round(x, 4) for x in v] if isinstance(v, list) else v for k, v in d.to_dict().items()}


def render(r: dict) -> str:
    f, p, s = r["found"], r["paper_optimized"], r["start"]
    rows = [("l (m)", "l_m"), ("m (kg)", "m_kg"), ("r (m)", "r_m"), ("I (kg m^2)", "I_kgm2"), ("peak (N m)", "peak_Nm")]
    lines = [f"design optimization, objective {r['objective']} (eq. 50, SLSQP from {len(r['cost']['per_start'])} "
             f"starts): {r['message']}; {r['evaluations']} cost evaluations, {r['seconds']} s", f"  {'':12} {'start':>18} {'found':>18} {'paper':>18}"]
    for label, key in rows:
        lines.append(f"  {label:12} {_pair(s[key]):>18} {_pair(f[key]):>18} {_pair(p[key]):>18}")
    for label in ("start", "found", "paper_optimized", "paper_eta_in_model"):
        a = r[f"{label}_averages"]
        lines.append(f"  {label:16} a0-bar {a['a0_bar']:6.2f}  av-bar {a['av_bar']:6.2f}  kappa0-bar {a['kappa0_bar']:5.2f}")
    c = r["cost"]
    lines.append(f"  cost {c['start']:.5f} -> {c['found']:.5f} (the paper's eta in this model: "
                 f"{c['paper_optimized_eta_in_model']:.5f}); constraints {r['constraints']}")
    return "\n".join(lines)


def _pair(v) -> str:
    return f"{v[0]:.3g}, {v[1]:.3g}"
