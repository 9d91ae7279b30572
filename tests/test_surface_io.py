"""A user's own surface files: meshes in mm or m, MRI volumes, repairs reported, bad input refused."""

from __future__ import annotations

import re

import nrrd
import numpy as np
import pytest
import trimesh

from acquisition.breast_mri import BreastMRIParams, synthesize_breast_mri, write_breast_mri
from acquisition.mesh_repair import MeshError, repair_surface
from acquisition.paper_phantom import PHANTOM_STL, PaperPhantomParams, phantom_mesh
from acquisition.skin_surface import SkinSurfaceParams
from acquisition.surface_io import load_surface
from pipeline.errors import InputError
from pipeline.params import build

SPHERE = trimesh.creation.icosphere(subdivisions=3, radius=40.0)  # mm


def write_obj(path, vertices, faces):
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def is_closed_outward(vertices, faces):
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    return mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def test_phantom_stl_reads_in_millimetres(capsys):
    vertices, faces = load_surface(PHANTOM_STL)
    expected, expected_faces = phantom_mesh(PaperPhantomParams())
    assert len(faces) == len(expected_faces)
    np.testing.assert_allclose(vertices.min(0), expected.min(0), atol=1e-7)
    np.testing.assert_allclose(vertices.max(0), expected.max(0), atol=1e-7)
    assert is_closed_outward(vertices, faces)
    assert capsys.readouterr().err == ""  # a clean CAD mesh needs no repair


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_each_mesh_format_and_the_metre_option(tmp_path, suffix):
    path = tmp_path / f"sphere{suffix}"
    SPHERE.export(path)
    vertices, faces = load_surface(path)
    assert np.linalg.norm(vertices, axis=1).max() == pytest.approx(0.040, rel=1e-6)
    metres = tmp_path / f"sphere_m{suffix}"
    trimesh.Trimesh(SPHERE.vertices * 1e-3, SPHERE.faces).export(metres)
    vertices_m, _ = load_surface(metres, units="m")
    np.testing.assert_allclose(np.sort(vertices_m, axis=0), np.sort(vertices, axis=0), atol=1e-7)


def test_a_mesh_in_the_wrong_unit_is_refused_with_the_fix(tmp_path):
    path = tmp_path / "metres.stl"
    trimesh.Trimesh(SPHERE.vertices * 1e-3, SPHERE.faces).export(path)
    with pytest.raises(InputError, match="units='m'"):
        load_surface(path)
    with pytest.raises(InputError, match="units='mm'"):
        load_surface(PHANTOM_STL, units="m")
    with pytest.raises(InputError, match="'mm'"):
        load_surface(PHANTOM_STL, units="inch")


def test_unknown_extension_missing_file_and_empty_mesh_are_refused(tmp_path, monkeypatch):
    odd = tmp_path / "surface.xyz"
    odd.write_text("1 2 3\n")
    with pytest.raises(InputError, match="unknown surface file type '.xyz'"):
        load_surface(odd)
    with pytest.raises(FileNotFoundError) as absolute:
        load_surface(tmp_path / "absent.stl")
    assert "relative path" not in str(absolute.value)
    monkeypatch.chdir(tmp_path)   # a relative path: the message says which folder it was looked for in
    with pytest.raises(FileNotFoundError, match=f"read from the current folder, {re.escape(str(tmp_path))}"):
        load_surface("data/absent.stl")
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    with pytest.raises(MeshError, match="empty"):
        load_surface(empty)


def test_nan_vertices_are_refused(tmp_path):
    vertices = SPHERE.vertices.copy()
    vertices[3] = np.nan
    with pytest.raises(MeshError, match="NaN"):
        repair_surface(vertices, SPHERE.faces)
    path = tmp_path / "nan.stl"
    trimesh.Trimesh(vertices, SPHERE.faces, process=False).export(path)
    with pytest.raises(MeshError, match="NaN"):
        load_surface(path)


def test_degenerate_duplicate_and_stray_pieces_are_repaired_and_reported(tmp_path, capsys):
    far = trimesh.creation.icosphere(subdivisions=1, radius=2.0)
    vertices = np.concatenate([SPHERE.vertices, far.vertices + 200.0])
    faces = np.concatenate([SPHERE.faces, SPHERE.faces[:5], far.faces + len(SPHERE.vertices),
                            [[0, 0, 1]]])  # duplicates, a stray piece, a degenerate triangle
    vertices_m, faces_out = load_surface(write_obj(tmp_path / "messy.obj", vertices, faces))
    assert is_closed_outward(vertices_m, faces_out) and len(faces_out) == len(SPHERE.faces)
    report = capsys.readouterr().err
    for word in ("degenerate", "duplicate", "largest of 2"):
        assert word in report


