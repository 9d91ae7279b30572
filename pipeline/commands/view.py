"""``rbus view DIR``: open the run's recording in the Rerun viewer, or serve it to a browser (``--web``)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import NoReturn
from urllib.parse import quote

import rerun

from pipeline.errors import InputError
from pipeline.recording import rerun_cli

HELP = "open DIR/run.rrd in the Rerun viewer, serve it to a browser (--web), or say how when there is no display"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", type=Path, help="a run folder (holding run.rrd) or an .rrd file")
    parser.add_argument("--web", action="store_true",
                        help="serve the recording to a browser from here (Rerun's web viewer) until Ctrl-C")
    parser.add_argument("--web-port", type=int, default=9090, help="HTTP port of the web viewer (default 9090)")
    parser.add_argument("--grpc-port", type=int, default=9876,
                        help="port the web viewer fetches the recording from (default 9876)")


def web_url(web_port: int, grpc_port: int) -> str:
    """The address a browser opens to see the recording served by ``rbus view --web``."""
    return f"http://localhost:{web_port}/?url={quote(f'rerun+http://localhost:{grpc_port}/proxy', safe='')}"


def web_command(path: Path, web_port: int, grpc_port: int) -> list[str]:
    """The Rerun command that serves ``path`` to a browser (HTTP on ``web_port``, data on ``grpc_port``)."""
    return [rerun_cli(), "--web-viewer", "--web-viewer-port", str(web_port), "--port", str(grpc_port), str(path)]


def has_display() -> bool:
    """False on a Linux machine without X11 or Wayland (a server, a container, CI)."""
    return not sys.platform.startswith("linux") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def how_to_open(path: Path, run_dir: Path, web_port: int = 9090, grpc_port: int = 9876) -> str:
    """What to do on a machine without a screen: serve it to a browser, or copy it to one with a screen."""
    return (f"No display here (DISPLAY and WAYLAND_DISPLAY are unset). To look at {path}:\n"
            f"  in a browser, served from here:  rbus view {run_dir} --web\n"
            f"    then open {web_url(web_port, grpc_port)}\n"
            f"    (from another machine first: ssh -L {web_port}:localhost:{web_port} "
            f"-L {grpc_port}:localhost:{grpc_port} THIS_HOST)\n"
            f"  on a machine with a screen:  pip install rerun-sdk=={rerun.__version__} && rerun {path.name}\n"
            f"  as pictures, without any screen:  scripts/screenshot-recording.sh {run_dir}")


RRD_MAGIC = b"RRF"   # every .rrd starts with RRF0 / RRF1 / RRF2 (the encoding's version)


def check_recording(path: Path) -> None:
    """Refuse a file that is not a Rerun recording: Rerun's viewer opens one without a word and shows nothing."""
    with path.open("rb") as f:
        head = f.read(4)
    if not head:
        raise InputError(f"{path} is empty: the stage was stopped before it logged anything; run it again "
                         f"(`rbus run --out DIR` resumes)")
    if not head.startswith(RRD_MAGIC):
        raise InputError(f"{path} is not a Rerun recording (it starts with {head!r}, not {RRD_MAGIC!r}...); "
                         f"pass a run folder or the run.rrd an rbus stage wrote")


def run(args: argparse.Namespace) -> int:
    path = args.dir / "run.rrd" if args.dir.is_dir() else args.dir
    if not path.is_file():
        raise InputError(f"{path} does not exist; run `rbus run --out {args.dir}` (or a stage) first")
    check_recording(path)
    if args.web:
        print(f"Serving {path} to a browser: open {web_url(args.web_port, args.grpc_port)} (Ctrl-C stops)",
              flush=True)
        return _become(web_command(path, args.web_port, args.grpc_port))
    if not has_display():
        print(how_to_open(path, args.dir, args.web_port, args.grpc_port))
        return 0
    return _become([rerun_cli(), str(path)])


def _become(command: list[str]) -> NoReturn:
    """Replace this process by ``command`` (the viewer gets the terminal's signals directly)."""
    sys.stdout.flush()
    os.execv(command[0], command)
