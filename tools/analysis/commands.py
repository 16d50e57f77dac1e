"""``opspace analyze twolink | puma560 | optimize``: the dynamic performance analysis (sec. 7-10)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bus.errors import ConfigError
from tools.cli import command


def _grid(value: str) -> int:
    n = int(value)
    if not 4 <= n <= 2000:
        raise argparse.ArgumentTypeError(f"{value}: the grid needs 4..2000 points along q1")
    return n


def _map_args(sub, name: str) -> None:
    """``analyze arm`` (any packaged arm, --robot) and ``analyze puma560`` (the PUMA 560's)."""
    arm = name == "arm"
    u = sub.add_parser(name, help="isotropic acceleration maps of " + ("a packaged arm" if arm else "the PUMA 560") +
                       " over (q2, q3); best/worst poses",
                       description="Isotropic tool acceleration at zero and maximum velocity, and the force the tool "
                                   "can apply at rest (eq. 35), over (q2, q3) with the other joints at a named "
                                   "configuration" + ("." if arm else "; the PUMA 560's (analyze arm for another arm)."))
    if arm:
        u.add_argument("--robot", default="puma560", metavar="PACKAGE",
                       help="a package in robots/ or a directory (default puma560)")
    u.add_argument("--pose", metavar="NAME", help="the named configuration the other joints hold (default: the "
                                                  "package's initial_q, qn for the PUMA 560)")
    u.add_argument("--grid", type=_grid, default=41, metavar="N", help="N x N grid over (q2, q3) (default 41)")
    u.add_argument("--qd-max", type=float, default=1.0, metavar="RAD_S",
                   help="maximum operating joint velocity, every joint (default 1.0)")
    u.add_argument("--at-speed", type=float, default=0.7, metavar="FRACTION",
                   help="torque bound at --qd-max as a fraction of the peak (default 0.7, as sec. 10)")
    u.add_argument("--json", action="store_true", help="print JSON (maps included)")
    u.add_argument("--out", type=Path, metavar="DIR", help="write ROBOT.json and the maps (PNG) here")


def _args(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="analysis", metavar="WHAT", required=True)
    t = sub.add_parser("twolink", help="the sec. 10 table: a0-bar, av-bar of Figure 2 and 3's designs beside the paper",
                       description="a0-bar and av-bar (m/s^2) of the two-link designs of Figures 2 and 3, the paper's "
                                   "numbers beside them, the isotropic applied force at rest (eq. 35), the same "
                                   "with the elbow actuator's mass, and (--sensitivity) how each open assumption "
                                   "moves them.")
    t.add_argument("--design", choices=("initial", "optimized", "both"), default="both")
    t.add_argument("--grid", type=_grid, default=96, metavar="N", help="N x N/2 grid over (q1, q2) (default 96)")
    t.add_argument("--sensitivity", action="store_true", help="also vary each assumption the paper leaves open")
    t.add_argument("--actuator-kg-per-nm", type=float, default=None, metavar="KG",
                   help="the table again with the elbow actuator's mass, KG per N m of its peak torque, at the elbow "
                        "(default 0.02, assumed; 0: no second table)")
    t.add_argument("--json", action="store_true", help="print JSON")
    t.add_argument("--out", type=Path, metavar="DIR", help="write twolink.json and the figures (PNG) here")
    for name in ("arm", "puma560"):
        _map_args(sub, name)
    o = sub.add_parser("optimize", help="the design optimization of eq. 50-51 from the initial two-link design",
                       description="Minimize eq. 51 over the workspace (eq. 50) under sec. 10's constraints "
                                   "(see tools/analysis/optimize.py for the constraint model).")
    o.add_argument("--objective", choices=("eq51", "isotropic"), default="eq51",
                   help="eq51: 1/||E0|| + a0 kappa(E0) + wv (1/||Ev|| + av kappa(Ev)); isotropic: 1/a0-bar + wv/av-bar")
    o.add_argument("--alpha", type=float, default=0.01, metavar="A", help="alpha0 = alphav of eq. 51 (default 0.01)")
    o.add_argument("--wv", type=float, default=1.0, metavar="W", help="w_v of eq. 51 (default 1)")
    o.add_argument("--grid", type=_grid, default=16, metavar="N", help="N x N/2 search grid (default 16)")
    o.add_argument("--maxiter", type=int, default=60, metavar="K", help="SLSQP iterations per start")
    o.add_argument("--single-start", action="store_true", help="only from the initial design (faster, local)")
    o.add_argument("--json", action="store_true", help="print JSON")
    o.add_argument("--out", type=Path, metavar="DIR", help="write optimize.json and the found design's figure here")


@command("analyze", "dynamic performance analysis and design optimization (paper sec. 7-10)", _args)
def _analyze(args: argparse.Namespace) -> int:
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
    if args.analysis == "twolink":
        from tools.analysis import paper
        from tools.analysis.twolink import ACTUATOR_KG_PER_NM
        designs = ("initial", "optimized") if args.design == "both" else (args.design,)
        kg = ACTUATOR_KG_PER_NM if args.actuator_kg_per_nm is None else args.actuator_kg_per_nm
        if not kg >= 0:
            raise ConfigError(f"--actuator-kg-per-nm {kg}: must be >= 0")
        result = paper.table(designs, args.grid, max(2, args.grid // 2), kg)
        if args.sensitivity:
            result["sensitivity"] = paper.sensitivity()
        text = paper.render(result, result.get("sensitivity"))
        if args.out:
            from tools.analysis import twolink as tl
            from tools.analysis.figures import two_link_figure
            result["figures"] = [str(two_link_figure(n, tl.DESIGNS[n], args.out / f"twolink-{n}.png")) for n in designs]
    elif args.analysis in ("arm", "puma560"):
        from tools.analysis import puma
        from tools.config import resolve
        if not args.qd_max > 0 or not 0 < args.at_speed <= 1:
            raise ConfigError("--qd-max must be > 0 and --at-speed in (0, 1]")
        stack = resolve(None, {"robot": {"package": getattr(args, "robot", "puma560")}})
        robot = stack.load_robot()
        pose = args.pose or (stack.plant.initial_q if isinstance(stack.plant.initial_q, str) else "zero")
        result = puma.maps(robot, n2=args.grid, n3=args.grid, qd_max_rad_s=args.qd_max, at_speed=args.at_speed,
                           pose=pose)
        text = puma.render(result)
        if args.out:
            result["figures"] = [str(p) for p in puma.figures(result, args.out)]
    else:
        from tools.analysis import optimize as op
        result = op.optimize(weights=op.CostWeights(args.alpha, args.alpha, args.wv), objective=args.objective,
                             grid=(args.grid, max(2, args.grid // 2)), maxiter=args.maxiter,
                             multistart=not args.single_start)
        text = op.render(result)
        if args.out:
            from tools.analysis import twolink as tl
            from tools.analysis.figures import two_link_figure
            f = result["found"]
            found = tl.TwoLinkDesign(*(tuple(f[k]) for k in ("l_m", "m_kg", "r_m", "I_kgm2", "peak_Nm", "at_speed_Nm")))
            result["figures"] = [str(two_link_figure("found", found, args.out / "twolink-found.png"))]
    if args.out:
        name = result["robot"] if args.analysis in ("arm", "puma560") else args.analysis
        (args.out / f"{name}.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1) if args.json else text)
    return 0
