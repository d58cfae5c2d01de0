"""The ``jointguard campaign`` command: argument handling and output only.

``jointguard.cli`` owns the parser and the exit codes; the work is ``host_tools.campaign``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

__all__ = ["add_campaign_parser", "cmd_campaign"]


def _floats(text: str, what: str) -> tuple:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"{what} {text!r}; expected numbers separated by commas") from None


def cmd_campaign(args) -> int:
    from jointguard.host_tools.campaign import CampaignSpec, run_campaign
    from jointguard.host_tools.campaign_families import parse_families
    from jointguard.sim.robot import load_robot
    robot = args.robot
    if Path(robot).exists():
        robot = str(Path(robot).resolve())        # the workers may run elsewhere
    load_robot(robot)                             # a bad robot fails here, in one line
    gains = tuple(g for text in (args.gain or []) for g in _floats(text, "--gain"))
    spec = CampaignSpec(robot=robot, runs=args.runs, families=parse_families(args.families), observer=args.observer,
                        gains=gains, threshold_scales=_floats(args.threshold_scale, "--threshold-scale"),
                        reaction=args.reaction, seed=args.seed)
    out = Path(args.out) if args.out else Path("out") / f"campaign-{Path(robot).stem}-{args.seed}"
    stats = run_campaign(spec, out, workers=args.workers, scheduler=args.scheduler,
                         progress=not args.json and sys.stderr.isatty() or args.progress)
    if args.json:
        print(json.dumps(stats))
    else:
        print((out / "report.md").read_text())
        print(f"report: {out / 'report.html'}; runs: {out / 'runs'}")
    return 0


def add_campaign_parser(sub) -> None:
    from jointguard.sim.controller import REACTIONS
    p = sub.add_parser("campaign", help="the detector's statistics over many drawn collisions and faults (Dask)")
    p.add_argument("--robot", required=True, help="built-in name or .toml/.urdf file")
    p.add_argument("--runs", type=int, default=200, help="runs per gain")
    p.add_argument("--families", default="all", help="comma-separated families (see host_tools/campaign_families.py)")
    p.add_argument("--observer", default="float", choices=("float", "fixed"))
    p.add_argument("--gain", action="append", default=None,
                   help="K (1/s); repeat or comma-separate for several (default: the robot file's)")
    p.add_argument("--threshold-scale", default="0.5,0.75,1",
                   help="factors on the configured thresholds for the ROC (the loop reacts at the largest)")
    p.add_argument("--reaction", default="zero-g", choices=REACTIONS,
                   help="admittance runs one by one (sim.closed_loop); the others in the batch kernel")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="worker processes of the local cluster")
    p.add_argument("--scheduler", default=None, help="an existing Dask scheduler, e.g. tcp://127.0.0.1:8786")
    p.add_argument("--out", default=None, help="directory of the run records and the report (resumable)")
    p.add_argument("--progress", action="store_true", help="show the progress bar even when not on a terminal")
    p.add_argument("--json", action="store_true", help="print campaign.json")
    p.set_defaults(func=cmd_campaign)
