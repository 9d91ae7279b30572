"""``rbus golden [--refresh]``: the stage-wise regression check against data/golden/.

Runs each stage on the golden input (data/configs/golden.toml) and prints, per key figure, the golden
and the current value, the tolerance and whether it holds; exits 1 if any figure is outside. With
``--refresh`` it rewrites the golden files instead and prints what changed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "compare each stage's key figures on the golden input with data/golden/ (--refresh rewrites them)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.golden import GOLDEN_DIR, STAGES

    parser.add_argument("--refresh", action="store_true", help="recompute and rewrite the golden values")
    parser.add_argument("--stage", action="append", choices=STAGES, default=None,
                        help="only this stage (repeatable; the stages before it still run); default: all")
    parser.add_argument("--golden-dir", type=Path, default=GOLDEN_DIR, help=f"golden files (default {GOLDEN_DIR})")
    parser.add_argument("--keep", type=Path, default=None, help="run the stages in this folder and keep it")


def run(args: argparse.Namespace) -> int:
    from pipeline.golden import STAGES, run_and_compare, table

    stages = tuple(s for s in STAGES if s in args.stage) if args.stage else STAGES
    rows = run_and_compare(stages, args.golden_dir, args.keep, do_refresh=args.refresh)
    print(table(rows))
    outside = [r for r in rows if not r.within]
    if args.refresh:
        print(f"golden: rewrote {', '.join(stages)} in {args.golden_dir}; {len(outside)} of {len(rows)} "
              f"figure(s) changed beyond their old tolerance")
        return 0
    print(f"golden: {len(rows) - len(outside)} of {len(rows)} figure(s) within tolerance"
          + (f"; OUTSIDE: {', '.join(f'{r.stage}.{r.name}' for r in outside)}" if outside else ""))
    return 1 if outside else 0
