"""Observation-space solvers against the dense pixel-space formulas of the full system."""

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg as sl
import scipy.sparse as sp
from scipy.stats import multivariate_normal

from moonshine.grids import LatLonGrid
from moonshine.inference import (
    accumulate,
    gaussian_posterior,
    gaussian_precision,
    lowrank,
    row_chunks,
)
from moonshine.inference.gaussian import EvidenceSpectrum, prior_precision
from moonshine.inference.sparse import _BandIRLS, sparse_map
from moonshine.stages import _split
from moonshine.stages_planet import band_normal_equations

#: Pixels of the 10 x 6 grid no observation sees: a latitude row and two inner pixels.
HIDDEN = (*range(10), 23, 41)


def few_rows(n_obs=8, hidden=HIDDEN, n_bands=2, seed=0):
    """``(grid, A, y, sigma, ne)``: fewer observations than pixels, rows kept in ``ne``."""
    rng = np.random.default_rng(seed)
    grid = LatLonGrid(10, 6)
    A = rng.random((n_obs, grid.n_pix))
    A[:, list(hidden)] = 0.0
    x = rng.random((n_bands, grid.n_pix))
    sigma = np.array([0.05, 0.3][:n_bands])
    y = x @ A.T + sigma[:, None] * rng.normal(size=(n_bands, n_obs))
    ne = replace(accumulate(row_chunks(A), y, sigma), B=A, z=y.T)
    return grid, A, y, sigma, ne


def test_posterior_mean_is_the_dense_solution():
    grid, A, y, _, _ = few_rows()
    P = (gaussian_precision(*grid.differences()) * 3.0 + 1e-4 * sp.identity(grid.n_pix)).tocsr()
    got = lowrank.posterior_mean(A, P, y[0])
    ref = np.linalg.solve(A.T @ A + P.toarray(), A.T @ y[0])
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-13)


def test_posterior_mean_keeps_its_digits_under_a_tiny_ridge():
    """The ridge's constant mode (prior variance 1e10 times the others') is split off: the
    plain identity loses six digits to it here.  The reference is refined with residuals
    in extended precision."""
    grid, A, y, _, _ = few_rows()
    Q = gaussian_precision(*grid.differences())
    P = (1e-3 * Q + 1e-11 * Q.diagonal().mean() * sp.identity(grid.n_pix)).tocsr()
    M = A.T @ A + P.toarray()
    ref = np.linalg.solve(M, A.T @ y[0])
    Ml, rhs = M.astype(np.longdouble), (A.T @ y[0]).astype(np.longdouble)
    for _ in range(5):
        ref += np.linalg.solve(M, (rhs - Ml @ ref.astype(np.longdouble)).astype(float))
    got = lowrank.posterior_mean(A, P, y[0])
    assert np.max(np.abs(got - ref)) < 1e-11 * np.max(np.abs(ref))
    with pytest.raises(ValueError, match="constant map"):
        lowrank.posterior_mean(A, P + sp.diags(np.linspace(0, 1, grid.n_pix)), y[0])


@pytest.mark.parametrize("hidden", [(), HIDDEN])
def test_evidence_spectrum_gives_the_dense_marginal_likelihood(hidden):
    grid, A, y, sigma, ne = few_rows(hidden=hidden)
    Qp, _ = prior_precision(gaussian_precision(*grid.differences()), 0.01)
    spec = EvidenceSpectrum.from_normal_equations(ne, Qp)
    assert len(spec.s) == ne.n_obs  # the observation-space spectrum, not the dense one
    # Its eigenvalues are the non-zero ones of the dense generalized problem.
    dense = sl.eigh(A.T @ A + 0.0, Qp, eigvals_only=True)[-ne.n_obs:]
    np.testing.assert_allclose(np.sort(spec.s), dense, rtol=1e-9)
    for alpha in (1e-3, 0.1, 30.0):
        got = spec.log_evidence(alpha)[0]
        for b in range(2):
            cov_y = A @ np.linalg.inv(alpha / sigma[b] ** 2 * Qp) @ A.T
            cov_y += sigma[b] ** 2 * np.eye(ne.n_obs)
            ref = multivariate_normal(np.zeros(ne.n_obs), cov_y).logpdf(y[b])
            assert np.isclose(got[b], ref, rtol=1e-9)


