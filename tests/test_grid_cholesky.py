"""The grid Cholesky factorisation against SciPy's sparse LU solve of the same 9-point matrices, on grid
shapes from a single unknown to rectangles larger than several dissection levels, with conductances
spanning five decades like the confidence maps' graphs."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from acquisition.grid_cholesky import (_READ_PAST, DIRECTIONS, TALL_BLOCK_MIN_UPDATE, GridCholesky,
                                      NotPositiveDefiniteError, _block_product, _factor_columns, _write_update)
from tests.numba_cache_states import results_in_three_cache_states


def sparse_matrix(diagonal: np.ndarray, conductances: np.ndarray) -> sp.csc_matrix:
    """The matrix GridCholesky.factor describes, built entry by entry from its documented convention."""
    h, w = diagonal.shape
    rows, cols, values = [], [], []
    for k, dr, dc in DIRECTIONS:
        for r in range(h):
            for c in range(w):
                if 0 <= r + dr < h and 0 <= c + dc < w:
                    a, b = r * w + c, (r + dr) * w + c + dc
                    rows += [a, b]
                    cols += [b, a]
                    values += [-conductances[k, r, c]] * 2
    n = h * w
    return (sp.coo_matrix((values, (rows, cols)), shape=(n, n)) + sp.diags(diagonal.ravel())).tocsc()


def laplacian_system(shape, rng, grounding=1e-3):
    """A random graph Laplacian with log-uniform conductances in [1e-5, 1], plus a small grounding."""
    conductances = 10.0 ** rng.uniform(-5, 0, (4,) + shape)
    without_diagonal = sparse_matrix(np.zeros(shape), conductances)
    degree = -np.asarray(without_diagonal.sum(axis=1)).reshape(shape)
    return degree + grounding * rng.random(shape) + 1e-9, conductances


@pytest.mark.parametrize("shape", [(1, 1), (1, 2), (2, 1), (2, 2), (1, 70), (45, 1), (3, 12), (7, 9), (11, 5),
                                   (20, 31), (64, 17), (97, 80)])
def test_solves_like_scipy(shape):
    rng = np.random.default_rng(sum(shape))
    diagonal, conductances = laplacian_system(shape, rng)
    rhs = rng.standard_normal(shape)
    expected = sla.spsolve(sparse_matrix(diagonal, conductances), rhs.ravel()).reshape(shape)
    x = GridCholesky(shape).solve(diagonal, conductances, rhs)
    assert x.shape == shape
    assert np.abs(x - expected).max() <= 1e-9 * np.abs(expected).max()


@pytest.mark.slow
def test_a_solution_is_the_same_whether_numba_compiled_the_kernels_or_loaded_them(tmp_path):
    # three processes on one cache folder: the first compiles every kernel, the second loads them all,
    # the third compiles the factorisation anew against its callees loaded from the cache
    shape = (60, 45)
    rng = np.random.default_rng(3)
    diagonal, conductances = laplacian_system(shape, rng)
    np.savez(tmp_path / "system.npz", d=diagonal, c=conductances, r=rng.standard_normal(shape))
    code = ("import sys, numpy as np\n"
            "from acquisition.grid_cholesky import GridCholesky\n"
            "z = np.load(sys.argv[1])\n"
            "np.save(sys.argv[2], GridCholesky(z['d'].shape).solve(z['d'], z['c'], z['r']))")
    solutions = results_in_three_cache_states(tmp_path, code, tmp_path / "system.npz", ("grid_cholesky._factor-*",))
    assert all(np.array_equal(x, solutions[0]) for x in solutions[1:])


def test_refactoring_the_same_layout_gives_each_matrix_its_own_solution():
    shape = (48, 36)
    rng = np.random.default_rng(5)
    cholesky = GridCholesky(shape)
    rhs = rng.standard_normal(shape)
    for _ in range(3):
        diagonal, conductances = laplacian_system(shape, rng)
        expected = sla.spsolve(sparse_matrix(diagonal, conductances), rhs.ravel()).reshape(shape)
        assert np.abs(cholesky.solve(diagonal, conductances, rhs) - expected).max() <= 1e-9 * np.abs(expected).max()


@pytest.mark.parametrize("own, below", [(1, 0), (1, 3), (2, 1), (3, 4), (4, 0), (4, 5), (5, 3), (6, 9), (7, 2),
                                        (8, 8), (13, 20), (24, 31), (37, 50)])
def test_front_columns_factor_like_numpy(own, below):
    """The own-columns kernel (panels of four columns, the last one of 1-4) against NumPy: the factor
    columns [L11; L21] of a random SPD front, L11 = chol(A11), L21 = A21 L11^-T."""
    rng = np.random.default_rng(own * 100 + below)
    f = own + below
    m = rng.standard_normal((f, f))
    front = m @ m.T + f * np.eye(f)
    l11 = np.linalg.cholesky(front[:own, :own])
    l21 = np.linalg.solve(l11, front[:own, own:]).T
    start = 5
    work = np.full(start + own * f + _READ_PAST, np.nan)
    work[start:start + own * f] = front[:, :own].T.ravel()  # column-major, f rows per column
    assert _factor_columns(work, start, own, f)
    factor = work[start:start + own * f].reshape(own, f).T
    np.testing.assert_allclose(np.tril(factor[:own]), l11, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(factor[own:], l21, rtol=1e-12, atol=1e-12)
    assert np.isnan(work[:start]).all()


@pytest.mark.parametrize("u, s, ld", [(1, 1, 2), (3, 2, 5), (8, 4, 12), (9, 5, 14), (23, 12, 36), (63, 7, 70),
                                      (64, 16, 81), (77, 33, 111), (150, 100, 251)])
def test_update_matrix_is_minus_b_b_transposed(u, s, ld):
    """The update kernel against NumPy: the lower triangle of -B B^T, for orders on both sides of
    TALL_BLOCK_MIN_UPDATE and not multiples of the block sizes; nothing outside the u x u matrix is
    written (its masked stores stop at the last row)."""
    rng = np.random.default_rng(u * s)
    below, update = 3, 3 + s * ld + 4
    work = np.full(update + u * u + _READ_PAST + 7, np.nan)
    work[:update] = rng.standard_normal(update)
    b = work[below:below + s * ld].reshape(s, ld).T[:u]  # u x s, column-major with leading dimension ld
    expected = -b @ b.T
    _write_update(work, below, ld, update, u, s)
    result = work[update:update + u * u].reshape(u, u).T
    lower = np.tril_indices(u)
    np.testing.assert_allclose(result[lower], expected[lower], rtol=1e-13, atol=1e-13)
    assert np.isnan(work[update + u * u:]).all()


@pytest.mark.parametrize("lanes, n_rows, n_columns", [(4, 8, 4), (4, 8, 6), (4, 12, 4), (8, 8, 4), (8, 8, 8),
                                                     (8, 16, 8)])
@pytest.mark.parametrize("subtract", [False, True])
def test_block_kernel_of_either_vector_width(lanes, n_rows, n_columns, subtract):
    """The block kernel for AVX2's and AVX-512's vector widths (whichever this CPU has, the other one
    runs legalised by LLVM) against NumPy on full and partial blocks: C = [C] - A B^T, rows and columns
    past the block's never written."""
    kernel = _block_product(lanes, n_rows, n_columns, subtract)

    @numba.njit
    def run(work, a, b, ld, k, c, ldc, rows, columns):
        kernel(work, a, b, ld, k, c, ldc, rows, columns)

    rng = np.random.default_rng(lanes * n_rows * n_columns + subtract)
    for rows, columns, k in ((n_rows, n_columns, 5), (n_rows - 1, n_columns, 1), (1, 1, 3),
                             (n_rows - 3, n_columns - 1, 0)):
        ld, ldc = n_rows + 7, n_rows + 3
        a, b, c = 2, 2 + n_columns + 1, 2 + ld * k + n_rows + n_columns   # A, B interleaved like a front's columns
        work = rng.standard_normal(c + ldc * n_columns + n_rows + 8)
        before = work.copy()
        left = np.array([work[a + p * ld:a + p * ld + rows] for p in range(k)]).reshape(k, rows).T
        right = np.array([work[b + p * ld:b + p * ld + columns] for p in range(k)]).reshape(k, columns).T
        target = np.array([work[c + j * ldc:c + j * ldc + rows] for j in range(columns)]).T
        expected = (target if subtract else 0.0) - left @ right.T
        run(work, np.uint64(a), np.uint64(b), ld, k, np.uint64(c), ldc, rows, columns)
        written = np.zeros(len(work), bool)
        for j in range(columns):
            np.testing.assert_allclose(work[c + j * ldc:c + j * ldc + rows], expected[:, j], rtol=1e-13, atol=1e-13)
            written[c + j * ldc:c + j * ldc + rows] = True
        assert np.array_equal(work[~written], before[~written])


