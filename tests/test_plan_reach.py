"""plan.drop_unreachable: the plan stage leaves out what the robot cannot reach, exactly as the scan checks it."""

import dataclasses

import numpy as np

from acquisition.placement import true_base_T_phantom
from acquisition.reachability import check_path
from acquisition.robot_model import HOME_Q, RobotModel
from acquisition.tissue_models import load_tissue_model
from acquisition.trajectory import along_axis
from pipeline.config import PHANTOM_CONFIG, load_config
from pipeline.report import _plan_section
from pipeline.stages.plan import drop_unreachable, make_plan
from pipeline.store.plan import read_plan, write_plan
from pipeline.summary import plan_figures


def test_unreachable_end_of_a_line_is_dropped_and_the_rest_passes_the_scan_check(tmp_path):
    cfg = load_config(PHANTOM_CONFIG)
    # the phantom moved 0.5 m sideways: the far part of a 140 mm line along y is out of the arm's reach
    cfg = dataclasses.replace(cfg, placement=dataclasses.replace(cfg.placement, translation_m=(0.55, 0.5, 0.8)),
                              plan=dataclasses.replace(cfg.plan, length_m=0.14, drop_unreachable=True))
    tissue = load_tissue_model(cfg)
    plan = make_plan(tissue.surface_vertices_m, tissue.surface_faces, cfg.plan, true_base_T_phantom(cfg.placement))
    kept = drop_unreachable(plan, cfg)
    assert 10 < len(kept) < len(plan)
    # the reasons travel with the plan, through plan.h5, into the report's plan section
    assert sum(kept.dropped.values()) == len(plan) - len(kept) and any("reach" in why for why in kept.dropped)
    path = write_plan(tmp_path / "plan.h5", kept)
    assert read_plan(path).dropped == kept.dropped
    row = next(line for line in _plan_section(kept, plan_figures(kept), tmp_path) if "left out" in line)
    assert f"| {len(plan) - len(kept)}: " in row
    y = kept.phantom_T_probe[:, 1, 3]
    assert y.max() < plan.phantom_T_probe[:, 1, 3].max() - 0.02     # the far (+y) end is gone
    # passes renumbered 0..k, arc length continuous over the passes and increasing within each
    assert np.array_equal(np.unique(kept.segment), np.arange(kept.segment.max() + 1))
    same = np.diff(kept.segment) == 0
    assert np.all(np.diff(kept.segment) >= 0) and np.all(np.diff(kept.s)[same] > 0)
    assert np.all(np.diff(kept.s)[~same] == 0)
    # the scan stage's check (start pose above the first waypoint, servo bound) accepts every waypoint
    robot = RobotModel()
    bound = cfg.servo.max_translation_m
    reach = dataclasses.replace(cfg.reachability, check_offsets_m=(-bound, 0.0, bound))
    start = along_axis(kept.base_T_probe[0], -(cfg.trajectory.approach_height_m + cfg.scan.start_clearance_m))
    q_start = check_path(robot.model, robot.data, robot.probe_frame, start[None], np.zeros(1), HOME_Q,
                         dataclasses.replace(reach, check_offsets_m=(0.0,)))[0]
    assert len(check_path(robot.model, robot.data, robot.probe_frame, kept.base_T_probe, kept.s, q_start, reach)) == len(kept)
