"""``plan.h5`` (schema ``rbus.plan/1``): the reference probe path planned on the tissue surface.

Layout::

    /waypoints/base_T_probe     (N, 4, 4) float64  reference poses in the robot base frame (via the
                                                   ASSUMED base_T_phantom), the paper's H^0_ref(i)
    /waypoints/phantom_T_probe  (N, 4, 4) float64  the same poses in the phantom frame
    /waypoints/s                (N,) float64 m     arc length along the surface path
    /waypoints/segment          (N,) int64         pass index (raster passes; runs split by dropped misses)
    /surface/vertices_m (V, 3), /surface/faces (F, 3)   the surface planned on, phantom frame, metres
    /path/predefined_m (M, 3), /path/predefined_pass (M,)  optional: the predefined path before casting,
                                                   in the plane the rays start from (phantom frame, m)
    /base_T_phantom             (4, 4)             the phantom pose as assumed (measured) when planning
    /ground_truth/base_T_phantom (4, 4)            the true pose, in simulation only
    @path_kind, @path_params (JSON), @variant, @variant_name, @surface_name, @rays_missed,
    @dropped (JSON: why waypoints were left out of the path -> how many)
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import se3, store

KIND, VERSION = "plan", 1


@dataclass(frozen=True, eq=False)
class Plan:
    """A planned reference path; poses (N, 4, 4), lengths in metres."""

    base_T_probe: np.ndarray
    phantom_T_probe: np.ndarray
    s: np.ndarray
    segment: np.ndarray
    surface_vertices_m: np.ndarray
    surface_faces: np.ndarray
    base_T_phantom: np.ndarray
    path_kind: str
    path_params: dict
    variant: int
    variant_name: str
    surface_name: str = ""
    rays_missed: int = 0
    dropped: dict[str, int] = field(default_factory=dict)  # reason -> waypoints left out
    predefined_m: np.ndarray | None = None
    predefined_pass: np.ndarray | None = None
    true_base_T_phantom: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.s)


def write_plan(path: str | Path, plan: Plan) -> Path:
    """Write ``plan`` to an ``rbus.plan/1`` file (atomically); refuses inconsistent or non-rigid poses."""
    _check(plan)
    with store.atomic_h5(path, KIND, VERSION) as f:
        g = f.create_group("waypoints")
        g["base_T_probe"] = np.asarray(plan.base_T_probe, float)
        g["phantom_T_probe"] = np.asarray(plan.phantom_T_probe, float)
        g["s"] = np.asarray(plan.s, float)
        g["segment"] = np.asarray(plan.segment, np.int64)
        f["surface/vertices_m"] = np.asarray(plan.surface_vertices_m, float)
        f["surface/faces"] = np.asarray(plan.surface_faces, np.int64)
        if plan.predefined_m is not None:
            f["path/predefined_m"] = np.asarray(plan.predefined_m, float)
            f["path/predefined_pass"] = np.asarray(plan.predefined_pass, np.int64)
        f["base_T_phantom"] = np.asarray(plan.base_T_phantom, float)
        if plan.true_base_T_phantom is not None:
            f["ground_truth/base_T_phantom"] = np.asarray(plan.true_base_T_phantom, float)
        f.attrs["path_kind"] = plan.path_kind
        f.attrs["path_params"] = json.dumps(plan.path_params)
        f.attrs["variant"] = int(plan.variant)
        f.attrs["variant_name"] = plan.variant_name
        f.attrs["surface_name"] = plan.surface_name
        f.attrs["rays_missed"] = int(plan.rays_missed)
        f.attrs["dropped"] = json.dumps(plan.dropped)
    return Path(path)


def read_plan(path: str | Path, with_ground_truth: bool = False) -> Plan:
    """Read an ``rbus.plan/1`` file; ``with_ground_truth`` also reads the true base_T_phantom (evaluation)."""
    with store.open_h5(path, KIND, VERSION) as f:
        truth = None
        if with_ground_truth and "ground_truth/base_T_phantom" in f:
            truth = store.transforms(f, "ground_truth/base_T_phantom")
        try:
            params = json.loads(store.text_attr(f, "path_params"))
            dropped = json.loads(store.text_attr(f, "dropped", "{}"))
        except json.JSONDecodeError as exc:
            raise store.StoreError(f"{path}: attribute path_params or dropped is not JSON ({exc}); "
                                   "write the plan again with `rbus plan`") from exc
        plan = Plan(
            base_T_probe=store.transforms(f, "waypoints/base_T_probe"),
            phantom_T_probe=store.transforms(f, "waypoints/phantom_T_probe"),
            s=store.dataset(f, "waypoints/s"),
            segment=store.dataset(f, "waypoints/segment"),
            surface_vertices_m=store.dataset(f, "surface/vertices_m", (3,)),
            surface_faces=store.dataset(f, "surface/faces", (3,)),
            base_T_phantom=store.transforms(f, "base_T_phantom"),
            predefined_m=store.dataset(f, "path/predefined_m", (3,)) if "path/predefined_m" in f else None,
            predefined_pass=store.dataset(f, "path/predefined_pass") if "path/predefined_m" in f else None,
            path_kind=store.text_attr(f, "path_kind"),
            path_params=params,
            variant=int(f.attrs.get("variant", 1)),
            variant_name=store.text_attr(f, "variant_name"),
            surface_name=store.text_attr(f, "surface_name", ""),
            rays_missed=int(f.attrs.get("rays_missed", 0)),
            dropped=dropped,
            true_base_T_phantom=truth,
        )
    try:
        _check(plan)
    except ValueError as exc:
        raise store.StoreError(f"{path}: {exc}") from exc
    return plan


def _check(plan: Plan) -> None:
    n = len(plan.s)
    for name in ("base_T_probe", "phantom_T_probe"):
        T = se3.check_rigid(getattr(plan, name), f"plan {name}")
        if T.shape != (n, 4, 4):
            raise ValueError(f"plan {name} has shape {T.shape}, expected ({n}, 4, 4) like s")
    se3.check_rigid(plan.base_T_phantom, "plan base_T_phantom")
    if plan.true_base_T_phantom is not None:
        se3.check_rigid(plan.true_base_T_phantom, "plan true base_T_phantom")
    if np.shape(plan.segment) != (n,) or n == 0:
        raise ValueError(f"plan needs N > 0 waypoints with one segment index each (s {n}, "
                         f"segment {np.shape(plan.segment)})")
    if plan.predefined_m is not None and (np.shape(plan.predefined_m)[1:] != (3,) or
                                          np.shape(plan.predefined_pass) != np.shape(plan.predefined_m)[:1]):
        raise ValueError(f"plan predefined path must be (M, 3) points with M pass indices, got "
                         f"{np.shape(plan.predefined_m)} and {np.shape(plan.predefined_pass)}")
    if np.any(np.diff(plan.s) < 0) or np.any(np.diff(plan.segment) < 0):
        raise ValueError("plan arc length s and segment must not decrease along the waypoints")
    mapped = plan.base_T_phantom @ plan.phantom_T_probe
    err = np.abs(mapped - plan.base_T_probe).max()
    if err > 1e-9:
        raise ValueError(f"plan base_T_probe differs from base_T_phantom @ phantom_T_probe by {err:.3g}; "
                         f"compute base_T_probe from the assumed base_T_phantom")
