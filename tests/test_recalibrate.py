"""`rbus run --recalibrate`: re-plan on the registered phantom pose, scan again, report before/after."""

from __future__ import annotations

import json

import numpy as np

from pipeline.cli import main
from pipeline.config import DATA_DIR
from pipeline.report import write_report
from pipeline.store.plan import read_plan
from registration.report import read_registered_pose

GOLDEN = DATA_DIR / "configs" / "golden.toml"


def test_recalibrated_run_replans_on_the_registered_pose_and_compares_the_scans(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--config", str(GOLDEN), "--out", str(out), "--recalibrate"]) == 0
    first, again = read_plan(out / "plan.h5"), read_plan(out / "recalibrated" / "plan.h5", with_ground_truth=True)
    registered = read_registered_pose(out / "registration.json")
    np.testing.assert_allclose(again.base_T_phantom, registered, atol=1e-12)
    assert not np.allclose(first.base_T_phantom, registered)
    assert (out / "recalibrated" / "scan.h5").is_file() and (out / "recalibrated" / "run.rrd").is_file()
    report = (out / "report.md").read_text()
    section = report[report.index("## Recalibration"):]
    row = next(line for line in section.splitlines() if line.startswith("| mean confidence"))
    before, after = (float(cell) for cell in row.strip("|").split("|")[1:3])
    assert 0.0 < before <= 1.0 and 0.0 < after <= 1.0
    assert "indentation of coupled lines" in section and "against the truth" in section
    capsys.readouterr()
    assert main(["run", "--config", str(GOLDEN), "--out", str(out), "--recalibrate"]) == 0
    assert "all up to date" in capsys.readouterr().err
    # A later registration (here: registration.json moved by 1 mm) makes recalibrated/ stale: the report
    # says so instead of comparing a re-scan that belongs to another pose.
    doc = json.loads((out / "registration.json").read_text())
    doc["mri_T_base"][0][3] += 0.001
    (out / "registration.json").write_text(json.dumps(doc))
    report = write_report(out).read_text()
    section = report[report.index("## Recalibration"):]
    assert "is not compared" in section and "1.00 mm" in section and "| mean confidence" not in section
    what_ran = report[report.index("## What ran"):report.index("## Plan")]
    assert "| rescan |" not in what_ran and "| scan |" in what_ran
