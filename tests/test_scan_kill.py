"""A real kill: `rbus scan` in a subprocess is SIGKILLed mid-scan; every frame written so far reads back."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline import se3
from pipeline.store.plan import write_plan
from pipeline.store.scan import read_scan
from tests.planned_phantom import short_scan

def _frames_written(path: Path) -> int:
    try:
        with h5py.File(path, "r", libver="latest", swmr=True) as f:
            return int(f["rows_written"][0])
    except (OSError, KeyError):   # not created yet, or not yet in SWMR mode
        return 0


def test_sigkill_mid_scan_leaves_every_frame_readable(tmp_path):
    cfg, phantom = short_scan(tmp_path)
    write_plan(tmp_path / "plan.h5", phantom.plan)
    scan_file = tmp_path / "scan.h5"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "scan", "--plan", str(tmp_path / "plan.h5"),
                             "--out", str(tmp_path), "--config", str(tmp_path / "config.toml")],
                            cwd=Path(__file__).resolve().parents[1], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while _frames_written(scan_file) < 8:
            if proc.poll() is not None:
                pytest.fail(f"rbus scan ended before the kill: {proc.stderr.read().decode()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail("rbus scan wrote fewer than 8 frames in 120 s")
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    scan = read_scan(scan_file, with_ground_truth=True)
    assert not scan.complete
    assert scan.n_frames >= 8
    assert np.all(np.diff(scan.frames["time"]) > 0)
    assert se3.check_rigid(scan.base_T_probe).shape == (scan.n_frames, 4, 4)
    assert scan.frames["confidence"].shape[0] == scan.images.shape[0] == scan.n_frames
    assert np.isfinite(scan.frames["c_mean"]).all() and scan.images.max() > 0
    # an interrupted scan is not "finished": rbus scan may replace it without --force
    with pytest.raises(ValueError, match="unfinished"):
        read_scan(scan_file, require_complete=True)


def test_ctrl_c_mid_scan_says_so_in_the_file(tmp_path, monkeypatch):
    """Ctrl-C (KeyboardInterrupt) in the loop: scan.h5 is left unfinished with every frame so far and
    stop_reason 'interrupted ...' (no stop_reason at all before: the report said 'stop: n/a')."""
    from acquisition.trajectory import Phase
    from pipeline.stages.scan import open_scan_file, prepare, scan_to_file
    monkeypatch.chdir(tmp_path)   # MuJoCo may write MUJOCO_LOG.TXT into the working folder
    cfg, phantom = short_scan(tmp_path)
    loop = prepare(cfg, phantom.plan, phantom.tissue, phantom.true_base_T_phantom, cfg.seed)
    stop_s = loop.trajectory.starts[Phase.SCAN] + 0.3
    fri = loop.session.fri
    command = fri.command

    def command_until_ctrl_c(tau):
        if fri.time_s >= stop_s:
            raise KeyboardInterrupt
        command(tau)

    fri.command = command_until_ctrl_c
    writer = open_scan_file(tmp_path / "scan.h5", phantom.true_base_T_phantom, {}, overwrite=False)
    with pytest.raises(KeyboardInterrupt):
        scan_to_file(loop, writer)
    scan = read_scan(tmp_path / "scan.h5")
    assert not scan.complete and scan.attrs["stop_reason"] == "interrupted (Ctrl-C / SIGINT)"
    assert scan.n_frames >= 0.3 * cfg.scan.image_rate_hz and scan.frames["time"][-1] <= stop_s


def test_a_scan_refused_before_the_robot_moves_leaves_the_old_scan_as_it_was(tmp_path, monkeypatch):
    """rbus scan --force on a folder holding a finished scan.h5: a refusal of the set-up (the reach check of
    prepare) leaves that file untouched (it was opened for writing first, and deleted by the refusal);
    without --force the refusal to replace it comes before the set-up."""
    from pipeline.stages import scan as stage
    cfg, phantom = short_scan(tmp_path)
    write_plan(tmp_path / "plan.h5", phantom.plan)
    old = tmp_path / "scan.h5"
    stage.open_scan_file(old, phantom.true_base_T_phantom, {"seed": 7}, overwrite=False).close(complete=True)
    before = old.read_bytes()

    def refused(*args, **kwargs):
        raise ValueError("waypoint 3 is out of reach")
    monkeypatch.setattr(stage, "prepare", refused)
    monkeypatch.chdir(tmp_path)   # MuJoCo may write MUJOCO_LOG.TXT into the working folder
    with pytest.raises(ValueError, match="out of reach"):
        stage.run(cfg, tmp_path, force=True)
    assert old.read_bytes() == before
    with pytest.raises(Exception, match="--force"):   # before the set-up: prepare is not reached
        stage.run(cfg, tmp_path, force=False)
