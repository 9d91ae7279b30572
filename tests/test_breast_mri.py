"""The synthetic breast MRI: tissues present, skin thickness, T1 contrast, reproducibility, NIfTI files."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest
import trimesh
from skimage.measure import marching_cubes

from acquisition.breast_mri import (BreastMRIParams, body_signed_distance_m, synthesize_breast_mri,
                                    write_breast_mri)
from acquisition.tissue import LABEL, TISSUE_NAMES
from pipeline.params import ConfigError, build

REQUIRED = ("air", "skin", "fat", "fibroglandular", "cyst", "lesion", "muscle", "bone")


def coarse(voxel_size_m: float = 0.0015, **overrides) -> BreastMRIParams:
    return build(BreastMRIParams, {"voxel_size_m": voxel_size_m, **overrides})


@pytest.fixture(scope="module")
def mri():
    return synthesize_breast_mri(coarse(), seed=3)


def _axes(mri):
    return [mri.origin_m[a] + mri.spacing_m[a] * np.arange(mri.labels.shape[2 - a]) for a in range(3)]


def test_every_required_tissue_is_labelled(mri):
    present = {TISSUE_NAMES[v] for v in np.unique(mri.labels)}
    assert set(REQUIRED) <= present
    x, y, z = _axes(mri)
    hanging = mri.labels[z < 0]
    assert not np.isin(hanging, [LABEL["muscle"], LABEL["bone"]]).any()  # the chest wall is above the bed
    assert np.any(mri.labels[z > 0.02] == LABEL["bone"])


def test_skin_is_1_5_mm_thick(mri):
    params = coarse()
    x, y, z = _axes(mri)
    below = z < -0.005
    h = params.voxel_size_m
    skin_volume = np.count_nonzero(mri.labels[below] == LABEL["skin"]) * h ** 3
    # area of the true outer surface (the teardrop, below z = -5 mm), from its smooth distance field
    distance = body_signed_distance_m(params, x[None, None, :], y[None, :, None], z[:, None, None])
    distance[~below] = 1.0
    vertices, faces, _, _ = marching_cubes(np.pad(distance, 1, constant_values=1.0), 0.0, spacing=(h, h, h))
    surface = trimesh.Trimesh(vertices, faces)
    area = surface.area_faces[surface.triangles_center[:, 0] - h + z[0] < -0.005 - h / 2].sum()
    assert skin_volume / area == pytest.approx(0.0015, rel=0.1)


def test_t1_contrast_fat_bright_glandular_intermediate_muscle_darker(mri):
    median = {name: float(np.median(mri.image[mri.labels == LABEL[name]])) for name in REQUIRED}
    assert median["fat"] > median["fibroglandular"] > median["muscle"]
    assert median["cyst"] < median["fibroglandular"]
    assert median["air"] < 0.1 * median["fat"]
    # Rician noise: no negative magnitude, and air is not exactly zero
    assert mri.image.min() >= 0 and median["air"] > 0


def test_bias_field_is_smooth_and_multiplicative():
    flat = synthesize_breast_mri(coarse(bias_amplitude=0.0, noise_fraction=0.0), seed=1)
    biased = synthesize_breast_mri(coarse(bias_amplitude=0.3, noise_fraction=0.0), seed=1)
    fat = flat.labels == LABEL["fat"]
    ratio = biased.image[fat] / flat.image[fat]
    assert 0.3 < ratio.min() and ratio.max() < 3 and ratio.std() > 0.02
    # smooth: fat voxels next to each other (along x) see almost the same bias
    both = fat[..., 1:] & fat[..., :-1]
    r = np.where(fat, biased.image / np.maximum(flat.image, 1e-6), np.nan)
    assert np.nanmax(np.abs(r[..., 1:][both] - r[..., :-1][both])) < 0.02


def test_reproducible_for_a_seed_and_different_for_another():
    a, b = synthesize_breast_mri(coarse(0.002), seed=7), synthesize_breast_mri(coarse(0.002), seed=7)
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.image, b.image)
    c = synthesize_breast_mri(coarse(0.002), seed=8)
    assert not np.array_equal(a.labels == LABEL["fibroglandular"], c.labels == LABEL["fibroglandular"])


def test_a_seed_gives_the_same_anatomy_at_another_voxel_size(mri):
    fine = synthesize_breast_mri(coarse(0.001), seed=3)
    points = np.stack(np.meshgrid(*_axes(mri), indexing="ij"), axis=-1).reshape(-1, 3)  # the coarse voxels
    ijk = np.rint((points - fine.origin_m) / fine.spacing_m).astype(int)
    inside = np.all((ijk >= 0) & (ijk < fine.labels.shape[::-1]), axis=1)
    fine_labels = fine.labels[ijk[inside, 2], ijk[inside, 1], ijk[inside, 0]]
    coarse_labels = mri.labels.transpose(2, 1, 0).reshape(-1)[inside]
    glandular = (coarse_labels == LABEL["fibroglandular"]) | (fine_labels == LABEL["fibroglandular"])
    assert np.mean(coarse_labels[glandular] == fine_labels[glandular]) > 0.8  # differences: partial volume


def test_landmarks(mri):
    for name in ("cyst", "lesion"):
        assert LABEL[name] == _label_at(mri, mri.landmarks_m[name])
    params = coarse()
    for name in ("nipple", "fiducial_1", "fiducial_2", "fiducial_3", "fiducial_4"):
        point = mri.landmarks_m[name]
        assert abs(body_signed_distance_m(params, *point)) < 1e-9  # on the outer skin


def _label_at(mri, point):
    i, j, k = np.rint((point - mri.origin_m) / mri.spacing_m).astype(int)
    return mri.labels[k, j, i]


def test_nifti_files_open_with_the_geometry_in_millimetres(tmp_path):
    params = coarse(0.002)
    files = write_breast_mri(tmp_path, params, seed=2)
    mri = synthesize_breast_mri(params, seed=2)
    image, labels = nib.load(files.image), nib.load(files.labels)
    assert image.header.get_xyzt_units()[0] == "mm"
    np.testing.assert_array_equal(np.asarray(labels.dataobj).transpose(2, 1, 0), mri.labels)
    np.testing.assert_array_equal(np.asarray(image.dataobj).transpose(2, 1, 0), np.rint(mri.image))
    # the affine puts voxel (i, j, k) at origin + spacing * index, in mm
    ijk = np.array([5, 7, 9, 1.0])
    np.testing.assert_allclose(image.affine @ ijk, [*((mri.origin_m + 0.002 * ijk[:3]) * 1e3), 1])
    landmarks = json.loads(files.landmarks.read_text())
    np.testing.assert_allclose(landmarks["cyst"], np.array(params.cyst_center_m) * 1e3, atol=0.5)  # centroid
    table = files.color_table.read_text()
    for name in REQUIRED:
        assert f"{LABEL[name]} {name} " in table


def test_inclusion_outside_the_breast_is_refused():
    with pytest.raises(ConfigError, match="cyst_center_m"):
        build(BreastMRIParams, {"cyst_center_m": [0.0, 0.0, -0.2]})


def test_rbus_breast_mri_writes_the_files(tmp_path, capsys):
    import argparse

    from pipeline.commands import breast_mri as command

    config = tmp_path / "coarse.toml"
    config.write_text("seed = 5\n[tissue.breast_mri]\nvoxel_size_m = 0.002\n")
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    assert command.run(parser.parse_args(["--out", str(tmp_path / "mri"), "--config", str(config)])) == 0
    printed = capsys.readouterr().out.split()
    assert printed[0].endswith("breast_mri.nii.gz") and len(printed) == 4
    expected = synthesize_breast_mri(coarse(0.002), seed=5)
    np.testing.assert_array_equal(np.asarray(nib.load(printed[1]).dataobj).transpose(2, 1, 0), expected.labels)
