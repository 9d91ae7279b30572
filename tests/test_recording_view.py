"""`rbus view DIR`: the native viewer where there is a display, how to open it elsewhere where there is
none, and `--web` really serving the recording to a browser (one process, stopped by SIGTERM)."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import urllib.request

import pytest
import rerun as rr

from pipeline import cli
from pipeline.commands import view
from pipeline.recording import rerun_cli, stage_recording


@pytest.fixture
def run_dir(tmp_path):
    with stage_recording(tmp_path, "scan") as rec:
        rec.set_time("time", duration=0.5)
        rec.log("plots/confidence/c_mean", rr.Scalars(0.7))
    return tmp_path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_without_a_display_it_says_how_to_open_it_elsewhere(run_dir, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setattr(view.os, "execv", lambda *a: pytest.fail("started a viewer without a display"))
    assert cli.main(["view", str(run_dir)]) == 0
    said = capsys.readouterr().out
    assert f"rbus view {run_dir} --web" in said and "http://localhost:9090/?url=" in said
    assert f"pip install rerun-sdk=={rr.__version__} && rerun run.rrd" in said
    assert "scripts/screenshot-recording.sh" in said


def test_with_a_display_it_becomes_the_viewer(run_dir, monkeypatch):
    monkeypatch.setenv("DISPLAY", ":0")
    started = []
    monkeypatch.setattr(view.os, "execv", lambda exe, argv: started.append(argv))
    cli.main(["view", str(run_dir)])
    assert started == [[rerun_cli(), str(run_dir / "run.rrd")]]


def test_a_missing_recording_names_the_command_that_makes_it(tmp_path, capsys):
    assert cli.main(["view", str(tmp_path / "nothing")]) == 2
    assert "rbus run --out" in capsys.readouterr().err


def test_web_serves_the_viewer_and_the_recording(run_dir):
    web, grpc = free_port(), free_port()
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "view", str(run_dir), "--web",
                             "--web-port", str(web), "--grpc-port", str(grpc)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert view.web_url(web, grpc) in proc.stdout.readline()
        page = wait_for(lambda: urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2).read().decode())
        assert "web viewer" in page.lower()
        wait_for(lambda: socket.create_connection(("127.0.0.1", grpc), timeout=2).close())   # the data server
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) is not None   # one process: the viewer itself stops


def wait_for(attempt, seconds: float = 30.0):
    """``attempt()``'s result once it stops raising OSError (a server still starting), within ``seconds``."""
    end = time.monotonic() + seconds
    while True:
        try:
            return attempt() or True
        except OSError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)
