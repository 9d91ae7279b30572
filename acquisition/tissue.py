"""The tissue model: what the planner plans on, what the simulator images and what contact presses on.

A :class:`TissueModel` lives in the ``phantom`` frame (the CAD or MRI frame), in metres:

- ``labels``: (Z, Y, X) uint8 volume; each value indexes :data:`TISSUE_NAMES` (0 is air). Voxel
  ``labels[k, j, i]`` has its centre at ``origin_m + (i, j, k) * spacing_m``.
- ``surface_vertices_m`` (V, 3) / ``surface_faces`` (F, 3): the skin (outer) surface, a watertight,
  outward-oriented triangle mesh.
- ``landmarks_m``: named points (lesion and cyst centroids, fiducials) for evaluation.

Stored as ``rbus.tissue/1`` HDF5 by :func:`write_tissue` / :func:`read_tissue`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import store

# Label value -> tissue name; the acoustic and elastic properties of each are in data/tissues.toml.
TISSUE_NAMES = ("air", "gel", "skin", "fat", "fibroglandular", "cyst", "lesion", "muscle", "bone",
                "pvc_plastisol", "pvc_graphite")
LABEL = {name: value for value, name in enumerate(TISSUE_NAMES)}

SCHEMA_KIND, SCHEMA_VERSION = "tissue", 1


@dataclass(frozen=True, eq=False)
class TissueModel:
    """A labelled tissue volume and its skin surface in the phantom frame (metres)."""

    name: str
    labels: np.ndarray
    spacing_m: np.ndarray
    origin_m: np.ndarray
    surface_vertices_m: np.ndarray
    surface_faces: np.ndarray
    landmarks_m: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.labels.ndim != 3 or self.labels.dtype != np.uint8:
            raise ValueError(f"tissue model {self.name}: labels must be a (Z, Y, X) uint8 volume, "
                             f"got {self.labels.dtype} {self.labels.shape}")
        if int(self.labels.max(initial=0)) >= len(TISSUE_NAMES):
            raise ValueError(f"tissue model {self.name}: label {int(self.labels.max())} is not in TISSUE_NAMES")
        if np.shape(self.spacing_m) != (3,) or np.any(np.asarray(self.spacing_m) <= 0):
            raise ValueError(f"tissue model {self.name}: spacing_m must be 3 positive numbers (x, y, z)")

    @property
    def shape_xyz(self) -> np.ndarray:
        """Number of voxels along x, y, z."""
        return np.array(self.labels.shape[::-1])

    def voxel_coordinates(self, points_m: np.ndarray) -> np.ndarray:
        """Fractional voxel coordinates (i, j, k) of phantom points (N, 3)."""
        return (np.asarray(points_m) - self.origin_m) / self.spacing_m

    def label_at(self, points_m: np.ndarray) -> np.ndarray:
        """Label of the nearest voxel for phantom points (N, 3); points outside the volume are air."""
        ijk = np.rint(self.voxel_coordinates(points_m)).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < self.shape_xyz), axis=-1)
        out = np.zeros(ijk.shape[:-1], dtype=np.uint8)
        i, j, k = ijk[inside].T
        out[inside] = self.labels[k, j, i]
        return out


def write_tissue(path: str | Path, model: TissueModel) -> None:
    """Write ``model`` to an ``rbus.tissue/1`` HDF5 file (atomically)."""
    with store.atomic_h5(path, SCHEMA_KIND, SCHEMA_VERSION) as f:
        f.attrs["name"] = model.name
        f.attrs["tissue_names"] = ",".join(TISSUE_NAMES)
        f.create_dataset("labels", data=model.labels, compression="gzip", compression_opts=4)
        f["spacing_m"] = np.asarray(model.spacing_m, float)
        f["origin_m"] = np.asarray(model.origin_m, float)
        f["surface/vertices_m"] = np.asarray(model.surface_vertices_m, float)
        f["surface/faces"] = np.asarray(model.surface_faces, np.int64)
        g = f.create_group("landmarks_m")
        for name, point in model.landmarks_m.items():
            g[name] = np.asarray(point, float)


def read_tissue(path: str | Path) -> TissueModel:
    """Read an ``rbus.tissue/1`` file written by :func:`write_tissue`."""
    with store.open_h5(path, SCHEMA_KIND, SCHEMA_VERSION) as f:
        names = store.text_attr(f, "tissue_names").split(",")
        if tuple(names) != TISSUE_NAMES[:len(names)]:
            raise store.StoreError(f"{path}: its tissue label table {names} differs from this rbus's; "
                                   f"regenerate the tissue model")
        landmarks = {k: v[()] for k, v in f["landmarks_m"].items()} if "landmarks_m" in f else {}
        return TissueModel(
            name=store.text_attr(f, "name"),
            labels=store.dataset(f, "labels"),
            spacing_m=store.dataset(f, "spacing_m"),
            origin_m=store.dataset(f, "origin_m"),
            surface_vertices_m=store.dataset(f, "surface/vertices_m", (3,)),
            surface_faces=store.dataset(f, "surface/faces", (3,)),
            landmarks_m=landmarks,
        )
