"""``rbus report DIR``: report.md and its figures for a run folder, from the files in it."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "write DIR/report.md (+ DIR/figures/*.png) from a run folder's files"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", type=Path, help="the run folder (what `rbus run --out` wrote)")


def run(args: argparse.Namespace) -> int:
    from pipeline.progress import say
    from pipeline.report import write_report

    say(f"report: {write_report(args.dir)}")
    return 0
