"""The grid Cholesky factorisation against SciPy's sparse LU solve of the same 9-point matrices, on grid
shapes from a single unknown to rectangles larger than several dissection levels, with conductances
spanning five decades like the confidence maps' graphs."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from acquisition.grid_cholesky import (DIRECTIONS, GEMM_MAX_UPDATE, GridCholesky, NotPositiveDefiniteError,
                                      _factor_columns)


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


def test_refactoring_the_same_layout_gives_each_matrix_its_own_solution():
    shape = (48, 36)
    rng = np.random.default_rng(5)
    cholesky = GridCholesky(shape)
    rhs = rng.standard_normal(shape)
    for _ in range(3):
        diagonal, conductances = laplacian_system(shape, rng)
        expected = sla.spsolve(sparse_matrix(diagonal, conductances), rhs.ravel()).reshape(shape)
        assert np.abs(cholesky.solve(diagonal, conductances, rhs) - expected).max() <= 1e-9 * np.abs(expected).max()


@pytest.mark.parametrize("own, below", [(1, 0), (1, 3), (2, 1), (3, 4), (6, 9), (7, 2), (24, 31)])
def test_front_columns_factor_like_numpy(own, below):
    """The own-columns kernel (odd and even column counts: it takes two at a time) against NumPy: the
    factor columns [L11; L21] of a random SPD front, L11 = chol(A11), L21 = A21 L11^-T."""
    rng = np.random.default_rng(own * 100 + below)
    f = own + below
    m = rng.standard_normal((f, f))
    front = m @ m.T + f * np.eye(f)
    l11 = np.linalg.cholesky(front[:own, :own])
    l21 = np.linalg.solve(l11, front[:own, own:]).T
    columns = front[:, :own].T.ravel().copy()  # column-major, f rows per column
    assert _factor_columns(columns, own, f)
    factor = columns.reshape(own, f).T
    np.testing.assert_allclose(np.tril(factor[:own]), l11, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(factor[own:], l21, rtol=1e-12, atol=1e-12)


def test_large_grids_use_both_update_kernels():
    """(97, 80) above has update matrices both up to GEMM_MAX_UPDATE (dgemm) and beyond it (dsyrk)."""
    cholesky = GridCholesky((97, 80))
    updates = cholesky._sizes - cholesky._own_sizes
    assert updates.min() <= GEMM_MAX_UPDATE < updates.max()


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


def test_blas_runs_on_one_thread_during_the_factorisation_and_is_restored_after():
    """Without OPENBLAS_NUM_THREADS=1 a threaded OpenBLAS spins on the ~1700 small calls; the solve sets
    SciPy's OpenBLAS to one thread for the factorisation and gives the previous count back."""
    from acquisition import grid_cholesky
    assert grid_cholesky._SET_BLAS_THREADS is not None     # SciPy's wheel bundles OpenBLAS here
    seen = []
    factor = grid_cholesky._factor

    def spying_factor(*args):
        seen.append(grid_cholesky._SET_BLAS_THREADS(1))      # returns the count in force, then re-sets 1
        return factor(*args)

    rng = np.random.default_rng(3)
    diagonal, conductances = laplacian_system((12, 9), rng)
    before = grid_cholesky._SET_BLAS_THREADS(3)
    try:
        grid_cholesky._factor = spying_factor
        GridCholesky((12, 9)).solve(diagonal, conductances, rng.standard_normal((12, 9)))
        assert seen == [1]
        assert grid_cholesky._SET_BLAS_THREADS(3) == 3         # restored
    finally:
        grid_cholesky._factor = factor
        grid_cholesky._SET_BLAS_THREADS(before)
