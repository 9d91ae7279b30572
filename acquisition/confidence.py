"""Ultrasound confidence maps: the random walk of Karamalis et al. 2012 (paper II.C), solved fast.

The definition is the one of the authors' released code (and of MONAI's ``UltrasoundConfidenceMap``,
mode "B", sink mode "all"):

1. the image is scaled to [0, 1] by its own minimum and range, then multiplied row-wise by the
   attenuation weight ``1 - exp(-alpha * d)`` with ``d`` the depth running linearly from 0 (first row)
   to 1 (last row);
2. every pixel is joined to its 8 neighbours; an edge's raw weight is the absolute difference of the
   two weighted intensities, divided by the largest one; diagonal and horizontal edges get ``gamma``
   added, everything is divided by the new maximum, and the edge conductance is
   ``exp(-beta * g) + 1e-5``;
3. the first row is the source (confidence 1), the last row the sink (confidence 0); the confidence
   of every other pixel is the probability that a random walk on that graph reaches the source first,
   i.e. the solution of the graph-Laplacian Dirichlet problem ``L_uu x = -L_us 1``.

The Dirichlet problem is symmetric positive definite with conductances spanning five decades, so it
is solved with conjugate gradients preconditioned by a multigrid V-cycle built for its shape: damped
Jacobi on whole columns (each column is a tridiagonal solve, exact along the beam, where the coupling
is strongest), coarsened by merging neighbouring columns in groups of four (the Galerkin operator of a
graph Laplacian under aggregation is again an 8-connected graph Laplacian) down to one column, whose
tridiagonal solve is exact. The grid layout and buffers are built once per image shape; a
:class:`ConfidenceMapper` also keeps its last solution, so a stream of similar frames starts each solve
from the previous map.
"""

from __future__ import annotations

import numba
import numpy as np

from pipeline.errors import InputError

EPS = float(np.finfo(np.float64).eps)  # the reference's guard in its min-max normalisations
CONDUCTANCE_FLOOR = 1e-5  # added to every edge conductance by the reference (its "10e-6")
N_FIELDS = 7  # per level: n, e, d, a (edge conductances), diag, inv_pivot, multiplier
N_VECTORS = 4  # per level: right-hand side, solution, residual scratch, sweep scratch
SMOOTHING_DAMPING = 0.8  # line-Jacobi damping; < 1 keeps the V-cycle positive definite
AGGREGATE = 4  # columns merged into one per coarser level (measured: fewer, cheaper cycles than 2)
_NJIT = dict(cache=True, nogil=True, boundscheck=False, fastmath=True)


class ConfidenceInputError(InputError):
    """An image cannot be turned into a confidence map; the message names the problem and the fix."""


def confidence_map(image: np.ndarray, alpha: float = 2.0, beta: float = 90.0, gamma: float = 0.05) -> np.ndarray:
    """Random-walk confidence map of one B-mode image.

    Parameters
    ----------
    image : (H, W) real array, H >= 3 rows (depth, first row at the transducer) by W >= 1 columns;
        any real dtype (uint8 or float); scaled by its own minimum and range as the reference does.
    alpha, beta, gamma : the method's parameters (see the module docstring).

    Returns
    -------
    (H, W) float64 array in [0, 1]: 1 on the first row, 0 on the last row.

    Uses a module-level :class:`ConfidenceMapper` per parameter set, so repeated calls on frames of
    one stream reuse the grid and warm-start from the previous map.
    """
    key = (float(alpha), float(beta), float(gamma))
    mapper = _MAPPERS.get(key)
    if mapper is None:
        mapper = _MAPPERS[key] = ConfidenceMapper(*key)
    return mapper(image)


