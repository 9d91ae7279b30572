"""Sparse Cholesky factorisation of 9-point (8-connected) grid matrices, symbolic analysis done once.

The matrices are those of an 8-connected graph Laplacian on an (h, w) grid plus any diagonal: the
diagonal is free, every off-diagonal entry is the negative conductance of one edge. The sparsity
pattern depends on the shape alone, so :class:`GridCholesky` orders the grid once (geometric nested
dissection: the grid is cut by whole rows or columns into halves, recursively, down to small blocks;
a line is a separator of an 8-connected grid) and computes the multifrontal structure once: for every
node of the dissection tree its front (the node's own unknowns, then the ring of grid points around
its rectangle, which belong to ancestor separators), where each matrix entry lands in which front, and
how each child's update matrix adds into its parent's front. A numeric factorisation then only fills
fronts and calls LAPACK/BLAS on them (``dpotrf``, ``dtrsm``, ``dsyrk`` from SciPy's Cython bindings,
called from numba), small fronts by plain loops; solves run over the stored factor columns.
"""

from __future__ import annotations

import ctypes

import numba
import numpy as np
from numba.extending import get_cython_function_address

LEAF_SIZE = 16  # a rectangle of at most this many unknowns is one dense block (measured: 8-32 alike)
BLAS_FRONT = 40  # fronts at least this large go to LAPACK/BLAS, smaller ones to plain loops (measured)
# Stencil directions of the conductances (k, row offset, column offset): the edge from (r, c) to
# (r + dr, c + dc); each edge is stored once, at its lower-right end for k < 3 and lower-left for k = 3.
DIRECTIONS = ((0, -1, 0), (1, 0, -1), (2, -1, -1), (3, 1, -1))
_NJIT = dict(cache=True, nogil=True, boundscheck=False, fastmath=True)


def _lapack(module: str, name: str, n_args: int):
    address = get_cython_function_address(f"scipy.linalg.cython_{module}", name)
    return ctypes.CFUNCTYPE(None, *([ctypes.c_void_p] * n_args))(address)


# Handed to the kernels as arguments (numba cannot cache code that holds ctypes pointers as globals).
_DPOTRF = _lapack("lapack", "dpotrf", 5)
_DTRSM = _lapack("blas", "dtrsm", 11)
_DSYRK = _lapack("blas", "dsyrk", 10)
_CHARS = np.frombuffer(b"LNTR", dtype=np.uint8).copy()  # the BLAS option letters, by pointer


class NotPositiveDefiniteError(ValueError):
    """The matrix handed to :meth:`GridCholesky.factor` is not positive definite."""


