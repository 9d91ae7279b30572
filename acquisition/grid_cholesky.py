"""Sparse Cholesky factorisation of 9-point (8-connected) grid matrices, symbolic analysis done once.

The matrices are those of an 8-connected graph Laplacian on an (h, w) grid plus any diagonal: the
diagonal is free, every off-diagonal entry is the negative conductance of one edge. The sparsity
pattern depends on the shape alone, so :class:`GridCholesky` orders the grid once (geometric nested
dissection: the grid is cut by whole rows or columns into halves, recursively, down to small blocks;
a line is a separator of an 8-connected grid) and computes the multifrontal structure once: for every
node of the dissection tree its front (the node's own unknowns, then the ring of grid points around
its rectangle, which belong to ancestor separators), where each matrix entry lands in which front, and
every piece of the extend-adds (a run of consecutive rows of one column of a child's update matrix and
where it lands in its parent's front). A numeric factorisation then only fills fronts and runs two
dense steps on each: the Cholesky factor of the front's own columns, a numba kernel (right-looking,
two columns at a time), and the update matrix, by BLAS ``dgemm`` or ``dsyrk`` (SciPy's Cython
bindings, called from numba).

The right-hand side rides along as one extra row at the bottom of every front (the Cholesky factor of
[[A, b], [b^T, *]] ends in the row (L^-1 b)^T): the forward substitution is done by the same kernels
and extend-adds as the factorisation, and only the backward substitution runs separately, over the
stored factor columns.

Cost on the confidence maps' 143 x 100 grid (1695 fronts, 32 Mflop per factorisation with the rhs
row; thread CPU on one AVX-512 core, OpenBLAS 0.3.30): ~3.0 ms to factor, 0.37 ms backward. Zeroing,
assembly and the extend-adds (~96 000 pieces of 8 values on average) take ~0.6 ms of it, the update
matrices ~1.7 ms (most of the ~1700 dgemm/dsyrk calls are small, where each costs a fixed 0.2-0.4 us).
The numba kernel for the own columns replaced LAPACK ``dpotrf`` + BLAS ``dtrsm`` (0.83x the time of
a whole solve; ``dtrsm`` was slow on the large fronts and each small call paid the fixed cost).
Measured and not kept: numba kernels for the update matrices (1.5x slower than dgemm), updating by
four columns at a time or left-looking (slower: LLVM has more slices of one buffer to prove apart
before it vectorises), merging small fronts into their parents (more flops for fewer fronts),
dissections chosen by a flop/front-count cost model (up to 8 % fewer flops, no faster).
"""

from __future__ import annotations

import contextlib
import ctypes
from pathlib import Path

import numba
import numpy as np
import scipy
from numba.extending import get_cython_function_address

LEAF_SIZE = 16  # a rectangle of at most this many unknowns is one dense block (measured: 8-32 alike)
# Update matrices up to this order are computed by dgemm (both triangles), larger ones by dsyrk: on
# the small fronts OpenBLAS's dgemm small-matrix path beats dsyrk 1.2-2x despite the double flops.
GEMM_MAX_UPDATE = 96
# Stencil directions of the conductances (k, row offset, column offset): the edge from (r, c) to
# (r + dr, c + dc); each edge is stored once, at its lower-right end for k < 3 and lower-left for k = 3.
DIRECTIONS = ((0, -1, 0), (1, 0, -1), (2, -1, -1), (3, 1, -1))
_NJIT = dict(cache=True, nogil=True, boundscheck=False, fastmath=True)
# Workspace offsets and grid indices are unsigned: numba then skips its negative-index wrap-around in
# the kernels' inner loops (measured: the extend-adds 0.82 -> 0.40 ms, the backward 0.49 -> 0.37 ms).
_INDEX = np.uint64


def _blas(name: str, n_args: int):
    address = get_cython_function_address("scipy.linalg.cython_blas", name)
    return ctypes.CFUNCTYPE(None, *([ctypes.c_void_p] * n_args))(address)


# Handed to the kernels as arguments (numba cannot cache code that holds ctypes pointers as globals).
_DSYRK = _blas("dsyrk", 10)
_DGEMM = _blas("dgemm", 13)
_CHARS = np.frombuffer(b"LNT", dtype=np.uint8).copy()  # the BLAS option letters, by pointer