def test_large_grids_use_both_update_block_heights():
    """(97, 80) above has update matrices both below TALL_BLOCK_MIN_UPDATE and from it on."""
    cholesky = GridCholesky((97, 80))
    updates = cholesky._sizes - cholesky._own_sizes
    assert updates.min() < TALL_BLOCK_MIN_UPDATE <= updates.max()


def test_an_indefinite_matrix_is_refused():
    shape = (30, 30)
    rng = np.random.default_rng(1)
    diagonal, conductances = laplacian_system(shape, rng, grounding=0.0)
    diagonal[17, 11] -= 1.0  # a negative eigenvalue
    cholesky = GridCholesky(shape)
    with pytest.raises(NotPositiveDefiniteError, match="not positive definite"):
        cholesky.solve(diagonal, conductances, np.ones(shape))
    diagonal += 1.0 + 1e-3  # the same layout then solves a good matrix
    expected = sla.spsolve(sparse_matrix(diagonal, conductances), np.ones(shape[0] * shape[1])).reshape(shape)
    x = cholesky.solve(diagonal, conductances, np.ones(shape))
    assert np.abs(x - expected).max() <= 1e-9 * np.abs(expected).max()


def test_an_empty_grid_is_refused():
    with pytest.raises(ValueError, match="at least one row"):
        GridCholesky((0, 5))
