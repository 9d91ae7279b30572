"""`rbus experiment paper` end to end on a tiny version (one short path, one repetition, two processes)."""

import dataclasses
import json

from pipeline.config import PHANTOM_CONFIG, load_config
from pipeline.experiment import run_experiment


def test_tiny_experiment_writes_table_figures_and_recording(tmp_path):
    cfg = load_config(PHANTOM_CONFIG)
    cfg = dataclasses.replace(
        cfg, plan=dataclasses.replace(cfg.plan, length_m=0.015, centre_m=(0.0, -0.085)),
        trajectory=dataclasses.replace(cfg.trajectory, approach_duration_s=0.3, approach_height_m=0.008, settle_s=0.2,
                                       lift_height_m=0.005, retract_duration_s=0.3),
        scan=dataclasses.replace(cfg.scan, image_rate_hz=12.0, start_clearance_m=0.005, final_hold_s=0.0))
    params = dataclasses.replace(cfg.experiment, paths=(1, 3), repetitions=1, workers=2, better_controller=False)
    table = run_experiment(cfg, tmp_path, params)
    assert json.loads((tmp_path / "table.json").read_text()) == table
    assert [p["path"] for p in table["paths"]] == [1, 3]
    for entry in table["paths"]:
        assert set(entry) == {"path", "without", "with", "difference_pct"}
        for key in ("without", "with"):
            assert set(entry[key]) >= {"mean_confidence", "force_mean_n", "force_max_n", "indentation_mean_mm"}
            assert 0.0 <= entry[key]["mean_confidence"] <= 1.0 and entry[key]["frames"] > 5
    assert (tmp_path / "path1.png").stat().st_size > 10_000 and (tmp_path / "path3.png").exists()
    assert "| 3 |" in (tmp_path / "table.md").read_text()
    runs = json.loads((tmp_path / "runs.json").read_text())
    assert len(runs) == 4 and all(r["stop_reason"] == "completed" for r in runs)
    assert (tmp_path / "run.rrd").stat().st_size > 0
