"""The planned phantom the closed-loop tests scan: the config's tissue model at its true pose, planned there."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from acquisition.placement import true_base_T_phantom
from acquisition.tissue import TissueModel
from acquisition.tissue_models import load_tissue_model
from pipeline.config import RunConfig
from pipeline.stages.plan import make_plan
from pipeline.store.plan import Plan


# A short phantom scan (6 cm line, 12 Hz images) for tests that need a whole scan.h5 quickly: the
# config file's text, over the default config.
SHORT_SCAN_TOML = """
[plan]
length_m = 0.06
centre_m = [0.0, -0.06]
[scan]
image_rate_hz = 12.0
"""


class PlannedPhantom(NamedTuple):
    """tissue: the config's tissue model; true_base_T_phantom (4, 4): its true pose ([placement]);
    plan: ``[plan]`` on its skin at that pose (no calibration error), carrying the true pose."""

    tissue: TissueModel
    true_base_T_phantom: np.ndarray
    plan: Plan


def planned_phantom(cfg: RunConfig) -> PlannedPhantom:
    """The tissue model, true pose and plan of ``cfg`` (the scan stage's inputs with a perfect calibration)."""
    tissue = load_tissue_model(cfg)
    truth = true_base_T_phantom(cfg.placement)
    plan = make_plan(tissue.surface_vertices_m, tissue.surface_faces, cfg.plan, truth, true_base_T_phantom=truth)
    return PlannedPhantom(tissue, truth, plan)


def short_scan(folder) -> tuple[RunConfig, PlannedPhantom]:
    """:data:`SHORT_SCAN_TOML` written to ``folder``/config.toml, loaded, and its planned phantom."""
    from pipeline.config import load_config
    (folder / "config.toml").write_text(SHORT_SCAN_TOML)
    cfg = load_config(folder / "config.toml")
    return cfg, planned_phantom(cfg)
