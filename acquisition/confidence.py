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

The Dirichlet problem is symmetric positive definite, with conductances spanning five decades and
a smallest eigenvalue near 1e-7 of the largest, which makes iterative solvers slow to reach 1e-3 in
every pixel. It is therefore solved directly: the sparsity pattern depends on the image shape only, so
:class:`acquisition.grid_cholesky.GridCholesky` orders the grid and lays out its sparse Cholesky factor
once per shape, and each frame costs one numeric factorisation and one solve, exact to rounding.
"""

from __future__ import annotations

import numba
import numpy as np

from acquisition.grid_cholesky import GridCholesky
from pipeline.errors import InputError

EPS = float(np.finfo(np.float64).eps)  # the reference's guard in its min-max normalisations
CONDUCTANCE_FLOOR = 1e-5  # added to every edge conductance by the reference (its "10e-6")
_NJIT = dict(cache=True, nogil=True, boundscheck=False, fastmath=True)
# The exponential's flags: no 'reassoc' (LLVM may then not reorder its sums, so the bits are the same
# whether numba compiled the kernel or loaded it from its cache; see acquisition.grid_cholesky), no
# 'nnan' / 'ninf' (the exponents hold -inf off the image)
_NJIT_EXP = dict(_NJIT, fastmath={"nsz", "arcp", "contract", "afn"})
# exp(x) + CONDUCTANCE_FLOOR == CONDUCTANCE_FLOOR in float64 for x below this (exp(-60) = 8.8e-27 is
# under half an ulp of the floor, 8.5e-22), so the exponentials there are taken as 0.
_EXP_ZERO_BELOW = -60.0
_LOG2_E = 1.4426950408889634
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10   # fdlibm's split of ln 2
_ROUNDING_SHIFT = 1.5 * 2.0 ** 52   # (x + shift) - shift rounds x to an integer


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
    one size reuse its symbolic factorisation.
    """
    key = (float(alpha), float(beta), float(gamma))
    mapper = _MAPPERS.get(key)
    if mapper is None:
        mapper = _MAPPERS[key] = ConfidenceMapper(*key)
    return mapper(image)


class ConfidenceMapper:
    """Confidence maps of a stream of frames; keeps the factorisation layout of the last frame size.

    Parameters
    ----------
    alpha, beta, gamma : the method's parameters (see the module docstring).
    """

    def __init__(self, alpha: float = 2.0, beta: float = 90.0, gamma: float = 0.05):
        for name, value in (("alpha", alpha), ("beta", beta), ("gamma", gamma)):
            if not np.isfinite(value) or value < 0:
                raise ConfidenceInputError(f"{name} = {value} must be a finite number >= 0")
        self.alpha, self.beta, self.gamma = float(alpha), float(beta), float(gamma)
        self._cholesky: GridCholesky | None = None  # and the buffers below, for the last frame shape
        self._conductances = self._degree = self._source = np.zeros((0, 0))
        self._exp_scales = np.zeros(0, np.int64)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """The (H, W) confidence map of ``image`` (see :func:`confidence_map`)."""
        scaled = _checked(image)
        height, width = scaled.shape
        if self._cholesky is None or self._cholesky.shape != (height - 2, width):
            self._cholesky = GridCholesky((height - 2, width))
            self._conductances = np.zeros((4, height, width))
            self._degree = np.zeros((height, width))
            self._source = np.zeros((height - 2, width))
            self._exp_scales = np.zeros(self._conductances.size, np.int64)
        _conductances(scaled, self.alpha, self.beta, self.gamma, self._conductances, self._degree, self._source,
                      self._exp_scales)
        out = np.empty((height, width))
        out[0] = 1.0
        out[-1] = 0.0
        np.clip(self._cholesky.solve(self._degree[1:-1], self._conductances[:, 1:-1], self._source), 0.0, 1.0,
                out=out[1:-1])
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


def _conductances(scaled, alpha, beta, gamma, conductances, degree, source, exp_scales):
    """The reference's edge conductances of the (H, W) image ``scaled`` (in [0, 1]).

    conductances (4, H, W): [k, r, c] joins (r, c) to (r + dr, c + dc) for (k, dr, dc) in
    :data:`acquisition.grid_cholesky.DIRECTIONS` (vertical, horizontal, two diagonals), 0 where that
    neighbour is off the image; degree (H, W): each pixel's summed conductance; source (H - 2, W): the
    conductance of each unknown of the first unknown row to the source row (the right-hand side);
    exp_scales: (4 H W,) int64 scratch for :func:`_exp_nonpositive`.
    """
    _edge_exponents(scaled, alpha, beta, gamma, conductances)
    _exp_nonpositive(conductances, exp_scales)
    _degrees(conductances, degree, source)


