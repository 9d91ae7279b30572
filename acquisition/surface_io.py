"""A user's own surface: a mesh (STL, OBJ, PLY) or an MRI volume (NIfTI, NRRD) as a closed skin mesh.

``load_surface(path)`` returns the skin as ``(vertices_m, faces)`` in metres, watertight and outward
oriented. Meshes are read in millimetres (what CAD and MRI tools write; ``units="m"`` otherwise) and
repaired where that is unambiguous (:mod:`acquisition.mesh_repair`; the repairs are reported on stderr),
and refused when the file is cut off (a binary STL shorter than its triangle count, an ASCII STL without
``endsolid``, a PLY with fewer elements than its header) or is not a mesh;
MRI volumes are segmented from their intensities (:mod:`acquisition.skin_surface`) in their world frame:
the NIfTI affine, or the NRRD space directions and origin (LPS spaces turned to RAS like NIfTI).
"""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import nrrd
import numpy as np
import trimesh

from acquisition.mesh_repair import MeshError, repair_surface
from acquisition.skin_surface import SkinSurfaceParams, extract_skin_surface
from pipeline.errors import InputError
from pipeline.progress import say

MESH_SUFFIXES = (".stl", ".obj", ".ply")
VOLUME_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr")
UNIT_SCALE = {"mm": 1e-3, "m": 1.0}
PLAUSIBLE_EXTENT_M = (0.005, 3.0)  # a scanned body part is between 5 mm and 3 m across
LPS_SPACES = ("left-posterior-superior", "LPS")
NIFTI_UNIT_SCALE_MM = {"mm": 1.0, "meter": 1e3, "micron": 1e-3, "unknown": 1.0}


def suffix_of(path: Path) -> str:
    """The file's type suffix, lower case, with ``.nii.gz`` kept whole."""
    name = path.name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else path.suffix.lower()


def load_surface(path: str | Path, units: str = "mm",
                 skin: SkinSurfaceParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a skin surface from a mesh or MRI file.

    Parameters
    ----------
    path : an ``.stl``, ``.obj``, ``.ply`` mesh or a ``.nii``, ``.nii.gz``, ``.nrrd``, ``.nhdr`` volume.
    units : length unit of mesh coordinates, ``"mm"`` (default) or ``"m"``; volumes carry their own.
    skin : how to segment an MRI volume (crop plane, smoothing, face budget).

    Returns
    -------
    vertices_m : (V, 3) float64, metres.
    faces : (F, 3) int64, outward oriented, watertight.
    """
    path = Path(path)
    if units not in UNIT_SCALE:
        raise InputError(f"units={units!r} is not known; use 'mm' (the default, what CAD and MRI tools "
                         f"write) or 'm'")
    if not path.is_file():
        where = "" if path.is_absolute() else f" (a relative path is read from the current folder, {Path.cwd()})"
        raise FileNotFoundError(f"surface file {path} does not exist{where}; pass an existing STL/OBJ/PLY mesh "
                                f"or NIfTI/NRRD volume")
    suffix = suffix_of(path)
    if suffix in VOLUME_SUFFIXES:
        image, affine_mm = read_volume(path)
        surface = extract_skin_surface(image, affine_mm, skin)
        vertices, faces, repairs = surface.vertices_m, surface.faces, surface.repairs
    elif suffix in MESH_SUFFIXES:
        vertices, faces = read_mesh(path)
        repaired = repair_surface(vertices * UNIT_SCALE[units], faces, str(path))
        vertices, faces, repairs = repaired.vertices, repaired.faces, repaired.repairs
    else:
        raise InputError(f"{path}: unknown surface file type {suffix or '(none)'!r}; pass a mesh "
                         f"({', '.join(MESH_SUFFIXES)}) or an MRI volume ({', '.join(VOLUME_SUFFIXES)})")
    extent = float(np.max(np.ptp(vertices, axis=0)))
    lo, hi = PLAUSIBLE_EXTENT_M
    if not lo <= extent <= hi:
        other = "m" if units == "mm" else "mm"
        hint = f"if its coordinates are in {other}, pass units='{other}'" if suffix in MESH_SUFFIXES else \
            "check the volume's voxel spacing in its header"
        raise InputError(f"{path}: the surface is {extent:.3g} m across, not a body part ({lo}-{hi} m); {hint}")
    if repairs:
        say(f"{path.name}: " + "; ".join(repairs))
    return vertices, faces


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Raw vertices and triangles of a mesh file (no processing); several bodies are concatenated.

    A truncated STL or PLY, or another file renamed to .stl, is refused with what is wrong: trimesh reads
    a cut-off or foreign STL as an empty mesh and a cut-off ASCII PLY as the part before the cut."""
    suffix = suffix_of(path)
    if suffix == ".stl":
        _check_stl(path)
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on malformed files
        raise MeshError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc}); export it again as "
                        f"STL, OBJ or PLY") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshError(f"{path}: the mesh is empty (no triangles); export the skin surface as a "
                        f"triangle mesh (STL, OBJ or PLY)")
    if suffix == ".ply":
        _check_ply_counts(path, len(loaded.vertices), len(loaded.faces))
    return np.asarray(loaded.vertices, float), np.asarray(loaded.faces, np.int64)


