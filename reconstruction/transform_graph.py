"""Compose named transforms along a path of coordinate frames, like PLUS's transform repository.

Edges are per-frame transforms from a sequence ((N, 4, 4) with an (N,) validity) and static ones from a
configuration ((4, 4), always valid); each is usable in both directions. ``ImageToReference`` is then
found as, e.g., ``inv(ReferenceToTracker) @ ProbeToTracker @ ImageToProbe`` and is valid in a frame only
where every transform on the path is.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from pipeline.errors import InputError
from reconstruction.frame_names import split_name


class TransformPathError(InputError):
    """No chain of known transforms connects the two frames."""


def compose(source: str, target: str, per_frame: dict[str, np.ndarray], per_frame_ok: dict[str, np.ndarray],
            static: dict[str, np.ndarray], n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """``target_T_source`` for every frame.

    Parameters
    ----------
    source, target : frame names (``"Image"``, ``"Reference"``).
    per_frame : ``"ProbeToTracker"`` -> (N, 4, 4); per_frame_ok : same keys -> (N,) bool.
    static : ``"ImageToProbe"`` -> (4, 4), used where no per-frame transform of that name exists.

    Returns
    -------
    (N, 4, 4) matrices and (N,) bool validity.
    """
    edges: dict[str, list[tuple[str, str, bool]]] = {}
    for name in list(static) + list(per_frame):
        a, b = split_name(name)
        edges.setdefault(a, []).append((b, name, False))
        edges.setdefault(b, []).append((a, name, True))
    previous = {source: None}
    queue = deque([source])
    while queue:
        node = queue.popleft()
        for nxt, name, inverse in edges.get(node, []):
            if nxt not in previous:
                previous[nxt] = (node, name, inverse)
                queue.append(nxt)
    if target not in previous:
        known = ", ".join(sorted(set(static) | set(per_frame))) or "none"
        raise TransformPathError(f"no chain of transforms leads from {source} to {target}; known transforms: "
                                 f"{known} (add the missing one, e.g. {source}To<Frame> in the config's "
                                 f"CoordinateDefinitions)")
    result = np.broadcast_to(np.eye(4), (n_frames, 4, 4)).copy()
    ok = np.ones(n_frames, bool)
    node = target
    while previous[node] is not None:
        parent, name, inverse = previous[node]
        if name in per_frame:
            step, valid = per_frame[name], per_frame_ok[name]
        else:
            step, valid = np.broadcast_to(static[name], (n_frames, 4, 4)), np.ones(n_frames, bool)
        if inverse:
            step = _safe_inverse(step, valid)
        result = result @ step
        ok &= valid
        node = parent
    return result, ok


def _safe_inverse(T: np.ndarray, valid: np.ndarray) -> np.ndarray:
    out = np.broadcast_to(np.eye(4), T.shape).copy()
    good = valid & np.isfinite(T).all(axis=(1, 2)) & (np.abs(np.linalg.det(np.where(
        np.isfinite(T), T, 0.0))) > 1e-300)
    out[good] = np.linalg.inv(T[good])
    return out
