"""``opspace campaign``: run a campaign file's cases, resume one, or rerun one case alone."""

from __future__ import annotations

import argparse
from pathlib import Path

from bus.errors import ConfigError
from tools.cli import command


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of worker processes, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"at least 1 worker, got {n}")
    return n


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("campaign", nargs="?", type=Path, metavar="CAMPAIGN.toml",
                   help="a base scenario and axes of variation (examples/campaigns/)")
    p.add_argument("--workers", type=_workers, default=2, metavar="N",
                   help="local worker processes (default 2; ignored with --scheduler)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="an existing Dask cluster's scheduler, e.g. tcp://127.0.0.1:8786 (default: a local cluster)")
    p.add_argument("--out", type=Path, metavar="DIR", help="where the results go (default out/campaigns/NAME)")
    p.add_argument("--resume", action="store_true", help="go on with a stopped campaign in --out: only cases without a row")
    p.add_argument("--rerun", nargs=2, metavar=("DIR", "CASE"),
                   help="run one case of a campaign's output again alone and compare its row with the stored one")


@command("campaign", "a scenario across a matrix of conditions, in parallel (Dask), with a table of results", _args)
def _campaign(args: argparse.Namespace) -> int:
    from tools.campaign.schedule import rerun, run_campaign
    from tools.campaign.spec import load_campaign
    if args.rerun:
        if args.campaign or args.resume:
            raise ConfigError("--rerun DIR CASE runs one stored case: give no campaign file and no --resume")
        return rerun(Path(args.rerun[0]).resolve(), args.rerun[1])[1]
    if args.campaign is None:
        raise ConfigError("give a campaign file (CAMPAIGN.toml), or --rerun DIR CASE")
    campaign = load_campaign(args.campaign)
    out = (args.out or Path("out") / "campaigns" / campaign.name).resolve()
    print(f"campaign {campaign.name}: {len(campaign.cases)} cases ({campaign.mode}) of {campaign.scenario_path}, "
          f"axes {', '.join(a.path for a in campaign.axes)}", flush=True)
    return run_campaign(campaign, out, args.workers, args.scheduler, args.resume)[1]