STL_HEADER_BYTES, STL_TRIANGLE_BYTES = 84, 50   # binary STL: 80-byte header, uint32 count, 50 bytes a triangle


def _check_stl(path: Path) -> None:
    """Refuse a binary STL shorter than its triangle count says, an ASCII STL without its closing
    ``endsolid``, and a file that is neither."""
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(STL_HEADER_BYTES)
        f.seek(max(0, size - 1024))
        tail = f.read()
    if len(head) == STL_HEADER_BYTES:
        count = int(np.frombuffer(head[80:84], "<u4")[0])
        needed = STL_HEADER_BYTES + STL_TRIANGLE_BYTES * count
        if size == needed:
            return  # binary, whatever its header text says ('solid ...' included)
    else:
        count, needed = None, None
    if head.lstrip().lower().startswith(b"solid"):
        if b"endsolid" not in tail.lower():
            raise MeshError(f"{path}: an ASCII STL that ends before its closing 'endsolid' line: the file is "
                            f"truncated; copy or export it again")
        return
    if size == 0:
        raise MeshError(f"{path}: the file is empty (0 bytes); copy or export the skin surface again")
    if count is not None and size < needed:
        raise MeshError(f"{path}: not a complete binary STL: its header counts {count} triangles, which need "
                        f"{needed} bytes, and the file has {size}; it is truncated or not an STL at all "
                        f"(an ASCII STL starts with 'solid'): copy or export it again as STL, OBJ or PLY")
    if count is not None:
        return  # binary with bytes after its triangles: trimesh reads the triangles
    raise MeshError(f"{path}: not an STL file ({size} bytes: too short for a binary STL and not ASCII, "
                    f"which starts with 'solid'); export the skin surface as STL, OBJ or PLY")


def _check_ply_counts(path: Path, n_vertices: int, n_faces: int) -> None:
    """Refuse a PLY that holds fewer vertices or faces than its header declares (a cut-off ASCII PLY)."""
    declared = {}
    with path.open("rb") as f:
        for raw in f:
            words = raw.split()
            if words[:1] == [b"end_header"]:
                break
            if len(words) == 3 and words[0] == b"element" and words[1] in (b"vertex", b"face"):
                declared[words[1].decode()] = int(words[2])
    short = [f"{got} of {declared[name]} {name}s" for name, got in (("vertex", n_vertices), ("face", n_faces))
             if name in declared and got < declared[name]]
    if short:
        raise MeshError(f"{path}: holds only {' and '.join(short)} its header declares: the file is truncated; "
                        f"copy or export it again")


def read_volume(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Intensities (I, J, K) and the voxel-to-world-millimetre affine of a NIfTI or NRRD volume."""
    if suffix_of(path) in (".nii", ".nii.gz"):
        try:
            img = nib.load(path)
            image = np.asarray(img.dataobj, dtype=np.float32)
        except Exception as exc:
            raise MeshError(f"{path}: not a readable NIfTI volume ({exc}); export it again") from exc
        scale = NIFTI_UNIT_SCALE_MM.get(img.header.get_xyzt_units()[0], 1.0)
        affine = np.array(img.affine, float)
        affine[:3] *= scale
        affine[3] = (0, 0, 0, 1)
    else:
        try:
            image, header = nrrd.read(str(path))
        except Exception as exc:
            raise MeshError(f"{path}: not a readable NRRD volume ({exc}); export it again") from exc
        image = np.asarray(image, dtype=np.float32)
        affine = nrrd_affine_mm(header, path)
    image = np.squeeze(image)
    if image.ndim != 3:
        raise MeshError(f"{path}: an MRI volume must be 3D, got shape {image.shape}; export one 3D image")
    return image, affine


def nrrd_affine_mm(header: dict, path: Path) -> np.ndarray:
    """Voxel-to-mm affine from NRRD ``space directions`` / ``space origin`` (LPS turned to RAS)."""
    directions = header.get("space directions")
    if directions is None:
        spacing = header.get("spacings")
        if spacing is None:
            raise MeshError(f"{path}: the NRRD header has neither 'space directions' nor 'spacings'; "
                            f"write the voxel geometry into the header")
        directions = np.diag(np.asarray(spacing, float))
    directions = np.asarray(directions, float)
    directions = directions[np.isfinite(directions).all(axis=1)]  # drop non-spatial axes (NaN rows)
    if directions.shape != (3, 3):
        raise MeshError(f"{path}: the NRRD volume must have 3 spatial axes, got {len(directions)}")
    affine = np.eye(4)
    affine[:3, :3] = directions.T
    affine[:3, 3] = np.asarray(header.get("space origin", np.zeros(3)), float)
    if header.get("space") in LPS_SPACES:
        affine[:2] *= -1
    return affine
