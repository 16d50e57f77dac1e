"""Reproduce the sec. 10 table (a0-bar, av-bar of the initial and optimized two-link designs)
beside the paper's numbers, with the assumptions the paper leaves open and their sensitivity.

Baseline assumptions (each varied in :func:`sensitivity`):

* averaging measure: uniform over the Cartesian workspace (``mu = |det J|``), whose vanishing
  at the singular workspace boundary is the relaxation w(q) of eq. 50 (so w = 1);
* the captions' ``I_i`` is the inertia about the link's centre of mass;
* the worst-case velocity terms as eq. 46-47 state them: the centrifugal term C~[qd_max^2] at
  the maximum velocity of every joint with its sign, the Coriolis term as |B~|[qd_max qd_max];
* gravity (9.81 m/s^2) in the plane of motion; the published ``m_i, I_i`` are complete (they
  include the actuators), no payload. :func:`table` also gives the table with the elbow
  actuator's mass added (sec. 10 lists the actuators' masses ``m_ai`` among the design parameters
  beside the links' ``m_i``; ``twolink.with_elbow_actuator``).
"""

from __future__ import annotations

from dataclasses import replace

from tools.analysis import twolink as tl
from tools.analysis.workspace import survey

BASELINE = "Cartesian-uniform measure, I about the COM, eq. 46-47 velocity terms, gravity in the plane"
VARIANTS = {
    "joint-uniform measure, no relaxation": dict(measure="joint", singular_margin=0.0),
    "joint-uniform measure, w = 0 where sigma_min/sigma_max(J) < 0.1": dict(measure="joint", singular_margin=0.1),
    "joint-uniform measure, w = 0 where sigma_min/sigma_max(J) < 0.3": dict(measure="joint", singular_margin=0.3),
    "I_i about the joint axis instead of the COM": dict(inertia_about="joint"),
    "velocity terms: worst case over the whole box |qd_i| <= qd_max": dict(velocity_terms="box"),
    "no gravity (horizontal plane)": dict(gravity=False),
}


def averages(design: tl.TwoLinkDesign, n1: int = 96, n2: int = 48, measure: tl.Measure = "cartesian",
             singular_margin: float = 0.0, velocity_terms: str = "paper", gravity: bool = True,
             inertia_about: str | None = None) -> dict:
    if inertia_about is not None:
        design = replace(design, inertia_about=inertia_about)
    res = survey(tl.quantities(design, gravity), tl.actuators(design), tl.workspace(n1, n2, measure, singular_margin),
                 tl.TASK, velocity_terms)  # type: ignore[arg-type]
    return res.summary()


def _against_paper(name: str, s: dict) -> dict:
    ref = tl.PAPER[name]
    return {"a0_bar": round(s["a0_bar"], 2), "av_bar": round(s["av_bar"], 2),
            "paper": ref, "a0_error_percent": round(100 * (s["a0_bar"] / ref["a0_bar"] - 1), 1),
            "av_error_percent": round(100 * (s["av_bar"] / ref["av_bar"] - 1), 1),
            "yoshikawa_bar": round(s["yoshikawa_bar"], 5), "kappa0_bar": round(s["kappa0_bar"], 2),
            "kappav_bar": round(s["kappav_bar"], 2), "f0_bar": round(s["f0_bar"], 2),
            "a0_range": [round(s["a0_min"], 2), round(s["a0_max"], 2)],
            "av_range": [round(s["av_min"], 2), round(s["av_max"], 2)]}


def gains(table: dict) -> dict:
    i, o = table["initial"], table["optimized"]
    return {"a0_gain_percent": round(100 * (o["a0_bar"] / i["a0_bar"] - 1), 1),
            "av_gain_percent": round(100 * (o["av_bar"] / i["av_bar"] - 1), 1),
            "paper": {"a0_gain_percent": 56.0, "av_gain_percent": 85.0}}