def test_holes_are_closed_and_winding_fixed():
    sphere = SPHERE.copy()
    cap = sphere.triangles_center[:, 2] > 30.0  # cut the top off: one big boundary loop
    faces = sphere.faces[~cap].copy()
    faces[::7] = faces[::7, ::-1]  # and wind some triangles the wrong way
    repaired = repair_surface(sphere.vertices, faces, "cut sphere")
    assert is_closed_outward(repaired.vertices, repaired.faces)
    assert any("closed 1 hole" in r for r in repaired.repairs)
    assert any("re-wound" in r for r in repaired.repairs)
    # the fan cap spans the cut: the volume is that of the sphere less a cap ~10 mm high
    truncated = 4 / 3 * np.pi * 40.0 ** 3 - np.pi * 10.0 ** 2 * (3 * 40.0 - 10.0) / 3
    assert trimesh.Trimesh(repaired.vertices, repaired.faces).volume == pytest.approx(truncated, rel=0.02)


def test_an_inside_out_mesh_is_turned_outward():
    repaired = repair_surface(SPHERE.vertices, SPHERE.faces[:, ::-1])
    assert is_closed_outward(repaired.vertices, repaired.faces)
    assert repaired.repairs == ("turned the inside-out surface outward",)


def test_non_manifold_edges_are_refused_with_the_fix():
    a, b = SPHERE.faces[0][:2]
    vertices = np.concatenate([SPHERE.vertices, [[0.0, 0.0, 100.0]]])
    faces = np.concatenate([SPHERE.faces, [[a, b, len(SPHERE.vertices)]]])  # a fin on an edge: 3 triangles
    with pytest.raises(MeshError, match="non-manifold.*MeshLab"):
        repair_surface(vertices, faces)


@pytest.fixture(scope="module")
def mri_files(tmp_path_factory):
    params = build(BreastMRIParams, {"voxel_size_m": 0.002})
    return write_breast_mri(tmp_path_factory.mktemp("mri"), params, seed=0), synthesize_breast_mri(params, 0)


def test_nifti_and_nrrd_volumes_give_the_same_skin(mri_files, tmp_path):
    files, mri = mri_files
    crop = SkinSurfaceParams(crop_z_m=-0.002)
    vertices, faces = load_surface(files.image, skin=crop)
    assert is_closed_outward(vertices, faces)
    assert vertices[:, 2].min() == pytest.approx(-0.110, abs=0.002)  # the nipple, 110 mm below the bed
    lps = mri.affine_mm.copy()
    lps[:2] *= -1  # the same voxels in a left-posterior-superior NRRD
    data = np.rint(mri.image.transpose(2, 1, 0)).astype(np.int16)
    path = tmp_path / "breast.nrrd"
    nrrd.write(str(path), data, {"space": "left-posterior-superior", "space directions": lps[:3, :3].T,
                                 "space origin": lps[:3, 3]})
    vertices_nrrd, faces_nrrd = load_surface(path, skin=crop)
    np.testing.assert_allclose(vertices_nrrd, vertices, atol=1e-9)
    np.testing.assert_array_equal(faces_nrrd, faces)


def test_a_2d_volume_is_refused(tmp_path):
    path = tmp_path / "slice.nrrd"
    nrrd.write(str(path), np.zeros((10, 10), np.int16), {"spacings": [1.0, 1.0]})
    with pytest.raises(MeshError, match="3 spatial axes"):
        load_surface(path)


def test_truncated_and_foreign_mesh_files_are_refused_as_such(tmp_path):
    """trimesh reads a cut-off or foreign .stl as an empty mesh (reported as 'the mesh is empty') and a
    cut-off ASCII PLY as the part before the cut (planned on as if whole, or refused for some later
    symptom): each is refused as truncated / not an STL, and the whole files still read."""
    data = PHANTOM_STL.read_bytes()
    cut = tmp_path / "cut.stl"
    cut.write_bytes(data[:100_000])
    with pytest.raises(MeshError, match=r"not a complete binary STL: its header counts 33680 triangles.*truncated"):
        load_surface(cut)
    mesh = trimesh.load(PHANTOM_STL)
    ascii_stl = tmp_path / "ascii.stl"
    mesh.export(ascii_stl, file_type="stl_ascii")
    assert len(load_surface(ascii_stl)[1]) == 33680
    ascii_stl.write_bytes(ascii_stl.read_bytes()[:len(ascii_stl.read_bytes()) * 9 // 10])
    with pytest.raises(MeshError, match="ends before its closing 'endsolid' line: the file is truncated"):
        load_surface(ascii_stl)
    text = tmp_path / "notes.stl"
    text.write_text("hello, this is not a mesh\n")
    with pytest.raises(MeshError, match="not an STL file"):
        load_surface(text)
    noise = tmp_path / "noise.stl"
    noise.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(MeshError, match="truncated or not an STL at all"):
        load_surface(noise)
    empty = tmp_path / "empty.stl"
    empty.write_bytes(b"")
    with pytest.raises(MeshError, match="the file is empty"):
        load_surface(empty)
    ply = tmp_path / "ascii.ply"
    ply.write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="ascii"))
    assert len(load_surface(ply)[1]) == 33680
    ply.write_bytes(ply.read_bytes()[:len(ply.read_bytes()) * 9 // 10])
    with pytest.raises(MeshError, match=r"holds only \d+ of 33680 faces its header declares: the file is truncated"):
        load_surface(ply)
