"""Degenerate input: too few contact points, or a patch that cannot fix all six degrees of freedom, is
reported as under-constrained with the free directions named, and the estimate keeps the assumed pose
there instead of returning whatever ICP slid to."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline import se3
from registration.contact_points import ContactPoints
from registration.observability import analyse, restrict_update
from registration.register import RegisterParams, register_contacts
from registration.skin_target import SkinTarget


def _contacts(points: np.ndarray, outward: np.ndarray) -> ContactPoints:
    n = len(points)
    return ContactPoints(points, points, -outward, np.arange(n), np.zeros(n, int), np.zeros(n), "none", 1.0)


def _flat_patch(rng, n=600):
    p = np.c_[rng.uniform(0.50, 0.60, n), rng.uniform(-0.04, 0.04, n), np.full(n, 0.75) + rng.normal(0, 2e-4, n)]
    return p, np.tile([0.0, 0.0, -1.0], (n, 1))


def test_flat_patch_frees_two_translations_and_the_normal_rotation():
    obs = analyse(*_flat_patch(np.random.default_rng(0)))
    assert not obs.constrained and "too flat" in obs.reason
    kinds = sorted((d.kind, int(np.argmax(np.abs(d.axis)))) for d in obs.free)
    assert kinds == [("rotation", 2), ("translation", 0), ("translation", 1)]
    for d in obs.free:
        assert np.max(np.abs(d.axis)) > 0.999
    text = " / ".join(d.describe() for d in obs.free)
    assert "translation along" in text and "~ +x" in text and "~ +y" in text and "rotation about" in text


def test_cylinder_frees_the_slide_along_and_the_turn_about_its_axis():
    rng = np.random.default_rng(1)
    theta, y = rng.uniform(-0.9, 0.9, 800), rng.uniform(-0.05, 0.05, 800)
    centre = np.array([0.55, 0.0, 0.86])
    outward = np.c_[np.sin(theta), np.zeros_like(theta), -np.cos(theta)]
    points = centre + 0.06 * outward + np.c_[np.zeros_like(y), y, np.zeros_like(y)]
    obs = analyse(points, outward)
    assert not obs.constrained and len(obs.free) == 2
    slide, turn = sorted(obs.free, key=lambda d: d.kind != "translation")
    assert slide.kind == "translation" and abs(slide.axis[1]) > 0.999
    assert turn.kind == "rotation" and abs(turn.axis[1]) > 0.999
    # the axis passes through the cylinder's axis line (x, z of the centre), not the points' centroid
    assert turn.point_m[0] == pytest.approx(centre[0], abs=1e-4) and turn.point_m[2] == pytest.approx(centre[2], abs=1e-4)


def test_dome_is_constrained():
    rng = np.random.default_rng(2)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] < -0.3] * [1.0, 0.85, 1.3]             # an ellipsoidal cap, not a sphere
    n = d / np.array([1.0, 0.85, 1.3]) ** 2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    obs = analyse(0.06 * d + [0.55, 0, 0.85], n)
    assert obs.constrained and obs.free == () and np.isfinite(obs.condition_number)


def test_too_few_points_keeps_the_assumed_pose():
    box = trimesh.creation.box(extents=(0.3, 0.3, 0.1))
    target = SkinTarget(box.vertices, box.faces)
    rng = np.random.default_rng(3)
    points = np.c_[rng.uniform(-0.05, 0.05, 20), rng.uniform(-0.05, 0.05, 20), np.full(20, -0.05)]
    assumed = se3.make(translation=(0.002, 0.0, 0.001))
    reg = register_contacts(_contacts(points, np.tile([0, 0, -1.0], (20, 1))), target, assumed, RegisterParams())
    assert reg.status == "under-constrained"
    assert "only 20 contact points" in reg.observability.reason
    np.testing.assert_allclose(reg.mri_T_base, assumed)


def test_flat_patch_registration_fixes_only_what_it_can():
    """Contacts on the flat bottom of a box, assumed pose off by 3 mm along the normal and 5 mm / 4 deg in
    the free directions: the normal offset is corrected, the free directions stay as assumed."""
    box = trimesh.creation.box(extents=(0.3, 0.3, 0.1))
    target = SkinTarget(box.vertices, box.faces)
    rng = np.random.default_rng(4)
    n = 800
    truth_points = np.c_[rng.uniform(-0.05, 0.05, n), rng.uniform(-0.05, 0.05, n), np.full(n, -0.05)]
    mri_T_base_true = np.eye(4)                            # base = box frame
    points = truth_points + rng.normal(0, 1e-4, (n, 3))
    slip = se3.make(se3.rotation_about([0, 0, 1], np.deg2rad(4.0)), (0.005, 0.0, 0.0))
    assumed = slip @ se3.make(translation=(0.0, 0.0, 0.003)) @ mri_T_base_true
    reg = register_contacts(_contacts(points, np.tile([0, 0, -1.0], (n, 1))), target, assumed, RegisterParams())
    assert reg.status == "under-constrained"
    assert len(reg.observability.free) == 3
    mapped = se3.apply(reg.mri_T_base, points)
    assert np.abs(mapped[:, 2] + 0.05).max() < 5e-4        # normal direction fixed: back on the face
    # free directions: the in-plane slip and turn of the assumed pose are kept, not replaced
    np.testing.assert_allclose(reg.mri_T_base[:2, :2], assumed[:2, :2], atol=1e-6)
    np.testing.assert_allclose(reg.mri_T_base[:2, 3], assumed[:2, 3], atol=1e-5)


def test_restrict_update_keeps_everything_when_nothing_is_free():
    rng = np.random.default_rng(5)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    obs = analyse(0.05 * d * [1, 0.8, 1.2], d)
    estimate = se3.make(se3.rotation_about([1, 2, 3], 0.1), (0.01, -0.02, 0.03))
    np.testing.assert_allclose(restrict_update(estimate, np.eye(4), obs), estimate, atol=1e-12)
