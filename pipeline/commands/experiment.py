"""``rbus experiment paper --out DIR``: the paper's four-path experiment -> table.json, table.md, figures."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pipeline.config import PHANTOM_CONFIG, load_config
from pipeline.experiment import run_experiment
from pipeline.params import with_command_line

HELP = "run an experiment (paper: four paths x without/with servo x repetitions) -> DIR/table.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=("paper",), help="the experiment (paper: Welleweerd et al. 2020, III.B)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--config", type=Path, default=PHANTOM_CONFIG,
                        help="run config TOML (default: data/configs/phantom.toml, the paper's phantom)")
    parser.add_argument("--workers", type=int, default=None, help="local worker processes (default: the config's)")
    parser.add_argument("--repetitions", type=int, default=None, help="repetitions per path and setting")
    parser.add_argument("--paths", type=int, nargs="+", choices=(1, 2, 3, 4), default=None, help="path variants")
    parser.add_argument("--scheduler", default=None, help="dask.distributed scheduler address (instead of local)")


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    overrides = {"workers": args.workers, "repetitions": args.repetitions,
                 "paths": tuple(args.paths) if args.paths else None}
    config = with_command_line(config, "experiment", overrides)
    result = run_experiment(config, args.out, config.experiment, scheduler=args.scheduler)
    print(json.dumps(result, indent=2))
    return 0
