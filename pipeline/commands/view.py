"""``rbus view DIR``: open the run's recording in the Rerun viewer."""

from __future__ import annotations

import argparse
import os
import subprocess
from pathlib import Path

from pipeline.errors import InputError
from pipeline.recording import rerun_cli

HELP = "open DIR/run.rrd in the Rerun viewer (or say how when there is no display)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", type=Path, help="a run folder (holding run.rrd) or an .rrd file")


def run(args: argparse.Namespace) -> int:
    path = args.dir / "run.rrd" if args.dir.is_dir() else args.dir
    if not path.is_file():
        raise InputError(f"{path} does not exist; run `rbus run --out {args.dir}` (or a stage) first")
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(f"No display here. Copy {path} to a machine with a screen and run:\n"
              f"    pip install rerun-sdk==0.41.0 && rerun {path.name}\n"
              f"or serve it to a browser from here:\n    {rerun_cli()} --web-viewer {path}")
        return 0
    return subprocess.call([rerun_cli(), str(path)])
