"""The experiment table's shape and arithmetic, and its figures, on hand-made summaries."""

import json

import numpy as np
import pytest

from acquisition.experiment_table import experiment_table, plot_figures, table_markdown, write_table


def _summary(path, servo, rep, c, force, indent_mm, contact=1.0, n=50):
    s = np.linspace(0, 0.1, n)
    return {"path": path, "mode": "with" if servo else "without", "repetition": rep, "s_m": s, "c_mean": np.full(n, c),
            "adj_z_m": s * 0.01 * rep, "adj_theta_rad": np.zeros(n), "force_n": np.full(n, force),
            "indentation_m": np.full(n, indent_mm * 1e-3), "contact": np.full(n, contact),
            "lag_m": np.linspace(0.0, 0.002 + 0.001 * rep, n), "lag_rad": np.full(n, np.radians(1.0 + rep))}


def test_table_shape_and_values(tmp_path):
    runs = []
    for rep in range(2):
        runs.append(_summary(1, False, rep, 0.4 + 0.1 * rep, 3.0 + rep, 4.0, contact=0.2))
        runs.append(_summary(1, True, rep, 0.6, 2.0, 2.0))
    table = experiment_table(runs)
    (entry,) = table["paths"]
    assert entry["path"] == 1
    assert entry["without"]["mean_confidence"] == pytest.approx(0.45)
    assert entry["with"]["mean_confidence"] == pytest.approx(0.6)
    assert entry["difference_pct"] == pytest.approx((0.6 - 0.45) / 0.45 * 100)
    assert entry["without"]["force_mean_n"] == pytest.approx(3.5)
    assert entry["without"]["force_max_n"] == pytest.approx(4.0)
    assert entry["with"]["indentation_mean_mm"] == pytest.approx(2.0)
    assert entry["without"]["contact_frames_pct"] == 0 and entry["with"]["contact_frames_pct"] == 100
    assert entry["with"]["lag_max_mm"] == pytest.approx(3.0) and entry["with"]["lag_max_deg"] == pytest.approx(2.0)
    js, md = write_table(table, tmp_path)
    assert json.loads(js.read_text()) == {"paths": [{"path": 1, "without": entry["without"], "with": entry["with"],
                                                     "difference_pct": entry["difference_pct"]}]}
    assert md.read_text().count("\n") == 4 and "+33.3" in table_markdown(table)
    runs.append(dict(_summary(1, True, 0, 0.9, 1.0, 1.0), mode="with_pd_ff"))
    assert experiment_table(runs)["paths"][0]["difference_pct_with_pd_ff"] == pytest.approx((0.9 - 0.45) / 0.45 * 100)
    pd_ff = json.loads(write_table(experiment_table(runs), tmp_path)[1].read_text())["paths"][0]
    assert pd_ff["with"]["mean_confidence"] == pytest.approx(0.9)
    pngs = plot_figures(runs, tmp_path)
    assert [p.name for p in pngs] == ["path1.png"] and pngs[0].stat().st_size > 10_000