@pytest.mark.parametrize("strength", ["auto", 0.05])
def test_solvers_give_the_dense_path_results(strength):
    grid, _, _, _, ne = few_rows()
    dense = replace(ne, B=None, z=None)
    D, w = grid.differences()
    Q = gaussian_precision(D, w)
    g_lr, g_dense = gaussian_posterior(ne, Q, strength), gaussian_posterior(dense, Q, strength)
    assert np.isclose(g_lr.strength, g_dense.strength, rtol=1e-6)
    np.testing.assert_allclose(g_lr.mean, g_dense.mean, rtol=1e-7, atol=1e-10)
    kw = dict(strength=strength, auto_rule="matched", tol=-1.0, max_iter=15)
    got, ref = sparse_map(ne, D, w, **kw), sparse_map(dense, D, w, **kw)
    np.testing.assert_allclose(got.x, ref.x, rtol=1e-7, atol=1e-9)
    assert _BandIRLS(ne, 0, D, w, 0.8, 1e-3, 1e-6, ref.x[0])._lowrank
    assert not _BandIRLS(dense, 0, D, w, 0.8, 1e-3, 1e-6, ref.x[0])._lowrank


def test_rows_are_kept_only_when_fewer_than_pixels():
    rng = np.random.default_rng(1)
    A = rng.random((30, 24))
    y, sigma = rng.random(30), 0.1 + rng.random(30)
    few = band_normal_equations(A, np.arange(0, 30, 2), y[::2], sigma[::2])
    np.testing.assert_allclose(few.B, A[::2] / sigma[::2, None], rtol=1e-15)
    np.testing.assert_allclose(few.z[:, 0], y[::2] / sigma[::2], rtol=1e-15)
    np.testing.assert_allclose(few.AtA, few.B.T @ few.B, rtol=1e-12)
    np.testing.assert_allclose(few.Aty, few.B.T @ few.z, rtol=1e-12)
    assert band_normal_equations(A, np.arange(30), y, sigma).B is None
    assert (few + few).B is None  # a sum of row sets keeps no rows


@pytest.mark.parametrize("n_rows", [14, 60])
def test_rows_of_their_own_sigma_give_the_dense_marginal_likelihood(n_rows):
    """A planet band whitened row by row (fewer rows than pixels, kept; or more):
    its evidence is log N(y; 0, diag(sigma^2) + A (alpha Q')^-1 A^T), the noise
    covariance's log det included."""
    rng = np.random.default_rng(3)
    grid = LatLonGrid(6, 4)
    A = rng.random((n_rows, grid.n_pix))
    sigma = 0.01 + 0.2 * rng.random(n_rows)
    y = A @ rng.random(grid.n_pix) + sigma * rng.normal(size=n_rows)
    ne = band_normal_equations(A, np.arange(n_rows), y, sigma)
    Qp, _ = prior_precision(gaussian_precision(*grid.differences()), 0.01)
    spec = EvidenceSpectrum.from_normal_equations(ne, Qp)
    for alpha in (1e-2, 3.0):
        cov_y = A @ np.linalg.inv(alpha * Qp) @ A.T + np.diag(sigma**2)
        ref = multivariate_normal(np.zeros(n_rows), cov_y).logpdf(y)
        assert np.isclose(spec.log_evidence(alpha)[0, 0], ref, rtol=1e-9)


def test_split_keeps_the_data_of_its_bands():
    _, _, _, _, ne = few_rows()
    one = _split(ne, 1, 1)
    np.testing.assert_array_equal(one.z[:, 0], ne.z[:, 1])
    np.testing.assert_allclose(one.Aty, one.B.T @ one.z, rtol=1e-12)


def test_the_ratio_rule():
    _, _, _, _, ne = few_rows()
    assert lowrank.applies(ne, 40, 0.2) and not lowrank.applies(ne, 39, 0.2)
    assert not lowrank.applies(replace(ne, B=None), 1000, 1.0)