class ConfidenceMapper:
    """Confidence maps of a stream of frames: keeps the grid per shape and warm-starts from the last map.

    Parameters
    ----------
    alpha, beta, gamma : the method's parameters (see the module docstring).
    tol : stop when the preconditioned residual norm sqrt(r' M r) falls below this (absolute; the
        solution lies in [0, 1]); the default keeps the map within 1e-3 of the exact solve.
    max_iterations : CG iterations at most; reaching it raises RuntimeError (never a silent map).
    """

    def __init__(self, alpha: float = 2.0, beta: float = 90.0, gamma: float = 0.05,
                 tol: float = 1e-6, max_iterations: int = 500):
        for name, value in (("alpha", alpha), ("beta", beta), ("gamma", gamma), ("tol", tol)):
            if not np.isfinite(value) or value < 0 or (name == "tol" and value == 0):
                raise ConfidenceInputError(f"{name} = {value} must be a finite number >= 0 (tol > 0)")
        self.alpha, self.beta, self.gamma = float(alpha), float(beta), float(gamma)
        self.tol = float(tol)
        self.max_iterations = int(max_iterations)
        self._grid: _Grid | None = None
        self.iterations = 0  # CG iterations of the last solve

    def reset(self) -> None:
        """Forget the previous map: the next solve starts cold."""
        if self._grid is not None:
            self._grid.solution[:] = 0.0

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """The (H, W) confidence map of ``image`` (see :func:`confidence_map`)."""
        image = _checked(image)
        if self._grid is None or self._grid.shape != image.shape:
            self._grid = _Grid(image.shape)
        g = self._grid
        g.load(image, self.alpha, self.beta, self.gamma)
        self.iterations = _pcg(g.fields, g.vectors, g.offsets, g.widths, g.height, g.rhs, g.solution,
                               g.residual, g.direction, g.product, g.precond, self.tol, self.max_iterations)
        if self.iterations < 0:
            g.solution[:] = 0.0
            raise RuntimeError(f"confidence solve did not reach tol={self.tol} in {self.max_iterations} "
                               f"iterations; raise max_iterations or tol")
        out = np.clip(g.solution[:, 1:-1], 0.0, 1.0)
        out[0] = 1.0
        out[-1] = 0.0
        return out


_MAPPERS: dict[tuple[float, float, float], ConfidenceMapper] = {}


