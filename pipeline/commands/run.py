"""``rbus run``: the main job, every stage in order into one folder, resuming where it stopped."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "run the main job (plan, scan, reconstruct, register, report) into --out, skipping unchanged stages"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/default"), help="output folder (runs/default)")
    parser.add_argument("--config", type=Path, default=None,
                        help="run config TOML (default: data/configs/default.toml)")
    parser.add_argument("--force", action="store_true", help="redo every stage even if its inputs are unchanged")
    parser.add_argument("--recalibrate", action="store_true",
                        help="then re-plan on the registered phantom pose and scan again into OUT/recalibrated/; "
                             "the report compares the two scans")


def run(args: argparse.Namespace) -> int:
    from pipeline.config import load_config
    from pipeline.progress import say
    from pipeline.run import main_job, run_stages

    config = load_config(args.config)
    done = run_stages(main_job(recalibrate=args.recalibrate), config, args.out, force=args.force)
    say(f"run: {len(done)} stage(s) done ({', '.join(done) or 'all up to date'}); results in {args.out}/, "
        f"view with `rbus view {args.out}`")
    return 0
