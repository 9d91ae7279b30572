"""``rbus scan``: the closed-loop acquisition of a plan -> scan.h5 + run.rrd.

Refuses to overwrite a finished scan unless ``--force``; an interrupted scan's file is replaced.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.config import load_config
from pipeline.params import with_command_line
from pipeline.stages import scan as scan_stage

HELP = "scan a plan with the SAIP-driven robot and the confidence-map servo -> scan.h5"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--plan", type=Path, required=True, help="plan.h5 from `rbus plan`")
    parser.add_argument("--out", type=Path, required=True, help="output folder (gets scan.h5 and run.rrd)")
    parser.add_argument("--config", type=Path, default=None, help="run config TOML (default: built-in)")
    parser.add_argument("--no-servo", action="store_true", help="follow the reference without visual servoing")
    parser.add_argument("--controller", choices=("pd", "pd_ff"), default=None,
                        help="servo controller (default: the config's)")
    parser.add_argument("--force", action="store_true", help="overwrite a finished scan.h5")


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    overrides = {"enabled": False if args.no_servo else None, "controller": args.controller}
    config = with_command_line(config, "servo", overrides)
    scan_stage.run(config, args.out, plan_file=args.plan, force=args.force)
    return 0
