"""Repair a triangle mesh into one watertight, outward-oriented skin surface, or refuse it with the reason.

Repairs (each reported in :attr:`RepairedSurface.repairs`, except the routine merging of duplicate
vertices): dropping
degenerate (zero-area or repeated-index) and duplicate triangles, keeping the largest connected piece,
making the winding consistent, closing holes (each boundary loop is capped by a fan around its centroid,
which suits the open base of a skin scan), and turning an inside-out surface outward.
Refused with :class:`MeshError`: an empty mesh, non-finite vertices, bad indices, and edges shared by
more than two triangles (non-manifold), which have no unambiguous repair.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from pipeline.errors import InputError

MANIFOLD_FIX = ("repair it in a mesh tool (e.g. MeshLab: Filters > Cleaning and Repairing > "
                "Repair non Manifold Edges) or export the skin as one closed surface")


class MeshError(InputError):
    """A mesh cannot be repaired into a closed skin surface; the message names the problem and the fix."""


@dataclass(frozen=True, eq=False)
class RepairedSurface:
    """A watertight, consistently wound, outward-oriented mesh and what was done to get it."""

    vertices: np.ndarray
    faces: np.ndarray
    repairs: tuple[str, ...]


def check_arrays(vertices: np.ndarray, faces: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate shapes, finiteness and indices; return (vertices float64 (V, 3), faces int64 (F, 3))."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"{source}: expected (V, 3) vertices and (F, 3) triangles, got {vertices.shape} and "
                        f"{faces.shape}; export a triangle mesh")
    if len(faces) == 0 or len(vertices) < 3:
        raise MeshError(f"{source}: the mesh is empty (no triangles); export the skin surface as a "
                        f"triangle mesh (STL, OBJ or PLY)")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise MeshError(f"{source}: {int(bad.sum())} of {len(vertices)} vertices are NaN or infinite; "
                        f"re-export the mesh from its source")
    if not np.issubdtype(faces.dtype, np.integer) or faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"{source}: triangle indices must be integers in [0, {len(vertices) - 1}]; "
                        f"the file is corrupt, re-export it")
    return vertices, faces.astype(np.int64)


def repair_surface(vertices: np.ndarray, faces: np.ndarray, source: str = "mesh") -> RepairedSurface:
    """Repair ``(vertices, faces)`` into a closed outward surface; raise :class:`MeshError` if impossible.

    Parameters
    ----------
    vertices : (V, 3) float positions (any length unit; kept as given).
    faces : (F, 3) int vertex indices.
    source : what the mesh is (a path), for messages.
    """
    vertices, faces = check_arrays(vertices, faces, source)
    repairs: list[str] = []
    mesh = trimesh.Trimesh(vertices, faces, process=False)

    mesh.merge_vertices()  # not reported: STL stores every triangle's corners separately
    scale = float(np.linalg.norm(mesh.extents))
    if scale == 0.0:
        raise MeshError(f"{source}: all vertices coincide; the mesh has no extent")
    n = len(mesh.faces)
    mesh.update_faces(mesh.nondegenerate_faces(height=1e-9 * scale))
    if len(mesh.faces) < n:
        repairs.append(f"dropped {n - len(mesh.faces)} degenerate (zero-area) triangles")
    n = len(mesh.faces)
    mesh.update_faces(mesh.unique_faces())
    if len(mesh.faces) < n:
        repairs.append(f"dropped {n - len(mesh.faces)} duplicate triangles")
    if len(mesh.faces) == 0:
        raise MeshError(f"{source}: every triangle is degenerate; export the surface again")
    mesh.remove_unreferenced_vertices()

    edge_use = np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique))
    if np.any(edge_use > 2):
        raise MeshError(f"{source}: {int(np.sum(edge_use > 2))} edges are shared by more than two triangles "
                        f"(non-manifold); {MANIFOLD_FIX}")

    pieces = mesh.split(only_watertight=False)
    if len(pieces) > 1:
        largest = max(pieces, key=lambda piece: piece.area)
        repairs.append(f"kept the largest of {len(pieces)} connected pieces "
                       f"(dropped {len(mesh.faces) - len(largest.faces)} triangles)")
        mesh = largest

    before = mesh.faces.copy()
    trimesh.repair.fix_winding(mesh)
    if not mesh.is_winding_consistent:
        raise MeshError(f"{source}: the triangles cannot be wound consistently (a one-sided surface such "
                        f"as a Moebius strip); {MANIFOLD_FIX}")
    flipped = int(np.sum(np.any(mesh.faces != before, axis=1)))
    if flipped:
        repairs.append(f"re-wound {flipped} triangles to a consistent orientation")

    if not mesh.is_watertight:
        mesh, closed = _close_holes(mesh, source)
        repairs.append(f"closed {closed} hole(s) with fans of triangles")
    if mesh.volume < 0:
        mesh.invert()
        repairs.append("turned the inside-out surface outward")
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0):
        raise MeshError(f"{source}: the mesh could not be closed into one outward surface; {MANIFOLD_FIX}")
    return RepairedSurface(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64), tuple(repairs))


def _close_holes(mesh: trimesh.Trimesh, source: str) -> tuple[trimesh.Trimesh, int]:
    """Cap every boundary loop with a fan around its centroid, wound to match its neighbours."""
    directed = mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    use = np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique))
    boundary = directed[use[mesh.edges_unique_inverse] == 1]
    successor: dict[int, int] = {}
    for a, b in boundary:
        if a in successor:
            raise MeshError(f"{source}: boundary vertex {a} starts two open edges (two holes touch at a "
                            f"vertex); {MANIFOLD_FIX}")
        successor[int(a)] = int(b)
    vertices, faces = [mesh.vertices], [mesh.faces]
    next_index, loops = len(mesh.vertices), 0
    while successor:
        start = next(iter(successor))
        loop = [start]
        while (following := successor.pop(loop[-1])) != start:
            if following not in successor:
                raise MeshError(f"{source}: an open boundary does not close into a loop; {MANIFOLD_FIX}")
            loop.append(following)
        loop = np.array(loop)
        vertices.append(mesh.vertices[loop].mean(axis=0, keepdims=True))
        # the existing triangle holds edge (a -> b); the cap must hold (b -> a)
        faces.append(np.column_stack([np.roll(loop, -1), loop, np.full(len(loop), next_index)]))
        next_index += 1
        loops += 1
    closed = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
    return closed, loops