def _checked(image) -> np.ndarray:
    """The image as float64 scaled to [0, 1] like the reference, or a ConfidenceInputError."""
    a = np.asarray(image)
    if a.ndim != 2:
        raise ConfidenceInputError(f"confidence map needs a 2-D (rows x columns) image, got shape {a.shape}; "
                                   f"pass one grey-level frame")
    if a.shape[0] < 3 or a.shape[1] < 1:
        raise ConfidenceInputError(f"confidence map needs at least 3 rows (source row, sink row and one "
                                   f"between) and 1 column, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating) or a.dtype == bool):
        raise ConfidenceInputError(f"confidence map needs a real-valued image, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0]
        raise ConfidenceInputError(f"image has {int((~np.isfinite(a)).sum())} NaN/inf pixels (first at row "
                                   f"{bad[0]}, column {bad[1]}); replace them before computing confidence")
    lo = a.min()
    return (a - lo) / (a.max() - lo + EPS)


class _Grid:
    """Buffers of the multigrid hierarchy for one image shape.

    Level l has the image's H rows and w_l columns (w_0 = W, w_{l+1} = ceil(w_l / AGGREGATE), down
    to 1), stored row-major as (H, w_l + 2) with a zero column on each side; rows 0 and H-1 are the
    (zero) Dirichlet rows.
    All levels of one quantity live in one flat array at ``offsets[l]``.
    """

    def __init__(self, shape: tuple[int, int]):
        self.shape = shape
        self.height, width = shape
        widths = [width]
        while widths[-1] > 1:
            widths.append((widths[-1] + AGGREGATE - 1) // AGGREGATE)
        self.widths = np.array(widths, dtype=np.int64)
        sizes = self.height * (self.widths + 2)
        self.offsets = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
        total = int(self.offsets[-1])
        self.fields = np.zeros((N_FIELDS, total))
        self.vectors = np.zeros((N_VECTORS, total))
        fine = (self.height, width + 2)
        self.diffs = np.zeros((4,) + fine)
        self.rhs, self.solution, self.residual, self.direction, self.product, self.precond = (
            np.zeros(fine) for _ in range(6))

    def load(self, scaled: np.ndarray, alpha: float, beta: float, gamma: float) -> None:
        """Conductances of ``scaled`` (the [0, 1] image) on level 0, then the coarse levels and factors."""
        depth = np.linspace(0.0, 1.0, self.height)
        attenuated = scaled * (1.0 - np.exp(-alpha * depth))[:, None]
        max_vertical, max_other = _edge_differences(attenuated, self.diffs)
        # The reference's two min-max normalisations (the minimum is 0: its diagonal entries count).
        s1 = 1.0 / (max(max_vertical, max_other) + EPS)
        m2 = max(max_vertical * s1, max_other * s1 + gamma) if self.shape[1] > 1 else max_vertical * s1
        k = -beta * s1 / (m2 + EPS)
        np.multiply(self.diffs, k, out=self.diffs)
        self.diffs[1:] += -beta * gamma / (m2 + EPS)
        np.exp(self.diffs, out=self.diffs)
        self.diffs += CONDUCTANCE_FLOOR
        _assemble_fine(self.diffs, self.fields, self.rhs)
        _setup(self.fields, self.offsets, self.widths, self.height)


@numba.njit(**_NJIT)
def _edge_differences(image, diffs):
    """|intensity differences| of the 8-connected edges into diffs (4, H, W+2); returns the maxima.

    diffs[0, r, c]: edge (r,c)-(r-1,c) (vertical); [1]: (r,c)-(r,c-1) (horizontal); [2]: (r,c)-(r-1,c-1);
    [3]: (r,c)-(r+1,c-1) (both diagonal), with c counted from 1 (column 0 is padding). Entries that are
    no edge are left 0 here and masked out after the conductances are formed.
    """
    h, w = image.shape
    max_v = 0.0
    max_o = 0.0
    diffs[:] = 0.0
    for r in range(1, h):
        for c in range(w):
            v = abs(image[r, c] - image[r - 1, c])
            diffs[0, r, c + 1] = v
            max_v = max(max_v, v)
    for r in range(h):
        for c in range(1, w):
            v = abs(image[r, c] - image[r, c - 1])
            diffs[1, r, c + 1] = v
            max_o = max(max_o, v)
            if r > 0:
                v = abs(image[r, c] - image[r - 1, c - 1])
                diffs[2, r, c + 1] = v
                max_o = max(max_o, v)
            if r < h - 1:
                v = abs(image[r, c] - image[r + 1, c - 1])
                diffs[3, r, c + 1] = v
                max_o = max(max_o, v)
    return max_v, max_o


@numba.njit(**_NJIT)
def _level(arr, offsets, widths, height, level):
    """The (H, w_l + 2) view of one quantity's flat array on ``level``."""
    return arr[offsets[level]:offsets[level + 1]].reshape(height, widths[level] + 2)


@numba.njit(**_NJIT)
def _assemble_fine(cond, fields, rhs):
    """Level-0 operator from the edge conductances cond (4, H, W+2) of the full grid.

    The unknowns are rows 1..H-2; their edges to the seed rows go into the diagonal (degree) and, for
    the source row, into rhs (H, W+2).
    """
    h = cond.shape[1]
    wp = cond.shape[2]
    w = wp - 2
    size = h * wp
    n = fields[0, :size].reshape(h, wp)
    e = fields[1, :size].reshape(h, wp)
    d = fields[2, :size].reshape(h, wp)
    a = fields[3, :size].reshape(h, wp)
    dg = fields[4, :size].reshape(h, wp)
    n[:] = 0.0
    e[:] = 0.0
    d[:] = 0.0
    a[:] = 0.0
    dg[:] = 0.0
    rhs[:] = 0.0
    # Keep only real edges of the full grid (horizontal/diagonal ones need a left neighbour, c >= 2).
    for r in range(h):
        cond[0, r, 0] = 0.0
        cond[0, r, wp - 1] = 0.0
        for k in range(1, 4):
            cond[k, r, 0] = 0.0
            cond[k, r, 1] = 0.0
            cond[k, r, wp - 1] = 0.0
    for c in range(wp):
        cond[0, 0, c] = 0.0
        cond[2, 0, c] = 0.0
        cond[3, h - 1, c] = 0.0
    for r in range(1, h - 1):
        for c in range(1, w + 1):
            dg[r, c] = (cond[0, r, c] + cond[0, r + 1, c] + cond[1, r, c] + cond[1, r, c + 1]
                        + cond[2, r, c] + cond[2, r + 1, c + 1] + cond[3, r, c] + cond[3, r - 1, c + 1])
            e[r, c] = cond[1, r, c]
            if r >= 2:
                n[r, c] = cond[0, r, c]
                d[r, c] = cond[2, r, c]
            if r <= h - 3:
                a[r, c] = cond[3, r, c]
    for c in range(1, w + 1):
        rhs[1, c] = cond[0, 1, c] + cond[2, 1, c] + cond[3, 0, c + 1]


@numba.njit(**_NJIT)
def _setup(fields, offsets, widths, height):
    """Coarse operators by column aggregation (Galerkin) and the column factorisations."""
    for lv in range(len(widths)):
        if lv > 0:
            _coarsen(fields, offsets, widths, height, lv - 1)
        n = _level(fields[0], offsets, widths, height, lv)
        dg = _level(fields[4], offsets, widths, height, lv)
        inv = _level(fields[5], offsets, widths, height, lv)
        mul = _level(fields[6], offsets, widths, height, lv)
        wp = widths[lv] + 2
        for c in range(1, wp - 1):
            inv[1, c] = 1.0 / dg[1, c]
        for r in range(2, height - 1):
            for c in range(1, wp - 1):
                m = n[r, c] * inv[r - 1, c]
                mul[r, c] = m
                inv[r, c] = 1.0 / (dg[r, c] - n[r, c] * m)


@numba.njit(**_NJIT)
def _coarsen(fields, offsets, widths, height, lv):
    """Level lv+1 = P' A_lv P, P merging the AGGREGATE columns (k-1) AGGREGATE + 1 ... of level lv into k.

    Under aggregation a graph Laplacian stays one: the coarse conductance between two aggregates is the
    sum of the fine ones joining them, and the coarse diagonal is the fine diagonals' sum less twice the
    conductances inside the aggregate.
    """
    fn = _level(fields[0], offsets, widths, height, lv)
    fe = _level(fields[1], offsets, widths, height, lv)
    fd = _level(fields[2], offsets, widths, height, lv)
    fa = _level(fields[3], offsets, widths, height, lv)
    fdg = _level(fields[4], offsets, widths, height, lv)
    cn = _level(fields[0], offsets, widths, height, lv + 1)
    ce = _level(fields[1], offsets, widths, height, lv + 1)
    cd = _level(fields[2], offsets, widths, height, lv + 1)
    ca = _level(fields[3], offsets, widths, height, lv + 1)
    cdg = _level(fields[4], offsets, widths, height, lv + 1)
    for r in range(height):
        for k in range(1, widths[lv + 1] + 1):
            first = (k - 1) * AGGREGATE + 1
            north = fn[r, first]
            diag = fdg[r, first]
            for c in range(first + 1, min(first + AGGREGATE, widths[lv] + 1)):
                # edges inside the aggregate: vertical ones (and the two diagonals) join rows r-1 and r
                north += fn[r, c] + fd[r, c] + (fa[r - 1, c] if r > 0 else 0.0)
                diag += fdg[r, c] - 2.0 * fe[r, c]
            cn[r, k] = north
            cdg[r, k] = diag
            ce[r, k] = fe[r, first]  # the edges into the aggregate on the left are those of its first column
            cd[r, k] = fd[r, first]
            ca[r, k] = fa[r, first]


@numba.njit(**_NJIT)
def _matvec(fields, offsets, widths, height, lv, x, y):
    """y = A_lv x on the unknown rows (x, y: (H, w+2) with zero padding)."""
    n = _level(fields[0], offsets, widths, height, lv)
    e = _level(fields[1], offsets, widths, height, lv)
    d = _level(fields[2], offsets, widths, height, lv)
    a = _level(fields[3], offsets, widths, height, lv)
    dg = _level(fields[4], offsets, widths, height, lv)
    wp = widths[lv] + 2
    for r in range(1, height - 1):
        for c in range(1, wp - 1):
            y[r, c] = (dg[r, c] * x[r, c] - n[r, c] * x[r - 1, c] - n[r + 1, c] * x[r + 1, c]
                       - e[r, c] * x[r, c - 1] - e[r, c + 1] * x[r, c + 1]
                       - d[r, c] * x[r - 1, c - 1] - d[r + 1, c + 1] * x[r + 1, c + 1]
                       - a[r, c] * x[r + 1, c - 1] - a[r - 1, c + 1] * x[r - 1, c + 1])


@numba.njit(**_NJIT)
def _smooth(fields, offsets, widths, height, lv, b, x, t, from_zero, omega):
    """One damped line-Jacobi sweep on level lv: x += omega (M^-1 (b - (A - M) x) - x).

    M holds the columns' tridiagonal blocks (exact along the beam); every column is solved at once, so
    the loops over columns are contiguous and vectorise. ``from_zero``: x is 0 (no coupling to add).
    """
    n = _level(fields[0], offsets, widths, height, lv)
    e = _level(fields[1], offsets, widths, height, lv)
    d = _level(fields[2], offsets, widths, height, lv)
    a = _level(fields[3], offsets, widths, height, lv)
    inv = _level(fields[5], offsets, widths, height, lv)
    mul = _level(fields[6], offsets, widths, height, lv)
    wp = widths[lv] + 2
    for r in range(1, height - 1):  # forward elimination (mul is 0 on row 1, t is 0 on row 0)
        if from_zero:
            for c in range(1, wp - 1):
                t[r, c] = b[r, c] + mul[r, c] * t[r - 1, c]
        else:
            for c in range(1, wp - 1):
                t[r, c] = (b[r, c] + e[r, c] * x[r, c - 1] + e[r, c + 1] * x[r, c + 1]
                           + d[r, c] * x[r - 1, c - 1] + d[r + 1, c + 1] * x[r + 1, c + 1]
                           + a[r, c] * x[r + 1, c - 1] + a[r - 1, c + 1] * x[r - 1, c + 1]
                           + mul[r, c] * t[r - 1, c])
    last = height - 2
    for c in range(1, wp - 1):
        t[last, c] *= inv[last, c]
        x[last, c] += omega * (t[last, c] - x[last, c])
    for r in range(height - 3, 0, -1):  # back substitution in place, then the damped update
        for c in range(1, wp - 1):
            t[r, c] = (t[r, c] + n[r + 1, c] * t[r + 1, c]) * inv[r, c]
            x[r, c] += omega * (t[r, c] - x[r, c])


@numba.njit(**_NJIT)
def _vcycle(fields, vectors, offsets, widths, height, r0, z0):
    """z0 = B r0, B one symmetric V-cycle: damped line Jacobi before and after the coarse correction,
    column aggregation, an exact column solve on the one-column level."""
    nlev = len(widths)
    b = _level(vectors[0], offsets, widths, height, 0)
    b[:] = r0
    for lv in range(nlev - 1):
        b = _level(vectors[0], offsets, widths, height, lv)
        x = _level(vectors[1], offsets, widths, height, lv)
        res = _level(vectors[2], offsets, widths, height, lv)
        t = _level(vectors[3], offsets, widths, height, lv)
        x[:] = 0.0
        _smooth(fields, offsets, widths, height, lv, b, x, t, True, SMOOTHING_DAMPING)
        _matvec(fields, offsets, widths, height, lv, x, res)
        bc = _level(vectors[0], offsets, widths, height, lv + 1)
        bc[:] = 0.0
        for r in range(1, height - 1):
            for c in range(1, widths[lv] + 1):
                bc[r, (c - 1) // AGGREGATE + 1] += b[r, c] - res[r, c]
    last = nlev - 1
    x = _level(vectors[1], offsets, widths, height, last)
    x[:] = 0.0
    _smooth(fields, offsets, widths, height, last, _level(vectors[0], offsets, widths, height, last), x,
            _level(vectors[3], offsets, widths, height, last), True, 1.0)
    for lv in range(nlev - 2, -1, -1):
        b = _level(vectors[0], offsets, widths, height, lv)
        x = _level(vectors[1], offsets, widths, height, lv)
        t = _level(vectors[3], offsets, widths, height, lv)
        xc = _level(vectors[1], offsets, widths, height, lv + 1)
        for r in range(1, height - 1):
            for c in range(1, widths[lv] + 1):
                x[r, c] += xc[r, (c - 1) // AGGREGATE + 1]
        _smooth(fields, offsets, widths, height, lv, b, x, t, False, SMOOTHING_DAMPING)
    z0[:] = _level(vectors[1], offsets, widths, height, 0)


@numba.njit(**_NJIT)
def _dot(u, v):
    s = 0.0
    for r in range(u.shape[0]):
        for c in range(u.shape[1]):
            s += u[r, c] * v[r, c]
    return s


@numba.njit(**_NJIT)
def _pcg(fields, vectors, offsets, widths, height, b, x, r, p, q, z, tol, max_iterations):
    """Solve A_0 x = b by preconditioned CG from the x given; returns the iterations, -1 if not converged."""
    rows, cols = x.shape
    _matvec(fields, offsets, widths, height, 0, x, q)
    r[:] = 0.0
    for i in range(1, rows - 1):
        for c in range(1, cols - 1):
            r[i, c] = b[i, c] - q[i, c]
    _vcycle(fields, vectors, offsets, widths, height, r, z)
    p[:] = z
    rz = _dot(r, z)
    for it in range(max_iterations + 1):
        if np.sqrt(abs(rz)) <= tol:
            return it
        if it == max_iterations:
            break
        _matvec(fields, offsets, widths, height, 0, p, q)
        step = rz / _dot(p, q)
        for i in range(rows):
            for c in range(cols):
                x[i, c] += step * p[i, c]
                r[i, c] -= step * q[i, c]
        _vcycle(fields, vectors, offsets, widths, height, r, z)
        rz_new = _dot(r, z)
        beta = rz_new / rz
        for i in range(rows):
            for c in range(cols):
                p[i, c] = z[i, c] + beta * p[i, c]
        rz = rz_new
    return -1