def _openblas_thread_setter():
    """``openblas_set_num_threads_local`` (sets the thread count, returns the previous one) of the OpenBLAS
    behind SciPy's BLAS (the wheels' ``scipy.libs/libscipy_openblas*.so``), or None for another BLAS."""
    for path in sorted(Path(scipy.__file__).parent.with_name("scipy.libs").glob("libscipy_openblas*.so*")):
        setter = getattr(ctypes.CDLL(str(path)), "openblas_set_num_threads_local", None)
        if setter is not None:
            setter.restype, setter.argtypes = ctypes.c_int, [ctypes.c_int]
            return setter
    return None


_SET_BLAS_THREADS = _openblas_thread_setter()


@contextlib.contextmanager
def _one_blas_thread():
    """OpenBLAS on one thread within: the ~1700 BLAS calls of a factorisation are small, and a threaded
    OpenBLAS spins more than it computes (without OPENBLAS_NUM_THREADS=1, on 2 busy cores: 145 x 100
    maps 8.9 -> 64 ms, 512 x 512 0.22 -> 1.16 s). Restored after; setting it costs ~1 us."""
    previous = _SET_BLAS_THREADS(1) if _SET_BLAS_THREADS is not None else None
    try:
        yield
    finally:
        if previous is not None:
            _SET_BLAS_THREADS(previous)


class NotPositiveDefiniteError(ValueError):
    """The matrix handed to :meth:`GridCholesky.solve` is not positive definite."""


