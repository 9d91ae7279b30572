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
dense steps on each: the Cholesky factor of the front's own columns (left-looking by panels of four
columns) and the update matrix. Their multiply-adds run in one block kernel written as LLVM vector
code (:func:`_block_product`, a numba intrinsic: LLVM's loop vectoriser does not make it from loops),
which replaced OpenBLAS: ``dgemm``/``dsyrk`` for the update matrices (~1700 calls, mostly small, each
with a fixed cost, and ``dgemm`` computing both triangles) and before that ``dpotrf`` + ``dtrsm`` for
the own columns.

The right-hand side rides along as one extra row at the bottom of every front (the Cholesky factor of
[[A, b], [b^T, *]] ends in the row (L^-1 b)^T): the forward substitution is done by the same kernels
and extend-adds as the factorisation, and only the backward substitution runs separately, over the
stored factor columns.

Cost on the confidence maps' 143 x 100 grid (1695 fronts, 32 Mflop per factorisation with the rhs
row; thread CPU): on one AVX-512 core ~1.9 ms to factor, 0.37 ms backward; on one AMD Zen 3 core
(AVX2, 2.45 GHz) ~2.2 ms and 0.47 ms. Of the factorisation, roughly a quarter each: the extend-adds
(~96 000 pieces of 8 values on average), the update matrices, the own columns (half of it the panels'
scalar diagonal blocks and row loops), and zeroing and assembly with the rest. Measured and not kept:
numba loop kernels for the update matrices (4x slower than dgemm), merging small fronts into their
parents (more flops for fewer fronts), dissections chosen by a flop/front-count cost model (up to 8 %
fewer flops, no faster), extend-adds as blocks of columns (13 179 blocks instead of 96 337 pieces: 1.01x).
"""

from __future__ import annotations

import llvmlite.binding as llvm
import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic

LEAF_SIZE = 16  # a rectangle of at most this many unknowns is one dense block (measured: 8-32 alike)
# Stencil directions of the conductances (k, row offset, column offset): the edge from (r, c) to
# (r + dr, c + dc); each edge is stored once, at its lower-right end for k < 3 and lower-left for k = 3.
DIRECTIONS = ((0, -1, 0), (1, 0, -1), (2, -1, -1), (3, 1, -1))
_NJIT = dict(cache=True, nogil=True, boundscheck=False, fastmath=True)
# The panel kernels' sums of products keep their written order (fastmath without 'reassoc'): the order
# LLVM picks for them depends on the code around them (where they are inlined), and that differed
# between a process compiling the kernels and one loading them from numba's cache (solutions up to
# 6e-12 apart, so scans were not reproducible from one process to the next).
_NJIT_ORDERED = dict(_NJIT, fastmath={"nnan", "ninf", "nsz", "arcp", "contract", "afn"})
# Workspace offsets and grid indices are unsigned: numba then skips its negative-index wrap-around in
# the kernels' inner loops (measured: the extend-adds 0.82 -> 0.40 ms, the backward 0.49 -> 0.37 ms).
_INDEX = np.uint64
# The block kernel works on vectors of LANES doubles (LLVM vector types): 8 where the CPU has AVX-512
# (one register), 4 elsewhere (one AVX2 register, two NEON ones). It writes update matrices in blocks of
# BLOCK_ROWS x BLOCK_COLUMNS, or TALL_BLOCK_ROWS x TALL_BLOCK_COLUMNS from order TALL_BLOCK_MIN_UPDATE on,
# and subtracts the finished own columns from panels of PANEL_COLUMNS columns, PANEL_ROWS rows at a time
# (:func:`_factor_four` factors a whole panel); row counts are multiples of LANES. The shapes keep a
# block's sums in the vector registers (32 with AVX-512, 16 with AVX2). Measured (thread CPU, solve of the
# 143 x 100 / 510 x 512 grids): on AVX-512, 8 x 8 best among 8-24 x 4-8 for the small fronts, 16 x 8 for
# the large ones, panels of 4 columns 0.78x the whole solve's time before the kernel, of 8 0.81x, of 2
# 0.83x; on AVX2 (Zen 3), the AVX-512 shapes with 8 lanes 1.29x / 1.49x the time of 4 lanes with 8 x 4
# blocks and 8 x 6 tall ones; 12 x 4 or 8 x 6 small blocks and 4 or 12 panel rows within 2 %, 16 x 4
# tall blocks 1.3x on the large grid.
TALL_BLOCK_MIN_UPDATE, PANEL_COLUMNS = 64, 4
if "+avx512f" in (numba.config.CPU_FEATURES or llvm.get_host_cpu_features().flatten()):
    LANES = 8
    BLOCK_ROWS, BLOCK_COLUMNS, TALL_BLOCK_ROWS, TALL_BLOCK_COLUMNS, PANEL_ROWS = 8, 8, 16, 8, 8
else:
    LANES = 4
    BLOCK_ROWS, BLOCK_COLUMNS, TALL_BLOCK_ROWS, TALL_BLOCK_COLUMNS, PANEL_ROWS = 8, 4, 8, 6, 8
# The kernels read whole vectors past the last row they use (never stored): the workspace ends in this
# many spare values so that such reads stay inside it.
_READ_PAST = max(TALL_BLOCK_ROWS, BLOCK_ROWS, PANEL_ROWS) + max(TALL_BLOCK_COLUMNS, BLOCK_COLUMNS)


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
        self._work = np.zeros(int(factor_start[-1]) + max(peak, 1) + _READ_PAST)
        self._local = np.zeros(int(sizes.max()))
        self._values = np.zeros(6 * n)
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
        h, w = self.shape
        n = h * w
        self._values[:n].reshape(h, w)[...] = diagonal
        np.negative(conductances, out=self._values[n:5 * n].reshape(4, h, w))   # one pass, also for strided views
        self._values[5 * n:].reshape(h, w)[...] = rhs
        failed = _factor(self._work, self._values, self._entry_start, self._entry_dst, self._entry_src,
                         *self._pieces, self._sizes, self._own_sizes, self._factor_start, self._update_base)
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
            own_sizes, factor_start, update_base):
    """Multifrontal numeric factorisation over the nodes in postorder, the right-hand side's row
    included (so the forward substitution is done too); -1, or the node whose pivot failed.

    A node's front is split in two: its first s columns are assembled in place in the factor storage
    and factored there (:func:`_factor_columns`), its trailing block (the update matrix its parent
    adds) is written from them (:func:`_write_update`), then the children's contributions to it are added.
    """
    for i in range(len(sizes)):
        f = sizes[i]
        s = own_sizes[i]
        columns = work[factor_start[i]:factor_start[i] + s * f]
        columns[:] = 0.0
        for e in range(entry_start[i], entry_start[i + 1]):
            work[entry_dst[e]] += values[entry_src[e]]
        _add_pieces(work, source, destination, length, bounds[2 * i], bounds[2 * i + 1])
        if not _factor_columns(work, factor_start[i], s, f):
            return i
        _write_update(work, factor_start[i] + s, f, update_base[i], f - s, s)
        _add_pieces(work, source, destination, length, bounds[2 * i + 1], bounds[2 * i + 2])
    return -1


@numba.njit(**_NJIT)
def _write_update(work, below, ld, update, u, s):
    """The update matrix -B B^T (u x u, column-major, lower triangle and diagonal blocks written) at
    ``update``, of the u x s block B at ``below`` (leading dimension ``ld``), in blocks of BLOCK_ROWS x
    BLOCK_COLUMNS (TALL_BLOCK_ROWS x TALL_BLOCK_COLUMNS for u >= TALL_BLOCK_MIN_UPDATE)."""
    tall = u >= TALL_BLOCK_MIN_UPDATE
    rows, columns = (TALL_BLOCK_ROWS, TALL_BLOCK_COLUMNS) if tall else (BLOCK_ROWS, BLOCK_COLUMNS)
    for j in range(0, u, columns):
        for r in range(j, u, rows):
            if tall:
                _tall_block(work, below + r, below + j, ld, s, update + j * u + r, u, min(rows, u - r),
                            min(columns, u - j))
            else:
                _block(work, below + r, below + j, ld, s, update + j * u + r, u, min(rows, u - r), min(columns, u - j))


@numba.njit(**_NJIT)
def _factor_columns(work, start, s, f):
    """Cholesky-factor the first s columns of the f-row front at ``start`` in place (column-major, lower
    triangle): [[A11], [A21]] -> [[L11], [L21]] with L11 L11^T = A11 and L21 = A21 L11^-T.

    Left-looking by panels of BLOCK_COLUMNS columns: the finished columns are subtracted from a panel by
    the block kernel, then the panel is factored right-looking (:func:`_factor_panel`). False if a pivot
    is not positive (or NaN)."""
    for j in range(0, s, PANEL_COLUMNS):
        end = min(j + PANEL_COLUMNS, s)
        if j > 0:   # (the first panel has no finished columns to subtract)
            for r in range(j, f, PANEL_ROWS):
                _subtract_block(work, start + r, start + j, f, j, start + j * f + r, f, min(PANEL_ROWS, f - r),
                                end - j)
        if not _factor_panel(work[start:start + s * f], j, end, f):
            return False
    return True


@numba.njit(**_NJIT_ORDERED)
def _factor_panel(columns, first, end, f):
    """Factor columns first..end - 1 of an f-row front, every earlier column already subtracted from them.
    Four columns (a whole panel) in one pass over the rows (:func:`_factor_four`); fewer right-looking,
    two at a time: each pair is finished, then subtracted from the later columns. False if a pivot is not
    positive (or NaN)."""
    if end - first == 4:
        return _factor_four(columns, first, f)
    for j in range(first, end, 2):
        one = columns[j * f:(j + 1) * f]
        if not _finish_column(one, j):
            return False
        if j + 1 == end:
            break
        two = columns[(j + 1) * f:(j + 2) * f]
        l, dst, src = one[j + 1], two[j + 1:], one[j + 1:]
        for r in range(len(dst)):
            dst[r] -= l * src[r]
        if not _finish_column(two, j + 1):
            return False
        for k in range(j + 2, end):
            l0, l1 = one[k], two[k]
            dst, src0, src1 = columns[k * f + k:(k + 1) * f], one[k:], two[k:]
            for r in range(len(dst)):
                dst[r] -= l0 * src0[r] + l1 * src1[r]
    return True


@numba.njit(**_NJIT_ORDERED)
def _factor_four(columns, j, f):
    """Factor columns j..j + 3 of an f-row front (earlier columns already subtracted): the 4 x 4 diagonal
    block by scalars, then every row below it in one loop (a row's four values by forward substitution)."""
    c0, c1 = columns[j * f:(j + 1) * f], columns[(j + 1) * f:(j + 2) * f]
    c2, c3 = columns[(j + 2) * f:(j + 3) * f], columns[(j + 3) * f:(j + 4) * f]
    if not c0[j] > 0.0:
        return False
    d0 = np.sqrt(c0[j])
    i0 = 1.0 / d0
    l10, l20, l30 = c0[j + 1] * i0, c0[j + 2] * i0, c0[j + 3] * i0
    p1 = c1[j + 1] - l10 * l10
    if not p1 > 0.0:
        return False
    d1 = np.sqrt(p1)
    i1 = 1.0 / d1
    l21, l31 = (c1[j + 2] - l20 * l10) * i1, (c1[j + 3] - l30 * l10) * i1
    p2 = c2[j + 2] - l20 * l20 - l21 * l21
    if not p2 > 0.0:
        return False
    d2 = np.sqrt(p2)
    i2 = 1.0 / d2
    l32 = (c2[j + 3] - l30 * l20 - l31 * l21) * i2
    p3 = c3[j + 3] - l30 * l30 - l31 * l31 - l32 * l32
    if not p3 > 0.0:
        return False
    d3 = np.sqrt(p3)
    i3 = 1.0 / d3
    c0[j], c0[j + 1], c0[j + 2], c0[j + 3] = d0, l10, l20, l30
    c1[j + 1], c1[j + 2], c1[j + 3] = d1, l21, l31
    c2[j + 2], c2[j + 3] = d2, l32
    c3[j + 3] = d3
    t0, t1, t2, t3 = c0[j + 4:], c1[j + 4:], c2[j + 4:], c3[j + 4:]
    for r in range(len(t0)):
        x0 = t0[r] * i0
        x1 = (t1[r] - x0 * l10) * i1
        x2 = (t2[r] - x0 * l20 - x1 * l21) * i2
        x3 = (t3[r] - x0 * l30 - x1 * l31 - x2 * l32) * i3
        t0[r], t1[r], t2[r], t3[r] = x0, x1, x2, x3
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


def _block_product(lanes: int, n_rows: int, n_columns: int, subtract: bool):
    """A numba intrinsic ``block(work, a, b, ld, k, c, ldc, rows, columns)``:

        work[c + j ldc + i] = [work[c + j ldc + i] if subtract else 0] - sum_{p < k} work[a + p ld + i] * work[b + p ld + j]

    for i < rows <= n_rows and j < columns <= n_columns (all offsets uint64, in values), n_rows a
    multiple of ``lanes``. The block's n_rows x n_columns sums stay in registers as LLVM vectors of
    ``lanes`` doubles, one fused multiply-add per vector per column and p; rows past ``rows`` are read
    (whole vectors) but not stored: whole vectors go out by plain stores, the last partial one by a
    masked store (on AMD Zen 3 masked stores everywhere made the whole solve 1.16x slower). LLVM's loop
    vectoriser does not build this from loops (measured: 4x slower than BLAS dgemm); written as vectors
    it is 0.6-0.8x the time of OpenBLAS's dgemm on the small fronts and
    0.65x its dsyrk on the large ones, for the lower triangle alone.
    """

    @intrinsic
    def block(typingctx, work, a, b, ld, k, c, ldc, rows, columns):
        offsets = (a, b, ld, k, c, ldc, rows, columns)
        if not (isinstance(work, types.Array) and work.dtype == types.float64 and work.ndim == 1 and work.layout == "C"
                and all(isinstance(t, types.Integer) for t in offsets)):
            return None
        signature = types.void(work, *([types.int64] * len(offsets)))  # the offsets converted to int64

        def codegen(context, builder, sig, args):
            data = context.make_array(sig.args[0])(context, builder, args[0]).data
            a, b, ld, k, c, ldc, rows, columns = args[1:]
            i32, i64 = ir.IntType(32), ir.IntType(64)
            vector = ir.VectorType(ir.DoubleType(), lanes)
            pointer = vector.as_pointer()
            mask_type = ir.VectorType(ir.IntType(1), lanes)
            fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vector, [vector] * 3),
                                                 f"llvm.fma.v{lanes}f64")
            store = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(ir.VoidType(), [vector, pointer, i32, mask_type]),
                f"llvm.masked.store.v{lanes}f64.p0")
            zeros = ir.Constant(ir.VectorType(i32, lanes), [0] * lanes)

            def broadcast(value, vector_type):
                one = builder.insert_element(ir.Constant(vector_type, ir.Undefined), value, ir.Constant(i32, 0))
                return builder.shuffle_vector(one, ir.Constant(vector_type, ir.Undefined), zeros)

            def at(*offsets):
                total = offsets[0]
                for offset in offsets[1:]:
                    total = builder.add(total, offset)
                return builder.gep(data, [total])

            vectors = n_rows // lanes
            sums = [[cgutils.alloca_once_value(builder, ir.Constant(vector, [0.0] * lanes))
                     for _ in range(n_columns)] for _ in range(vectors)]
            with cgutils.for_range(builder, k) as loop:
                step = builder.mul(loop.index, ld)
                left = [builder.load(builder.bitcast(at(a, step, ir.Constant(i64, m * lanes)), pointer), align=8)
                        for m in range(vectors)]
                for j in range(n_columns):
                    right = broadcast(builder.load(at(b, step, ir.Constant(i64, j))), vector)
                    for m in range(vectors):
                        builder.store(builder.call(fma, [left[m], right, builder.load(sums[m][j])]), sums[m][j])
            lane = ir.Constant(ir.VectorType(i64, lanes), list(range(lanes)))

            def write(m, mask):
                for j in range(n_columns):
                    with builder.if_then(builder.icmp_signed("<", ir.Constant(i64, j), columns)):
                        target = builder.bitcast(at(c, builder.mul(ir.Constant(i64, j), ldc),
                                                    ir.Constant(i64, m * lanes)), pointer)
                        total = builder.load(sums[m][j])
                        value = builder.fsub(builder.load(target, align=8), total) if subtract else builder.fneg(total)
                        if mask is None:
                            builder.store(value, target, align=8)
                        else:
                            builder.call(store, [value, target, ir.Constant(i32, 8), mask])

            for m in range(vectors):   # whole vectors by plain stores, the last rows' by masked ones (slow on AMD)
                below = builder.sub(rows, ir.Constant(i64, m * lanes))
                with builder.if_else(builder.icmp_signed(">=", below, ir.Constant(i64, lanes))) as (whole, part):
                    with whole:
                        write(m, None)
                    with part, builder.if_then(builder.icmp_signed(">", below, ir.Constant(i64, 0))):
                        write(m, builder.icmp_signed("<", lane, broadcast(below, ir.VectorType(i64, lanes))))
            return context.get_dummy_value()

        return signature, codegen

    return block


_block = _block_product(LANES, BLOCK_ROWS, BLOCK_COLUMNS, subtract=False)
_tall_block = _block_product(LANES, TALL_BLOCK_ROWS, TALL_BLOCK_COLUMNS, subtract=False)
_subtract_block = _block_product(LANES, PANEL_ROWS, PANEL_COLUMNS, subtract=True)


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
