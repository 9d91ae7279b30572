"""Degenerate input: too few contact points, or a patch that cannot fix all six degrees of freedom, is
reported as under-constrained with the free directions named, and the estimate keeps the assumed pose
there instead of returning whatever ICP slid to."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline import se3
from registration.contact_points import ContactPoints
from registration.observability import analyse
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


def _cap(rng, n=2000, scale=0.06):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] < -0.3] * [1.0, 0.85, 1.3]
    normals = d / np.array([1.0, 0.85, 1.3]) ** 2
    return scale * d + [0.55, 0, 0.85], normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_directions_the_noise_leaves_loose_are_free():
    """A weakly curved direction is fixed by many frames with a small residual, not by a few noisy ones."""
    points, normals = _cap(np.random.default_rng(6))
    assert analyse(points, normals, residual_m=2e-4, n_independent=1000).constrained
    loose = analyse(points, normals, residual_m=2e-3, n_independent=5)
    assert not loose.constrained and "fixed only to" in loose.reason
    assert all(d.predicted_error_m > 0 for d in loose.free)


def test_a_small_patch_leaves_its_rotations_free():
    points, normals = _cap(np.random.default_rng(7), scale=0.012)
    obs = analyse(points, normals, min_radius_m=0.02)
    assert not obs.constrained and "RMS radius" in obs.reason
    free = obs.eigenvectors[:, obs.free_mask]
    for axis in np.eye(3):                                 # the rotations about the centroid are (mostly) free
        twist = np.concatenate([np.zeros(3), axis])
        assert np.linalg.norm(free.T @ twist) > 0.8
    assert "rotation" in {d.kind for d in obs.free}
    assert analyse(points, normals).constrained
