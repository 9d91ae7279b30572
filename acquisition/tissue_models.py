"""The tissue model a run uses, from its ``[tissue]`` config section.

Kinds:

- ``paper_phantom``: the paper's PVC phantom (:mod:`acquisition.paper_phantom`); its CAD mesh is the
  surface.
- ``breast_mri``: the synthetic prone breast MRI (:mod:`acquisition.breast_mri`). The surface is the skin
  SEGMENTED FROM THE MRI IMAGE (:mod:`acquisition.skin_surface`, what a planner gets from a patient's
  MRI); the labels are the MRI's label volume (the truth the simulator images). Unless
  ``[tissue.skin] crop_z_m`` is set, the skin is cropped 2 mm below the bed-hole plane, so the mesh is
  the hanging breast capped there.
- ``mesh``, ``mri``: a user's mesh (STL/OBJ/PLY) or MRI (NIfTI/NRRD) at ``path``
  (:mod:`acquisition.surface_io`). Such data carries no tissue labels, so the closed skin mesh is
  voxelised at ``voxel_size_m`` and everything inside is labelled ``fat``: the simulator can still image
  it (as homogeneous fat), the planner plans on the mesh.

Models that take seconds to build (``breast_mri``, ``mri``) are cached as ``rbus.tissue/1`` files keyed
by the parameters, the seed, the builders' source code and (for user data) the file's contents, in
``cache_dir`` (default ``$RBUS_CACHE_DIR`` or ``~/.cache/rbus``; ``None`` builds every time), so the
stages of one run build the model once.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import open3d as o3d

from acquisition.breast_mri import BreastMRIParams, synthesize_breast_mri
from acquisition.paper_phantom import PaperPhantomParams, build_paper_phantom
from acquisition.skin_surface import SkinSurfaceParams, extract_skin_surface
from acquisition.surface_io import MESH_SUFFIXES, VOLUME_SUFFIXES, load_surface, suffix_of
from acquisition.tissue import LABEL, TissueModel, read_tissue, write_tissue
from pipeline.errors import InputError
from pipeline.params import param, section, to_dict

KINDS = ("paper_phantom", "breast_mri", "mesh", "mri")
BREAST_CROP_Z_M = -0.002  # default skin crop of the synthetic breast: 2 mm below the bed-hole plane
MAX_VOXELS = 64_000_000  # label volume of a voxelised user surface (64 MB of uint8)
CACHE_VERSION = 1  # bump when a builder's output changes for the same parameters
CACHED_KINDS = ("breast_mri", "mri")  # the kinds slow enough to be worth caching
DEFAULT_CACHE_DIR = Path(os.environ.get("RBUS_CACHE_DIR", Path.home() / ".cache" / "rbus"))


@dataclass(frozen=True)
class TissueParams:
    """Which tissue model the run plans on and images, and its parameters."""

    kind: str = param("paper_phantom", choices=KINDS, doc="paper_phantom | breast_mri | mesh | mri")
    path: str = param("", doc="the user's mesh or MRI file for kind mesh or mri (relative: to the working directory)")
    units: str = param("mm", choices=("mm", "m"), doc="length unit of a user mesh's coordinates")
    voxel_size_m: float = param(0.001, lo=0.0002, hi=0.01, doc="label voxel size of a voxelised user surface, m")
    phantom: PaperPhantomParams = section(PaperPhantomParams)
    breast_mri: BreastMRIParams = section(BreastMRIParams)
    skin: SkinSurfaceParams = section(SkinSurfaceParams)

    def validate(self) -> None:
        if self.kind in ("mesh", "mri") and not self.path:
            raise ValueError(f"kind = {self.kind!r} needs path = the user's "
                             f"{'mesh (STL/OBJ/PLY)' if self.kind == 'mesh' else 'MRI (NIfTI/NRRD)'} file")


def load_tissue_model(params, seed: int | None = None,
                      cache_dir: str | Path | None = DEFAULT_CACHE_DIR) -> TissueModel:
    """Build (or read from ``cache_dir``) the tissue model.

    Parameters
    ----------
    params : TissueParams, or a RunConfig (its ``tissue`` section and ``seed`` are used).
    seed : seed of the synthetic MRI's random anatomy and noise (default: the RunConfig's, else 0).
    cache_dir : folder for cached models of the slow kinds; ``None`` builds every time.
    """
    if not isinstance(params, TissueParams):
        params, seed = params.tissue, params.seed if seed is None else seed
    seed = 0 if seed is None else int(seed)
    if cache_dir is None or params.kind not in CACHED_KINDS:
        return build_tissue_model(params, seed)
    path = Path(cache_dir) / f"tissue-{params.kind}-{cache_key(params, seed)}.h5"
    if path.is_file():
        return read_tissue(path)
    model = build_tissue_model(params, seed)
    write_tissue(path, model)
    return model


def cache_key(params: TissueParams, seed: int) -> str:
    """A digest of everything the model depends on (parameters, seed, user file contents)."""
    digest = hashlib.sha256(json.dumps([CACHE_VERSION, to_dict(params), seed], sort_keys=True).encode())
    for module in (synthesize_breast_mri, extract_skin_surface, load_surface, build_tissue_model):
        digest.update(Path(inspect.getsourcefile(module)).read_bytes())
    if params.kind in ("mesh", "mri"):
        digest.update(Path(params.path).read_bytes())
    return digest.hexdigest()[:16]


def build_tissue_model(params: TissueParams, seed: int) -> TissueModel:
    """The tissue model of ``params`` (see the module docstring for each kind)."""
    if params.kind == "paper_phantom":
        return build_paper_phantom(params.phantom)
    if params.kind == "breast_mri":
        mri = synthesize_breast_mri(params.breast_mri, seed)
        skin = params.skin if params.skin.crop_z_m is not None else replace(params.skin, crop_z_m=BREAST_CROP_Z_M)
        surface = extract_skin_surface(mri.image.transpose(2, 1, 0), mri.affine_mm, skin)
        return TissueModel(name=f"breast_mri_seed{seed}", labels=mri.labels, spacing_m=mri.spacing_m,
                           origin_m=mri.origin_m, surface_vertices_m=surface.vertices_m,
                           surface_faces=surface.faces, landmarks_m=mri.landmarks_m)
    path = Path(params.path)
    expected = MESH_SUFFIXES if params.kind == "mesh" else VOLUME_SUFFIXES
    if suffix_of(path) not in expected:
        raise InputError(f"[tissue] kind = {params.kind!r} needs a {', '.join(expected)} file, got {path}; "
                         f"set kind to match the file (mesh for STL/OBJ/PLY, mri for NIfTI/NRRD)")
    vertices, faces = load_surface(path, units=params.units, skin=params.skin)
    labels, origin = voxelise_as_fat(vertices, faces, params.voxel_size_m, str(path))
    return TissueModel(name=path.name, labels=labels, spacing_m=np.full(3, params.voxel_size_m),
                       origin_m=origin, surface_vertices_m=vertices, surface_faces=faces)


def voxelise_as_fat(vertices_m: np.ndarray, faces: np.ndarray, voxel_size_m: float,
                    source: str = "surface") -> tuple[np.ndarray, np.ndarray]:
    """Label volume of a closed mesh: ``fat`` inside, air outside, two voxels of air around it.

    Returns
    -------
    labels : (Z, Y, X) uint8; origin_m : (3,) centre of voxel (0, 0, 0).
    """
    lo = vertices_m.min(axis=0) - 2 * voxel_size_m
    counts = np.ceil((vertices_m.max(axis=0) + 2 * voxel_size_m - lo) / voxel_size_m).astype(int) + 1
    if np.prod(counts) > MAX_VOXELS:
        raise InputError(f"{source}: voxelising it at {voxel_size_m} m needs {int(np.prod(counts)):,} voxels "
                         f"(at most {MAX_VOXELS:,}); set [tissue] voxel_size_m larger")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices_m.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    x, y = (lo[a] + voxel_size_m * np.arange(counts[a]) for a in range(2))
    gy, gx = np.meshgrid(y, x, indexing="ij")
    labels = np.zeros(counts[::-1], np.uint8)
    for k in range(counts[2]):
        plane = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, lo[2] + voxel_size_m * k)])
        inside = scene.compute_occupancy(o3d.core.Tensor(plane.astype(np.float32))).numpy()
        labels[k] = inside.reshape(gx.shape).astype(np.uint8) * LABEL["fat"]
    return labels, lo
