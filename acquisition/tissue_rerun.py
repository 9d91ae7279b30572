"""Show a tissue model in the Rerun recording: skin mesh, inner structures as points, landmarks.

Entities under ``path`` (default ``world/phantom``): the phantom pose ``base_T_phantom`` as a transform
at ``path`` itself, so everything below is in phantom metres; ``path/surface`` the skin mesh;
``path/labels`` a subsampled point cloud of the label volume's inner structures (every label but air
and the bulk tissue), coloured and named by an annotation context; ``path/landmarks`` named points.
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import trimesh

from acquisition.tissue import TISSUE_NAMES, TissueModel
from pipeline import se3

# Display colour (RGB) of each tissue, shared with the 3D Slicer colour table of the synthetic MRI.
TISSUE_COLOURS = {"air": (0, 0, 0), "gel": (120, 200, 230), "skin": (177, 122, 101), "fat": (230, 220, 70),
                  "fibroglandular": (216, 101, 79), "cyst": (80, 140, 230), "lesion": (200, 30, 200),
                  "muscle": (192, 104, 88), "bone": (241, 214, 145), "pvc_plastisol": (225, 225, 210),
                  "pvc_graphite": (60, 60, 60)}


def inner_structure_points(model: TissueModel, max_points: int = 50_000) -> tuple[np.ndarray, np.ndarray]:
    """Voxel centres (N, 3) in phantom metres and their labels (N,) for every label but air and the bulk.

    The bulk is the most common non-air label (fat, PVC); the voxels are thinned by a regular stride so
    that at most about ``max_points`` remain.
    """
    counts = np.bincount(model.labels.ravel(), minlength=len(TISSUE_NAMES))
    counts[0] = 0
    bulk = int(np.argmax(counts))
    kji = np.argwhere((model.labels != 0) & (model.labels != bulk))
    stride = max(1, int(np.ceil((len(kji) / max_points) ** (1 / 3))))
    kji = kji[np.all(kji % stride == 0, axis=1)]
    return model.origin_m + kji[:, ::-1] * model.spacing_m, model.labels[tuple(kji.T)]


def log_tissue(rec: rr.RecordingStream, model: TissueModel, base_T_phantom: np.ndarray,
               path: str = "world/phantom", labels: bool = True, max_points: int = 50_000) -> None:
    """Log ``model`` at its pose ``base_T_phantom`` (4x4) under ``path`` (static: it does not move)."""
    se3.check_rigid(base_T_phantom, "base_T_phantom")
    rec.log(path, rr.Transform3D(translation=base_T_phantom[:3, 3], mat3x3=base_T_phantom[:3, :3]), static=True)
    rec.log(path, rr.AnnotationContext([rr.AnnotationInfo(id=value, label=name, color=TISSUE_COLOURS[name])
                                        for value, name in enumerate(TISSUE_NAMES)]), static=True)
    mesh = trimesh.Trimesh(model.surface_vertices_m, model.surface_faces, process=False)
    rec.log(f"{path}/surface", rr.Mesh3D(vertex_positions=mesh.vertices, triangle_indices=mesh.faces,
                                         vertex_normals=mesh.vertex_normals,
                                         albedo_factor=[235, 200, 170, 140]), static=True)
    if labels:
        points, values = inner_structure_points(model, max_points)
        if len(points):
            rec.log(f"{path}/labels", rr.Points3D(points, class_ids=values, radii=float(model.spacing_m.min()) / 2),
                    static=True)
    if model.landmarks_m:
        names = sorted(model.landmarks_m)
        rec.log(f"{path}/landmarks", rr.Points3D(np.array([model.landmarks_m[n] for n in names]), labels=names,
                                                 radii=0.0015, colors=[255, 60, 60]), static=True)