class GridCholesky:
    """Cholesky factor of a 9-point matrix on an (h, w) grid, for repeated factorisations of one pattern.

    Parameters
    ----------
    shape : (h, w) grid of unknowns, h, w >= 1; unknown (r, c) has index r * w + c.

    After :meth:`factor` (per matrix), :meth:`solve` gives A^-1 b.
    """

    def __init__(self, shape: tuple[int, int]):
        h, w = int(shape[0]), int(shape[1])
        if h < 1 or w < 1:
            raise ValueError(f"grid shape {shape} needs at least one row and one column")
        self.shape = (h, w)
        nodes = []  # (rectangle (r0, r1, c0, c1), own unknowns, children indices), in postorder
        _dissect(0, h, 0, w, w, nodes)
        n = h * w
        order = np.concatenate([own for _, own, _ in nodes])
        position = np.empty(n, np.int64)
        position[order] = np.arange(n)
        grid = np.arange(n).reshape(h, w)
        fronts, own_sizes = [], []
        for (r0, r1, c0, c1), own, _ in nodes:
            box = (slice(max(r0 - 1, 0), r1 + 1), slice(max(c0 - 1, 0), c1 + 1))
            outside = np.ones(grid.shape, bool)
            outside[r0:r1, c0:c1] = False
            ring = grid[box][outside[box]]
            ring = ring[np.argsort(position[ring])]
            fronts.append(np.concatenate([own, ring]))
            own_sizes.append(len(own))
        sizes = np.array([len(f) for f in fronts], np.int64)
        own_sizes = np.array(own_sizes, np.int64)
        updates = sizes - own_sizes
        # Factor columns of node i: own_sizes[i] columns of sizes[i] entries, column-major, at factor_start[i].
        factor_start = np.concatenate(([0], np.cumsum(own_sizes * sizes)))
        update_start, peak = _place_updates(updates, [children for _, _, children in nodes])
        # Where each matrix entry goes: local (row, col) with row >= col in the front of the node that
        # eliminates the earlier of the two unknowns. Values are indexed as [diagonal (n), conductances (4n)].
        local = np.full(n, -1, np.int64)
        entry_node, entry_dst, entry_src, entry_sign = [], [], [], []
        relative, relative_start = [], [0]
        for i, ((r0, r1, c0, c1), own, children) in enumerate(nodes):
            local[fronts[i]] = np.arange(sizes[i])
            for child in children:
                relative.append(local[fronts[child][own_sizes[child]:]])
                relative_start.append(relative_start[-1] + updates[child])
            rr, cc = np.divmod(own, w)
            entry_node.append(np.full(len(own), i))
            entry_dst.append(local[own] * sizes[i] + local[own])
            entry_src.append(own)
            entry_sign.append(np.ones(len(own)))
            for k, dr, dc in DIRECTIONS:
                for sign_dir in (1, -1):  # the edge stored at (r, c) towards (r+dr, c+dc), then its mirror
                    r2, c2 = rr + sign_dir * dr, cc + sign_dir * dc
                    inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
                    v, u = own[inside], r2[inside] * w + c2[inside]
                    later = position[u] > position[v]
                    v, u = v[later], u[later]
                    store = v if sign_dir == 1 else u  # the unknown at which the edge's conductance is stored
                    entry_node.append(np.full(len(v), i))
                    entry_dst.append(local[v] * sizes[i] + local[u])  # column of v, row of u (u later)
                    entry_src.append(n + k * n + store)
                    entry_sign.append(-np.ones(len(v)))
        entry_node = np.concatenate(entry_node)
        by_node = np.argsort(entry_node, kind="stable")
        self._entry_start = np.searchsorted(entry_node[by_node], np.arange(len(nodes) + 1)).astype(np.int64)
        self._entry_dst = np.concatenate(entry_dst)[by_node].astype(np.int64)
        self._entry_src = np.concatenate(entry_src)[by_node].astype(np.int64)
        self._entry_sign = np.concatenate(entry_sign)[by_node]
        child_count = np.array([len(c) for _, _, c in nodes], np.int64)
        self._child_start = np.concatenate(([0], np.cumsum(child_count))).astype(np.int64)
        self._children = np.array([c for _, _, cs in nodes for c in cs], np.int64)
        self._relative = np.concatenate(relative) if relative else np.zeros(0, np.int64)
        self._relative_start = np.array(relative_start, np.int64)
        self._sizes, self._own_sizes = sizes, own_sizes
        self._factor_start = factor_start.astype(np.int64)
        self._update_start = update_start
        self._front_index = np.concatenate(fronts).astype(np.int64)  # global unknowns of every front
        self._front_start = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
        self.factor_values = np.zeros(int(factor_start[-1]))
        self._updates = np.zeros(max(peak, 1))
        self._local = np.zeros(int(sizes.max()))
        self._values = np.zeros(5 * n)
        self._ints = np.zeros(4, np.int32)
        self._doubles = np.zeros(2)
        self.flops = float(np.sum(own_sizes ** 3 / 3 + own_sizes ** 2 * updates + own_sizes * updates ** 2))
        self._factored = False

    def factor(self, diagonal: np.ndarray, conductances: np.ndarray) -> None:
        """Factor A = diag(diagonal) - (the conductances on the 8-connected edges).

        Parameters
        ----------
        diagonal : (h, w) array, the matrix diagonal.
        conductances : (4, h, w) array; [k, r, c] joins (r, c) to (r + dr, c + dc) for (k, dr, dc) in
            :data:`DIRECTIONS`; entries whose neighbour lies off the grid are ignored.

        Raises NotPositiveDefiniteError if a pivot is not positive.
        """
        n = self.shape[0] * self.shape[1]
        self._values[:n] = np.ravel(diagonal)
        self._values[n:] = np.ravel(conductances)
        failed = _factor(self._values, self._entry_start, self._entry_dst, self._entry_src, self._entry_sign,
                         self._child_start, self._children, self._relative, self._relative_start,
                         self._sizes, self._own_sizes, self._factor_start, self._update_start,
                         self.factor_values, self._updates, self._ints, self._doubles, _CHARS,
                         _DPOTRF, _DTRSM, _DSYRK)
        self._factored = failed < 0
        if failed >= 0:
            raise NotPositiveDefiniteError(f"matrix is not positive definite (a pivot of dissection node "
                                           f"{failed} is <= 0); check the diagonal and conductances")

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """A^-1 rhs for the last factored matrix; ``rhs`` (h, w) or (h * w,), the result has its shape."""
        if not self._factored:
            raise RuntimeError("GridCholesky.solve needs a successful factor() first")
        x = np.array(rhs, dtype=np.float64).ravel()
        _solve(x, self.factor_values, self._factor_start, self._front_index, self._front_start,
               self._sizes, self._own_sizes, self._local)
        return x.reshape(np.shape(rhs))


