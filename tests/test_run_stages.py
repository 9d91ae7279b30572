"""The stage runner: content hashes skip unchanged stages, resume after an interruption, --force redoes."""

from __future__ import annotations

import dataclasses

import pytest

from pipeline.config import RunConfig
from pipeline.run import Stage, run_stages


def _stages(calls, fail_second=False):
    def first(config, out_dir):
        calls.append("first")
        (out_dir / "a.txt").write_text(f"seed {config.seed}")

    def second(config, out_dir):
        calls.append("second")
        if fail_second:
            (out_dir / "b.txt").write_text("half")
            raise KeyboardInterrupt
        (out_dir / "b.txt").write_text((out_dir / "a.txt").read_text() + " then b")

    return [Stage("first", first, outputs=("a.txt",)),
            Stage("second", second, outputs=("b.txt",), inputs=("a.txt",))]


def test_unchanged_stages_are_skipped_and_changes_redo_downstream(tmp_path):
    calls = []
    cfg = RunConfig()
    assert run_stages(_stages(calls), cfg, tmp_path) == ["first", "second"]
    assert run_stages(_stages(calls), cfg, tmp_path) == []
    assert run_stages(_stages(calls), dataclasses.replace(cfg, seed=1), tmp_path) == ["first", "second"]
    assert (tmp_path / "b.txt").read_text() == "seed 1 then b"
    (tmp_path / "b.txt").write_text("edited by hand")
    assert run_stages(_stages(calls), dataclasses.replace(cfg, seed=1), tmp_path) == ["second"]
    assert run_stages(_stages(calls), dataclasses.replace(cfg, seed=1), tmp_path, force=True) == ["first", "second"]


def test_interrupted_run_resumes_from_last_finished_stage(tmp_path):
    calls = []
    with pytest.raises(KeyboardInterrupt):
        run_stages(_stages(calls, fail_second=True), RunConfig(), tmp_path)
    assert (tmp_path / "b.txt").read_text() == "half"  # half-written output is not taken as finished
    calls.clear()
    assert run_stages(_stages(calls), RunConfig(), tmp_path) == ["second"]
    assert calls == ["second"]


def test_missing_upstream_file_is_named(tmp_path):
    stage = Stage("second", lambda c, d: None, outputs=("b.txt",), inputs=("a.txt",))
    with pytest.raises(FileNotFoundError, match="second needs a.txt"):
        run_stages([stage], RunConfig(), tmp_path)


def test_other_code_redoes_every_stage(tmp_path, monkeypatch):
    calls = []
    assert run_stages(_stages(calls), RunConfig(), tmp_path) == ["first", "second"]
    assert run_stages(_stages(calls), RunConfig(), tmp_path) == []
    monkeypatch.setattr("pipeline.run.this_source", lambda: "another version")   # e.g. after a pull
    assert run_stages(_stages(calls), RunConfig(), tmp_path) == ["first", "second"]


def test_a_damaged_manifest_redoes_its_stage(tmp_path):
    """A manifest holding valid JSON of the wrong shape is taken as absent (an AttributeError traceback
    from `rbus run` before)."""
    calls = []
    assert run_stages(_stages(calls), RunConfig(), tmp_path) == ["first", "second"]
    (tmp_path / ".rbus" / "first.json").write_text("[1]")
    (tmp_path / ".rbus" / "second.json").write_text('{"outputs": [1]}')
    assert run_stages(_stages(calls), RunConfig(), tmp_path) == ["first", "second"]
    assert run_stages(_stages(calls), RunConfig(), tmp_path) == []
