"""The Rerun recording: stage parts merge into one run.rrd with one recording id."""

from __future__ import annotations

import subprocess

import rerun as rr

from pipeline.recording import recording_id, rerun_cli, stage_recording


def test_stages_merge_into_one_recording(tmp_path, monkeypatch):
    with stage_recording(tmp_path, "plan") as rec:
        rec.log("world/plan/path", rr.LineStrips3D([[[0, 0, 0], [1, 0, 0]]]))
    with stage_recording(tmp_path, "scan") as rec:
        rec.set_time("time", duration=0.5)
        rec.log("plots/confidence", rr.Scalars(0.7))
    assert (tmp_path / "rerun" / "plan.rrd").is_file() and (tmp_path / "rerun" / "scan.rrd").is_file()
    printed = subprocess.run([rerun_cli(), "rrd", "print", str(tmp_path / "run.rrd")], capture_output=True,
                             text=True, check=True).stdout
    assert "/world/plan/path" in printed and "/plots/confidence" in printed
    # the same folder spelled another way (relative, through '..') is the same recording; pathlib already
    # drops a '.', so tmp_path / "." compared the function with itself
    (tmp_path / "sub").mkdir()
    monkeypatch.chdir(tmp_path.parent)
    assert recording_id(tmp_path) == recording_id(tmp_path.name) == recording_id(tmp_path / "sub" / "..")
    assert recording_id(tmp_path) != recording_id(tmp_path / "other")


def test_rerunning_a_stage_replaces_its_part(tmp_path):
    with stage_recording(tmp_path, "plan") as rec:
        rec.log("world/old", rr.Points3D([[0, 0, 0]]))
    with stage_recording(tmp_path, "plan") as rec:
        rec.log("world/new", rr.Points3D([[0, 0, 0]]))
    printed = subprocess.run([rerun_cli(), "rrd", "print", str(tmp_path / "run.rrd")], capture_output=True,
                             text=True, check=True).stdout
    assert "/world/new" in printed and "/world/old" not in printed