def _dissect(r0: int, r1: int, c0: int, c1: int, width: int, nodes: list) -> int:
    """Append the dissection tree of the rectangle [r0, r1) x [c0, c1) of a grid ``width`` wide to
    ``nodes`` in postorder (children first) and return the index of its root.

    A rectangle of at most LEAF_SIZE unknowns is a leaf (all its unknowns, row-major); a larger one is
    cut across its longer side by the middle line, which is the node's own set of unknowns.
    """
    h, w = r1 - r0, c1 - c0
    children = []
    if h * w <= LEAF_SIZE:
        rows, cols = slice(r0, r1), slice(c0, c1)
    elif w >= h:
        m = (c0 + c1) // 2
        children = [_dissect(r0, r1, a, b, width, nodes) for a, b in ((c0, m), (m + 1, c1)) if b > a]
        rows, cols = slice(r0, r1), slice(m, m + 1)
    else:
        m = (r0 + r1) // 2
        children = [_dissect(a, b, c0, c1, width, nodes) for a, b in ((r0, m), (m + 1, r1)) if b > a]
        rows, cols = slice(m, m + 1), slice(c0, c1)
    r, c = np.mgrid[rows, cols]
    nodes.append(((r0, r1, c0, c1), (r * width + c).ravel(), children))
    return len(nodes) - 1


@numba.njit(**_NJIT)
def _partial_cholesky(columns, f, s, update):
    """Eliminate the s own unknowns of a front: ``columns`` holds its first s columns (column-major,
    f rows, lower triangle), ``update`` its trailing (f - s) x (f - s) block (lower triangle). On return
    ``columns`` holds the factor's columns and ``update`` the Schur complement; False if a pivot is
    not positive."""
    u = f - s
    for k in range(s):
        pivot = columns[k * f + k]
        if not pivot > 0.0:
            return False
        pivot = np.sqrt(pivot)
        columns[k * f + k] = pivot
        inverse = 1.0 / pivot
        for i in range(k + 1, f):
            columns[k * f + i] *= inverse
        for j in range(k + 1, s):
            lj = columns[k * f + j]
            for i in range(j, f):
                columns[j * f + i] -= columns[k * f + i] * lj
        for j in range(u):
            lj = columns[k * f + s + j]
            for i in range(j, u):
                update[j * u + i] -= columns[k * f + s + i] * lj
    return True


@numba.njit(**_NJIT)
def _partial_cholesky_blas(columns, f, s, update, ints, doubles, chars, dpotrf, dtrsm, dsyrk):
    """As :func:`_partial_cholesky`, by LAPACK dpotrf, BLAS dtrsm and dsyrk."""
    ints[0], ints[1], ints[2], ints[3] = s, f, f - s, 0
    lower, no, transposed, right = chars[0:].ctypes, chars[1:].ctypes, chars[2:].ctypes, chars[3:].ctypes
    dpotrf(lower, ints[0:].ctypes, columns.ctypes, ints[1:].ctypes, ints[3:].ctypes)
    if ints[3] != 0:
        return False
    if f > s:
        doubles[0], doubles[1] = 1.0, -1.0
        below = columns[s:]
        dtrsm(right, lower, transposed, no, ints[2:].ctypes, ints[0:].ctypes, doubles[0:].ctypes,
               columns.ctypes, ints[1:].ctypes, below.ctypes, ints[1:].ctypes)
        dsyrk(lower, no, ints[2:].ctypes, ints[0:].ctypes, doubles[1:].ctypes, below.ctypes, ints[1:].ctypes,
               doubles[0:].ctypes, update.ctypes, ints[2:].ctypes)
    return True