def table(designs: tuple[str, ...] = ("initial", "optimized"), n1: int = 96, n2: int = 48,
          actuator_kg_per_Nm: float = tl.ACTUATOR_KG_PER_NM) -> dict:
    """The table as the captions give the designs, and again with the elbow actuator's mass
    (``twolink.with_elbow_actuator``; 0 leaves that table out)."""
    out: dict = {name: _against_paper(name, averages(tl.DESIGNS[name], n1, n2)) for name in designs}
    if len(designs) == 2:
        out["gains"] = gains(out)
    if actuator_kg_per_Nm > 0:
        heavy: dict = {name: _against_paper(name, averages(tl.with_elbow_actuator(tl.DESIGNS[name], actuator_kg_per_Nm),
                                                            n1, n2)) for name in designs}
        if len(designs) == 2:
            heavy["gains"] = gains(heavy)
        heavy["kg_per_Nm"] = actuator_kg_per_Nm
        heavy["elbow_actuator_kg"] = {n: round(actuator_kg_per_Nm * tl.DESIGNS[n].peak_Nm[1], 3) for n in designs}
        out["with_actuator_mass"] = heavy
    out["assumptions"] = BASELINE
    out["grid"] = {"q1": [-3.14159, 3.14159, n1], "q2": [0.0, 3.14159, n2]}
    return out


def sensitivity(n1: int = 48, n2: int = 24) -> dict:
    """Each open assumption changed alone; a0-bar, av-bar and the gains under each."""
    out = {}
    for label, kw in VARIANTS.items():
        t = {name: _against_paper(name, averages(d, n1, n2, **kw)) for name, d in tl.DESIGNS.items()}
        out[label] = {"initial": {k: t["initial"][k] for k in ("a0_bar", "av_bar", "a0_error_percent", "av_error_percent")},
                      "optimized": {k: t["optimized"][k] for k in ("a0_bar", "av_bar", "a0_error_percent",
                                                                     "av_error_percent")},
                      **gains(t)}
    return out


def _rows(t: dict) -> list[str]:
    lines = [f"  {'design':10} {'a0-bar':>8} {'paper':>7} {'err':>7}   {'av-bar':>8} {'paper':>7} {'err':>7}   "
             f"{'Yoshikawa':>9} {'f0-bar':>8}"]
    for name in ("initial", "optimized"):
        if name in t:
            r = t[name]
            lines.append(f"  {name:10} {r['a0_bar']:8.2f} {r['paper']['a0_bar']:7.1f} {r['a0_error_percent']:6.1f}%   "
                         f"{r['av_bar']:8.2f} {r['paper']['av_bar']:7.1f} {r['av_error_percent']:6.1f}%   "
                         f"{r['yoshikawa_bar']:9.4f} {r['f0_bar']:8.1f}")
    if "gains" in t:
        g = t["gains"]
        lines.append(f"  gain: a0 {g['a0_gain_percent']:+}% (paper +56%), av {g['av_gain_percent']:+}% (paper +85%)  "
                     "[m/s^2; f0-bar: isotropic applied force at rest, eq. 35, N]")
    return lines


def render(t: dict, sens: dict | None = None) -> str:
    lines = [f"two-link arm, sec. 10 ({t['assumptions']}):", *_rows(t)]
    if "with_actuator_mass" in t:
        h = t["with_actuator_mass"]
        masses = ", ".join(f"{n} {kg} kg" for n, kg in h["elbow_actuator_kg"].items())
        lines += [f"with the elbow actuator's mass at the elbow ({h['kg_per_Nm']} kg per N m of peak torque, assumed: "
                  f"{masses}):", *_rows(h)]
    if sens:
        lines.append("sensitivity (one assumption changed at a time; a0-bar / av-bar in m/s^2, error vs paper):")
        for label, v in sens.items():
            i, o = v["initial"], v["optimized"]
            lines.append(f"  {label}:\n    initial {i['a0_bar']:.1f} ({i['a0_error_percent']:+.1f}%) / {i['av_bar']:.1f} "
                         f"({i['av_error_percent']:+.1f}%), optimized {o['a0_bar']:.1f} ({o['a0_error_percent']:+.1f}%) / "
                         f"{o['av_bar']:.1f} ({o['av_error_percent']:+.1f}%), gains +{v['a0_gain_percent']}% / "
                         f"+{v['av_gain_percent']}%")
    return "\n".join(lines)
