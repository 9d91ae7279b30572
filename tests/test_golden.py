"""Stage-wise regression: each stage on the golden input (data/configs/golden.toml) gives the key figures
stored in data/golden/ within their tolerances; the plan is deterministic; `rbus golden` exits non-zero on
a mismatch and `--refresh` rewrites the values and shows what changed."""

from __future__ import annotations

import json
import shutil

import pytest

from pipeline import cli, golden
from pipeline.errors import InputError


@pytest.fixture(scope="module")
def current(tmp_path_factory) -> dict:
    """The golden chain (plan -> scan -> reconstruct -> register) run once into a temporary folder."""
    return golden.compute(tmp_path_factory.mktemp("golden"))


@pytest.mark.parametrize("stage", golden.STAGES)
def test_stage_matches_golden(current, stage):
    rows = golden.compare({stage: current[stage]})
    assert rows and all(r.within for r in rows), "\n" + golden.table(rows) + \
        "\nif the change is intended: rbus golden --refresh, and commit data/golden/"


def test_golden_files_state_tolerance_and_reason():
    for stage in golden.STAGES:
        doc = json.loads(golden.golden_path(stage).read_text())
        assert doc["schema"] == golden.SCHEMA and doc["stage"] == stage
        assert set(doc["figures"]) == {f.name for f in golden.FIGURES[stage]}
        for name, entry in doc["figures"].items():
            assert set(entry["tolerance"]) & {"exact", "abs", "rel"}, f"{stage}.{name} has no tolerance"
            assert entry["reason"].strip(), f"{stage}.{name} gives no reason for its tolerance"


def test_plan_is_deterministic(tmp_path, current):
    first = golden.compute(tmp_path / "a", ("plan",))
    second = golden.compute(tmp_path / "b", ("plan",))
    assert first == second == {"plan": current["plan"]}


def test_tolerances():
    assert golden.within(10.0, 10.05, {"abs": 0.1}) and not golden.within(10.0, 10.2, {"abs": 0.1})
    assert golden.within(10.0, 10.4, {"rel": 0.05}) and not golden.within(10.0, 10.6, {"rel": 0.05})
    assert golden.within(13, 13, {"exact": True}) and not golden.within(13, 14, {"exact": True})
    assert golden.within("completed", "completed", {"abs": 1}) and not golden.within("completed", "stopped", {})
    assert not golden.within(1.0, None, {"abs": 1}) and not golden.within(1.0, float("nan"), {"abs": 1})
    with pytest.raises(InputError, match="neither exact, abs nor rel"):
        golden.within(1.0, 1.0, {"tol": 1})


def test_missing_and_new_figures_do_not_agree(tmp_path):
    golden.refresh({"plan": {"waypoints": 13, "passes": 1}}, tmp_path)
    rows = {r.name: r for r in golden.compare({"plan": {"waypoints": 13, "tilt_max_deg": 3.0}}, tmp_path)}
    assert rows["waypoints"].within
    assert not rows["passes"].within and rows["passes"].note == "no longer computed"
    assert not rows["tilt_max_deg"].within and rows["tilt_max_deg"].note == "not in the golden file"
    assert all(not r.within and r.note == "no golden file" for r in golden.compare({"scan": {"frames": 3}}, tmp_path))
    (tmp_path / "scan.json").write_text("{not json")
    with pytest.raises(InputError, match="rbus golden --refresh"):
        golden.compare({"scan": {"frames": 3}}, tmp_path)


def test_cli_fails_on_mismatch_and_refresh_shows_the_change(tmp_path, capsys):
    shutil.copy(golden.golden_path("plan"), tmp_path / "plan.json")
    doc = json.loads((tmp_path / "plan.json").read_text())
    true_count = doc["figures"]["waypoints"]["value"]
    doc["figures"]["waypoints"]["value"] = true_count + 5
    (tmp_path / "plan.json").write_text(json.dumps(doc))
    args = ["golden", "--stage", "plan", "--golden-dir", str(tmp_path)]
    assert cli.main(args) == 1
    out = capsys.readouterr().out
    assert f"{true_count + 5} -> {true_count}" in out and "OUTSIDE" in out and "plan.waypoints" in out
    assert cli.main(args + ["--refresh"]) == 0
    out = capsys.readouterr().out
    assert f"{true_count + 5} -> {true_count}" in out and "1 of 6 figure(s) changed" in out
    assert json.loads((tmp_path / "plan.json").read_text())["figures"]["waypoints"]["value"] == true_count
    assert cli.main(args) == 0
    assert "6 of 6 figure(s) within tolerance" in capsys.readouterr().out
