"""``rbus bench coverage``: the report's breast-tissue coverage, the volume's masks resampled at the
tissue voxel centres vs every tissue voxel centre mapped into the volume with NumPy.

Case: the paper phantom's labels (0.5 mm voxels, 6.4 M tissue voxels) at the default true pose, and a
reconstruction-like volume (80 mm cube of 0.5 mm voxels; 1 mm with ``--quick``) in a rotated frame whose
hit mask is a slanted slab under the phantom's surface. The project's
:func:`pipeline.summary.tissue_coverage` samples the hit mask at every tissue voxel centre with
``scipy.ndimage.affine_transform`` (order 0); the obvious alternative maps the tissue voxel centres to
volume indices with NumPy, rounds and looks the mask up. Both use the same nearest-voxel rule, so the
coverages agree (up to ties at exactly half a voxel).
"""

from __future__ import annotations

import numpy as np

from acquisition.tissue import TissueModel
from acquisition.tissue_models import load_tissue_model
from pipeline import se3
from pipeline.bench import median_seconds, note
from pipeline.config import PHANTOM_CONFIG, load_config
from pipeline.store.volume import Volume
from pipeline.summary import breast_mask, tissue_coverage


def mapped_coverage(volume: Volume, tissue: TissueModel, base_T_phantom: np.ndarray) -> float:
    """The obvious alternative: every breast voxel centre mapped to the nearest volume voxel (NumPy)."""
    kji = np.argwhere(breast_mask(tissue))
    phantom_m = tissue.origin_m + kji[:, ::-1] * tissue.spacing_m
    ijk = np.rint(se3.apply(se3.inv(volume.base_T_volume) @ base_T_phantom, phantom_m) / volume.spacing_m)
    ijk = ijk.astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < np.array(volume.data.shape[::-1])), axis=1)
    i, j, k = ijk[inside].T
    return float(volume.mask[k, j, i].sum() / len(kji))


def sweep_volume(base_T_phantom: np.ndarray, spacing_m: float) -> Volume:
    """An 80 mm cube of ``spacing_m`` voxels in a rotated frame, hit in a slanted slab (38 mm wide across
    x + 0.3 y, 60 mm along y, 15 to 60 mm under the bed plane) of the phantom."""
    base_T_volume = base_T_phantom @ se3.make(se3.rotation_about([0.2, 0.1, 1.0], 0.4), [-0.035, -0.04, -0.07])
    n = int(round(0.08 / spacing_m))
    centres = np.stack(np.meshgrid(*(np.arange(n) * spacing_m,) * 3, indexing="ij"), -1)[..., ::-1]
    phantom = se3.apply(se3.inv(base_T_phantom) @ base_T_volume, centres.reshape(-1, 3)).reshape(centres.shape)
    x, y, z = phantom[..., 0], phantom[..., 1], phantom[..., 2]
    mask = (np.abs(x) < 0.019) & (np.abs(y) < 0.03) & (z > -0.06) & (z < -0.015) & (np.abs(x + 0.3 * y) < 0.015)
    data = mask.astype(np.float32)
    return Volume(data=data, weight=data, mask=mask, spacing_m=np.full(3, spacing_m), origin_m=base_T_volume[:3, 3],
                  direction=base_T_volume[:3, :3])


def run(repeat: int | None = None, quick: bool = False) -> dict:
    config = load_config(PHANTOM_CONFIG)
    tissue = load_tissue_model(config)
    base_T_phantom = se3.make(translation=config.placement.translation_m)
    spacing = 0.001 if quick else 0.0005
    volume = sweep_volume(base_T_phantom, spacing)
    repeat = repeat or (3 if quick else 5)
    note(f"coverage: {int(breast_mask(tissue).sum())} tissue voxels, volume {volume.data.shape} of "
         f"{spacing * 1e3:g} mm")
    coverage = tissue_coverage(volume, tissue, base_T_phantom)["coverage"]
    baseline = mapped_coverage(volume, tissue, base_T_phantom)
    seconds = median_seconds(lambda: tissue_coverage(volume, tissue, base_T_phantom), repeat)
    note("baseline: NumPy mapping of every tissue voxel centre")
    baseline_seconds = median_seconds(lambda: mapped_coverage(volume, tissue, base_T_phantom), repeat)
    return {"seconds": seconds, "baseline_seconds": baseline_seconds, "speedup": baseline_seconds / seconds,
            "coverage": coverage, "baseline_coverage": baseline, "volume_voxels": int(volume.data.size),
            "spacing_m": spacing}