class GridCholesky:
    """Cholesky factor of a 9-point matrix on an (h, w) grid, for repeated factorisations of one pattern.

    Parameters
    ----------
    shape : (h, w) grid of unknowns, h, w >= 1; unknown (r, c) has index r * w + c.

    :meth:`solve` factors one matrix of the pattern and solves one system with it; ``flops`` is the
    floating-point operation count of one factorisation (the right-hand side row included).
    """

    def __init__(self, shape: tuple[int, int]):
        h, w = int(shape[0]), int(shape[1])
        if h < 1 or w < 1:
            raise ValueError(f"grid shape {shape} needs at least one row and one column")
        self.shape = (h, w)
        nodes = []  # (rectangle (r0, r1, c0, c1), own unknowns, children indices), in postorder
        _dissect(0, h, 0, w, w, nodes)
        n = h * w
        rhs_row = n  # the right-hand side's row: the last row of every front, after every unknown
        n_nodes = len(nodes)
        own_sizes = np.array([len(own) for _, own, _ in nodes], np.int64)
        order = np.concatenate([own for _, own, _ in nodes])
        position = np.empty(n + 1, np.int64)
        position[order] = np.arange(n)
        position[rhs_row] = n
        node_of = np.repeat(np.arange(n_nodes), own_sizes)[position[:n]]  # the node eliminating each unknown
        fronts = [np.concatenate((own, _ring(rectangle, h, w, position), [rhs_row])) for rectangle, own, _ in nodes]
        sizes = np.array([len(front) for front in fronts], np.int64)
        updates = sizes - own_sizes
        front_index = np.concatenate(fronts)  # grid unknowns of every front, front after front
        front_start = np.concatenate(([0], np.cumsum(sizes)))
        lookup = _FrontLookup(front_index, sizes, n + 1)
        # One workspace: the factor columns of node i (own_sizes[i] columns of sizes[i] entries,
        # column-major) at factor_start[i], then the update matrices (updates[i] ** 2 entries each,
        # column-major, lower triangle used) at update_base[i], sharing memory as their lifetimes allow.
        factor_start = np.concatenate(([0], np.cumsum(own_sizes * sizes)))
        children_of = [children for _, _, children in nodes]
        update_start, peak = _place_updates(updates, children_of)
        update_base = factor_start[-1] + update_start
        # Where each matrix entry goes: (column, row) = (earlier, later unknown) in the front of the node
        # eliminating the earlier one; the right-hand side's entries go to the rhs row. Values are
        # indexed as [diagonal (n), -conductances (4n), rhs (n)].
        unknowns = np.arange(n)
        entry_node, entry_dst, entry_src = [node_of, node_of], [], [unknowns, 5 * n + unknowns]
        local = lookup(node_of, unknowns)
        entry_dst += [local * sizes[node_of] + local, local * sizes[node_of] + sizes[node_of] - 1]
        rows, cols = np.divmod(unknowns, w)
        for k, dr, dc in DIRECTIONS:
            inside = (rows + dr >= 0) & (rows + dr < h) & (cols + dc >= 0) & (cols + dc < w)
            v = unknowns[inside]
            u = v + dr * w + dc
            earlier = np.where(position[v] < position[u], v, u)
            later = v + u - earlier
            node = node_of[earlier]
            entry_node.append(node)
            entry_dst.append(lookup(node, earlier) * sizes[node] + lookup(node, later))
            entry_src.append(n + k * n + v)
        entry_node = np.concatenate(entry_node)
        by_node = np.argsort(entry_node, kind="stable")
        self._entry_start = np.concatenate(([0], np.cumsum(np.bincount(entry_node, minlength=n_nodes)))).astype(_INDEX)
        self._entry_dst = (np.concatenate(entry_dst) + factor_start[entry_node])[by_node].astype(_INDEX)
        self._entry_src = np.concatenate(entry_src)[by_node].astype(_INDEX)
        self._pieces = _extend_add_pieces(children_of, front_index, front_start, sizes, own_sizes, factor_start,
                                          update_base, lookup)
        self._sizes, self._own_sizes = sizes, own_sizes
        self._factor_start = factor_start.astype(np.int64)
        self._update_base = update_base.astype(np.int64)
        self._front_index = front_index.astype(_INDEX)
        self._front_start = front_start
        self._work = np.zeros(int(factor_start[-1]) + max(peak, 1))
        self._local = np.zeros(int(sizes.max()))
        self._values = np.zeros(6 * n)
        self._ints = np.zeros(3, np.int32)
        self._doubles = np.zeros(2)
        self.flops = float(np.sum(own_sizes ** 3 / 3 + own_sizes ** 2 * updates + own_sizes * updates ** 2))

    def solve(self, diagonal: np.ndarray, conductances: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """x = A^-1 rhs for A = diag(diagonal) - (the conductances on the 8-connected edges).

        Parameters
        ----------
        diagonal : (h, w) array, the matrix diagonal.
        conductances : (4, h, w) array; [k, r, c] joins (r, c) to (r + dr, c + dc) for (k, dr, dc) in
            :data:`DIRECTIONS`; entries whose neighbour lies off the grid are ignored.
        rhs : (h, w) array.

        Returns the (h, w) solution. Raises NotPositiveDefiniteError if a pivot is not positive.
        """
        n = self.shape[0] * self.shape[1]
        self._values[:n] = np.ravel(diagonal)
        np.negative(np.ravel(conductances), out=self._values[n:5 * n])
        self._values[5 * n:] = np.ravel(rhs)
        with _one_blas_thread():
            failed = _factor(self._work, self._values, self._entry_start, self._entry_dst, self._entry_src,
                             *self._pieces, self._sizes, self._own_sizes, self._factor_start, self._update_base,
                             self._ints, self._doubles, _CHARS, _DSYRK, _DGEMM)
        if failed >= 0:
            raise NotPositiveDefiniteError(f"matrix is not positive definite (a pivot of dissection node "
                                           f"{failed} is <= 0); check the diagonal and conductances")
        x = np.empty(n)
        _backward(x, self._work, self._factor_start, self._front_index, self._front_start, self._sizes,
                  self._own_sizes, self._local)
        return x.reshape(self.shape)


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
    own = (np.arange(rows.start, rows.stop)[:, None] * width + np.arange(cols.start, cols.stop)).ravel()
    nodes.append(((r0, r1, c0, c1), own, children))
    return len(nodes) - 1


def _extend_add_pieces(children_of, front_index, front_start, sizes, own_sizes, factor_start, update_base,
                       lookup) -> tuple[np.ndarray, ...]:
    """The extend-adds as pieces: (bounds, source, destination, length), workspace offsets.

    A piece is one run of consecutive rows of one column of a child's update matrix (lower triangle)
    that lands on consecutive rows of one column of the parent's front. The pieces of parent i are
    bounds[2 i]:bounds[2 i + 1] (into the parent's own columns: added before its elimination) and
    bounds[2 i + 1]:bounds[2 i + 2] (into its update matrix: added after the dgemm/dsyrk that overwrites it).
    The children's rhs-row diagonal entries are left out (never used).
    """
    n_nodes = len(sizes)
    children = np.array([c for cs in children_of for c in cs], np.int64)
    parents = np.repeat(np.arange(n_nodes), [len(cs) for cs in children_of])
    if len(children) == 0:
        return np.zeros(2 * n_nodes + 1, _INDEX), *(np.zeros(0, _INDEX),) * 3
    lengths = sizes[children] - own_sizes[children]
    relative_start = np.concatenate(([0], np.cumsum(lengths)))
    pair = np.repeat(np.arange(len(children)), lengths)
    within = np.arange(relative_start[-1]) - relative_start[pair]
    relative = lookup(parents[pair], front_index[front_start[children][pair] + own_sizes[children][pair] + within])
    counts = np.zeros(2 * n_nodes, np.int64)
    _piece_loop(children, parents, lengths, relative, relative_start, own_sizes, update_base, factor_start,
                sizes, counts, np.zeros((0, 3), np.int64))
    bounds = np.concatenate(([0], np.cumsum(counts)))
    pieces = np.zeros((bounds[-1], 3), np.int64)
    _piece_loop(children, parents, lengths, relative, relative_start, own_sizes, update_base, factor_start,
                sizes, bounds[:-1].copy(), pieces)
    return tuple(a.astype(_INDEX) for a in (bounds, pieces[:, 0], pieces[:, 1], pieces[:, 2]))


@numba.njit(cache=True)
def _piece_loop(children, parents, lengths, relative, relative_start, own_sizes, update_base, factor_start, sizes,
                next_slot, pieces):
    """Enumerate the extend-add pieces child after child, run after run, column after column; each goes
    to the group 2 parent + (lands in the parent's update matrix), at ``next_slot[group]`` (advanced).
    With an empty ``pieces`` this counts them: next_slot starts at zeros and ends as the group sizes.

    A run is a maximal stretch of a child's update rows that land on consecutive parent rows; the piece
    of column jc of a run [first, end) covers its rows from max(first, jc) (lower triangle) for every
    jc < end except the child's last column (the rhs row's diagonal, never used).
    """
    fill = len(pieces) > 0
    for t in range(len(children)):
        child, parent, uc = children[t], parents[t], lengths[t]
        rel = relative[relative_start[t]:relative_start[t] + uc]
        s, f = own_sizes[parent], sizes[parent]
        run_first = 0
        while run_first < uc:
            run_end = run_first + 1
            while run_end < uc and rel[run_end] == rel[run_end - 1] + 1:
                run_end += 1
            for jc in range(min(run_end, uc - 1)):
                first = max(run_first, jc)
                column, row = rel[jc], rel[first]
                into_update = column >= s
                group = 2 * parent + into_update
                if fill:
                    slot = next_slot[group]
                    pieces[slot, 0] = update_base[child] + jc * uc + first
                    if into_update:
                        pieces[slot, 1] = update_base[parent] + (column - s) * (f - s) + row - s
                    else:
                        pieces[slot, 1] = factor_start[parent] + column * f + row
                    pieces[slot, 2] = run_end - first
                next_slot[group] += 1
            run_first = run_end


@numba.njit(**_NJIT)
def _add_pieces(work, source, destination, length, first, last):
    """Add the extend-add pieces first..last - 1 (see :func:`_extend_add_pieces`) within ``work``."""
    for p in range(first, last):
        src, dst = source[p], destination[p]
        for k in range(length[p]):
            work[dst + k] += work[src + k]


@numba.njit(**_NJIT)
def _factor(work, values, entry_start, entry_dst, entry_src, bounds, source, destination, length, sizes,
            own_sizes, factor_start, update_base, ints, doubles, chars, dsyrk, dgemm):
    """Multifrontal numeric factorisation over the nodes in postorder, the right-hand side's row
    included (so the forward substitution is done too); -1, or the node whose pivot failed.

    A node's front is split in two: its first s columns are assembled in place in the factor storage
    and factored there (:func:`_factor_columns`), its trailing block (the update matrix its parent
    adds) is written from them by dgemm or dsyrk, then the children's contributions to it are added.
    """
    lower, no, transposed = chars[0:].ctypes, chars[1:].ctypes, chars[2:].ctypes
    doubles[0], doubles[1] = -1.0, 0.0
    for i in range(len(sizes)):
        f = sizes[i]
        s = own_sizes[i]
        columns = work[factor_start[i]:factor_start[i] + s * f]
        update = work[update_base[i]:]
        columns[:] = 0.0
        for e in range(entry_start[i], entry_start[i + 1]):
            work[entry_dst[e]] += values[entry_src[e]]
        _add_pieces(work, source, destination, length, bounds[2 * i], bounds[2 * i + 1])
        if not _factor_columns(columns, s, f):
            return i
        below = columns[s:]
        ints[0], ints[1], ints[2] = s, f, f - s
        if f - s <= GEMM_MAX_UPDATE:
            dgemm(no, transposed, ints[2:].ctypes, ints[2:].ctypes, ints[0:].ctypes, doubles[0:].ctypes,
                  below.ctypes, ints[1:].ctypes, below.ctypes, ints[1:].ctypes, doubles[1:].ctypes, update.ctypes,
                  ints[2:].ctypes)
        else:
            dsyrk(lower, no, ints[2:].ctypes, ints[0:].ctypes, doubles[0:].ctypes, below.ctypes, ints[1:].ctypes,
                  doubles[1:].ctypes, update.ctypes, ints[2:].ctypes)
        _add_pieces(work, source, destination, length, bounds[2 * i + 1], bounds[2 * i + 2])
    return -1


@numba.njit(**_NJIT)
def _factor_columns(columns, s, f):
    """Cholesky-factor the first s columns of an f-row front in place (column-major, lower triangle):
    [[A11], [A21]] -> [[L11], [L21]] with L11 L11^T = A11 and L21 = A21 L11^-T. Right-looking, two
    columns at a time: each pair is finished, then subtracted from the later columns in one pass.
    False if a pivot is not positive (or NaN)."""
    for j in range(0, s, 2):
        first = columns[j * f:(j + 1) * f]
        if not _finish_column(first, j):
            return False
        if j + 1 == s:
            break
        second = columns[(j + 1) * f:(j + 2) * f]
        l, dst, src = first[j + 1], second[j + 1:], first[j + 1:]
        for r in range(len(dst)):
            dst[r] -= l * src[r]
        if not _finish_column(second, j + 1):
            return False
        for k in range(j + 2, s):
            l0, l1 = first[k], second[k]
            dst, src0, src1 = columns[k * f + k:(k + 1) * f], first[k:], second[k:]
            for r in range(len(dst)):
                dst[r] -= l0 * src0[r] + l1 * src1[r]
    return True


@numba.njit(**_NJIT)
def _finish_column(column, j):
    """Column j of the factor from its updated values: the pivot's square root, the rest divided by it."""
    pivot = column[j]
    if not pivot > 0.0:
        return False
    d = np.sqrt(pivot)
    column[j] = d
    below = column[j + 1:]
    inverse = 1.0 / d
    for r in range(len(below)):
        below[r] *= inverse
    return True


@numba.njit(**_NJIT)
def _backward(x, work, factor_start, front_index, front_start, sizes, own_sizes, local_buffer):
    """x = L^-T y over the nodes in reverse postorder (the backward substitution); y is the factor's
    rhs row, the last entry of every factor column."""
    for i in range(len(sizes) - 1, -1, -1):
        f, s, start = sizes[i], own_sizes[i], factor_start[i]
        index = front_index[front_start[i]:front_start[i] + f - 1]
        local = local_buffer[:f - 1]
        ring, ring_index = local[s:], index[s:]  # (slices: loops from 0 index without wrap-around)
        for k in range(len(ring)):
            ring[k] = x[ring_index[k]]
        for k in range(s - 1, -1, -1):
            column = work[start + k * f:start + (k + 1) * f]
            below, solved = column[k + 1:f - 1], local[k + 1:]
            acc = column[f - 1]
            for q in range(len(below)):
                acc -= below[q] * solved[q]
            local[k] = acc / column[k]
        own, own_index = local[:s], index[:s]
        for k in range(len(own)):
            x[own_index[k]] = own[k]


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


def _ring(rectangle: tuple[int, int, int, int], h: int, w: int, position: np.ndarray) -> np.ndarray:
    """The grid points around a rectangle (r0, r1, c0, c1) of an (h, w) grid, in elimination order."""
    r0, r1, c0, c1 = rectangle
    rows = np.arange(max(r0 - 1, 0), min(r1 + 1, h))
    cols = np.arange(max(c0 - 1, 0), min(c1 + 1, w))
    inner = ((rows >= r0) & (rows < r1))[:, None] & ((cols >= c0) & (cols < c1))[None, :]
    ring = (rows[:, None] * w + cols)[~inner]
    return ring[np.argsort(position[ring])]


class _FrontLookup:
    """Local index of a grid unknown within a node's front: ``lookup(nodes, unknowns)`` (arrays)."""

    def __init__(self, front_index: np.ndarray, sizes: np.ndarray, n: int):
        node = np.repeat(np.arange(len(sizes)), sizes)
        keys = node * n + front_index
        self._order = np.argsort(keys)
        self._keys = keys[self._order]
        self._local = (np.arange(len(front_index)) - np.repeat(np.cumsum(sizes) - sizes, sizes))[self._order]
        self._n = n

    def __call__(self, nodes: np.ndarray, unknowns: np.ndarray) -> np.ndarray:
        keys = nodes * self._n + unknowns
        at = np.searchsorted(self._keys, keys)
        assert np.array_equal(self._keys[np.minimum(at, len(self._keys) - 1)], keys), "unknown not in front"
        return self._local[at]