# The kernels below loop over row slices from index 0, so numba drops its negative-index wrap-around
# and vectorises them (edges between rows r - 1 and r are the rows' slices side by side).
@numba.njit(**_NJIT)
def _edge_exponents(scaled, alpha, beta, gamma, exponents):
    """-beta times each edge's normalised weight (see the module docstring), -inf off the image."""
    h, w = scaled.shape
    exponents[:] = -np.inf
    weighted = np.empty((h, w))
    for r in range(h):
        attenuation = 1.0 - np.exp(-alpha * (r / (h - 1)))
        row, out = scaled[r], weighted[r]
        for c in range(w):
            out[c] = row[c] * attenuation
    # |intensity differences| first, with the maxima of the vertical and of the other edges
    max_vertical = 0.0
    max_other = 0.0
    for r in range(h):
        here = weighted[r]
        if r > 0:
            max_vertical = max(max_vertical, _differences(here, weighted[r - 1], exponents[0, r]))
        max_other = max(max_other, _differences(here[1:], here[:-1], exponents[1, r, 1:]))
        if r > 0:
            max_other = max(max_other, _differences(here[1:], weighted[r - 1, :-1], exponents[2, r, 1:]))
        if r < h - 1:
            max_other = max(max_other, _differences(here[1:], weighted[r + 1, :-1], exponents[3, r, 1:]))
    # The reference's two min-max normalisations (the minimum is 0: its diagonal entries count), the
    # horizontal penalty gamma on the non-vertical edges, times -beta.
    s1 = 1.0 / (max(max_vertical, max_other) + EPS)
    m2 = max(max_vertical * s1, max_other * s1 + gamma) if w > 1 else max_vertical * s1
    slope = -beta * s1 / (m2 + EPS)
    penalty = -beta * gamma / (m2 + EPS)
    for r in range(h):
        if r > 0:
            _scale(exponents[0, r], slope, 0.0)
            _scale(exponents[2, r, 1:], slope, penalty)
        _scale(exponents[1, r, 1:], slope, penalty)
        if r < h - 1:
            _scale(exponents[3, r, 1:], slope, penalty)


@numba.njit(**_NJIT_EXP)
def _exp_nonpositive(values, scales):
    """values = exp(values) in place, for a C-contiguous array of values <= 0 or -inf, within 1 ulp of
    np.exp; 0 below _EXP_ZERO_BELOW. ``scales``: int64 scratch of values.size.

    A vector loop (4 values per AVX2 instruction): x = k ln 2 + r, |r| <= ln 2 / 2, exp(r) by its Taylor
    polynomial to degree 13 (truncation < 1e-17), 2^k built in ``scales``' bits. NumPy's float64 exp is
    scalar libm on AVX2 (it has a SIMD one for AVX-512 only): 0.30 ms for a 145 x 100 image's 58 000
    exponentials there, this 0.09 ms.
    """
    flat = values.reshape(values.size)
    scale = scales.view(np.float64)
    for i in range(len(flat)):
        k = (max(flat[i], _EXP_ZERO_BELOW) * _LOG2_E + _ROUNDING_SHIFT) - _ROUNDING_SHIFT
        scales[i] = np.int64(np.int32(k) + 1023) << 52
    for i in range(len(flat)):
        x = flat[i]
        clamped = max(x, _EXP_ZERO_BELOW)
        k = (clamped * _LOG2_E + _ROUNDING_SHIFT) - _ROUNDING_SHIFT
        r = (clamped - k * _LN2_HI) - k * _LN2_LO
        p = 1.0 / 6227020800.0
        p = p * r + 1.0 / 479001600.0
        p = p * r + 1.0 / 39916800.0
        p = p * r + 1.0 / 3628800.0
        p = p * r + 1.0 / 362880.0
        p = p * r + 1.0 / 40320.0
        p = p * r + 1.0 / 5040.0
        p = p * r + 1.0 / 720.0
        p = p * r + 1.0 / 120.0
        p = p * r + 1.0 / 24.0
        p = p * r + 1.0 / 6.0
        p = p * r + 0.5
        p = p * r + 1.0
        p = p * r + 1.0
        flat[i] = p * scale[i] if x >= _EXP_ZERO_BELOW else 0.0


@numba.njit(**_NJIT)
def _differences(a, b, out):
    """out = |a - b| elementwise; returns its maximum (0 if empty)."""
    largest = 0.0
    for c in range(len(out)):
        v = abs(a[c] - b[c])
        out[c] = v
        largest = max(largest, v)
    return largest


@numba.njit(**_NJIT)
def _scale(values, slope, offset):
    for c in range(len(values)):
        values[c] = values[c] * slope + offset


@numba.njit(**_NJIT)
def _degrees(conductances, degree, source):
    """Add the reference's floor to the conductances exp(-beta g) of the edges on the image, sum each
    pixel's conductances into ``degree`` and the first unknown row's ones to the source into ``source``."""
    _, h, w = conductances.shape
    degree[:] = 0.0
    for r in range(h):
        here = degree[r]
        if r > 0:
            _add_edges(conductances[0, r], here, degree[r - 1])
            _add_edges(conductances[2, r, 1:], here[1:], degree[r - 1, :-1])
        _add_edges(conductances[1, r, 1:], here[1:], here[:-1])
        if r < h - 1:
            _add_edges(conductances[3, r, 1:], here[1:], degree[r + 1, :-1])
    for c in range(w):
        source[0, c] = conductances[0, 1, c] + conductances[2, 1, c]
        if c + 1 < w:
            source[0, c] += conductances[3, 0, c + 1]


@numba.njit(**_NJIT)
def _add_edges(conductances, degree_a, degree_b):
    """conductances += the floor, then added to the degrees of both ends (a and b)."""
    for c in range(len(conductances)):
        g = conductances[c] + CONDUCTANCE_FLOOR
        conductances[c] = g
        degree_a[c] += g
        degree_b[c] += g