@numba.njit(**_NJIT)
def _factor(values, entry_start, entry_dst, entry_src, entry_sign, child_start, children, relative,
            relative_start, sizes, own_sizes, factor_start, update_start, factor_values, updates,
            ints, doubles, chars, dpotrf, dtrsm, dsyrk):
    """Multifrontal numeric factorisation over the nodes in postorder; -1, or the failing node.

    A node's front is split in two: its first s columns are assembled in place in the factor storage,
    its trailing block (the update matrix its parent adds) in ``updates``.
    """
    for i in range(len(sizes)):
        f = sizes[i]
        s = own_sizes[i]
        u = f - s
        columns = factor_values[factor_start[i]:factor_start[i] + s * f]
        update = updates[update_start[i]:update_start[i] + u * u]
        columns[:] = 0.0
        update[:] = 0.0
        for e in range(entry_start[i], entry_start[i + 1]):
            columns[entry_dst[e]] += entry_sign[e] * values[entry_src[e]]
        for t in range(child_start[i], child_start[i + 1]):
            child = children[t]
            uc = sizes[child] - own_sizes[child]
            source = updates[update_start[child]:update_start[child] + uc * uc]
            rel = relative[relative_start[t]:relative_start[t + 1]]
            for jc in range(uc):
                col = rel[jc]
                if col < s:
                    target = columns[col * f:(col + 1) * f]
                    for ir in range(jc, uc):
                        target[rel[ir]] += source[jc * uc + ir]
                else:
                    target = update[(col - s) * u:(col - s + 1) * u]
                    for ir in range(jc, uc):
                        target[rel[ir] - s] += source[jc * uc + ir]
        if f >= BLAS_FRONT:
            ok = _partial_cholesky_blas(columns, f, s, update, ints, doubles, chars, dpotrf, dtrsm, dsyrk)
        else:
            ok = _partial_cholesky(columns, f, s, update)
        if not ok:
            return i
    return -1


@numba.njit(**_NJIT)
def _solve(x, factor_values, factor_start, front_index, front_start, sizes, own_sizes, local_buffer):
    """x <- A^-1 x: L y = x over the nodes in postorder, then L' x = y in reverse, via each front."""
    n_nodes = len(sizes)
    for i in range(n_nodes):
        f, s, start = sizes[i], own_sizes[i], factor_start[i]
        index = front_index[front_start[i]:front_start[i] + f]
        local = local_buffer[:f]
        for k in range(f):
            local[k] = x[index[k]]
        for k in range(s):
            column = factor_values[start + k * f:start + (k + 1) * f]
            value = local[k] / column[k]
            local[k] = value
            for row in range(k + 1, f):
                local[row] -= column[row] * value
        for k in range(f):
            x[index[k]] = local[k]
    for i in range(n_nodes - 1, -1, -1):
        f, s, start = sizes[i], own_sizes[i], factor_start[i]
        index = front_index[front_start[i]:front_start[i] + f]
        local = local_buffer[:f]
        for k in range(f):
            local[k] = x[index[k]]
        for k in range(s - 1, -1, -1):
            column = factor_values[start + k * f:start + (k + 1) * f]
            acc = local[k]
            for row in range(k + 1, f):
                acc -= column[row] * local[row]
            local[k] = acc / column[k]
        for k in range(s):
            x[index[k]] = local[k]


def _place_updates(updates: np.ndarray, children: list) -> tuple[np.ndarray, int]:
    """Offsets of the nodes' update matrices (updates[i] ** 2 values each) in one buffer, and its size.

    Node i's update matrix lives from node i's elimination until its parent's; nodes run in postorder,
    so the live ones are known in advance and each is put at the lowest offset where it fits (first fit).
    """
    start = np.zeros(len(updates), np.int64)
    live: dict[int, tuple[int, int]] = {}  # node -> (offset, end)
    peak = 0
    for i, size in enumerate(int(u) ** 2 for u in updates):
        offset = 0
        for begin, end in sorted(live.values()):
            if begin - offset >= size:
                break
            offset = max(offset, end)
        start[i] = offset
        peak = max(peak, offset + size)
        for child in children[i]:
            del live[child]
        live[i] = (offset, offset + size)
    return start, peak
