"""Marginalized time-varying component (paper Eq. 2-3) against dense and joint inference."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import scipy.linalg as sl
from scipy.stats import multivariate_normal

from moonshine.grids import LatLonGrid, great_circle_rad
from moonshine.inference import (
    covariance_factor,
    exponential_covariance,
    gaussian_posterior,
    gaussian_precision,
    marginal_normal_equations,
)
from moonshine.inference.gaussian import EvidenceSpectrum, prior_precision, strength_scale


def binned_problem(n_bins=4, rows=5, n_lon=4, n_lat=3, n_bands=2, seed=0):
    rng = np.random.default_rng(seed)
    grid = LatLonGrid(n_lon, n_lat)
    n_obs = n_bins * rows
    A = rng.random((n_obs, grid.n_pix))
    bins = np.repeat(np.arange(n_bins), rows)
    Sigma_t = exponential_covariance(grid, 0.2, 60.0)
    eta = 0.05
    x = rng.random((n_bands, grid.n_pix))
    t = rng.multivariate_normal(np.zeros(grid.n_pix), Sigma_t, size=(n_bins, n_bands))
    y = np.einsum("ij,ibj->bi", A, (x[None] + t)[bins]) + eta * rng.normal(size=(n_bands, n_obs))
    return grid, A, y, bins, Sigma_t, eta


def test_exponential_covariance_values():
    grid = LatLonGrid(8, 4)
    S = exponential_covariance(grid, 0.3, 10.0)
    d = great_circle_rad(grid.normals, grid.normals)
    assert np.isclose(S[5, 5], 0.09)
    assert np.isclose(S[0, 1], 0.09 * np.exp(-np.degrees(d[0, 1]) / 10.0))
    assert np.linalg.eigvalsh(S).min() > 0  # positive definite on the sphere


def test_normal_equations_equal_dense_block_covariance():
    grid, A, y, bins, Sigma_t, eta = binned_problem()
    ne = marginal_normal_equations(A, y, bins, eta, sigma_t=Sigma_t)
    blocks = [A[bins == i] @ Sigma_t @ A[bins == i].T for i in range(4)]
    C = sl.block_diag(*blocks) + eta**2 * np.eye(len(bins))
    Ci = np.linalg.inv(C)
    np.testing.assert_allclose(ne.AtA, A.T @ Ci @ A, rtol=1e-9)
    np.testing.assert_allclose(ne.Aty, A.T @ Ci @ y.T, rtol=1e-9)
    np.testing.assert_allclose(ne.yty, np.einsum("bi,ij,bj->b", y, Ci, y), rtol=1e-9)
    assert np.isclose(ne.logdet_C0, np.linalg.slogdet(C)[1])
    np.testing.assert_array_equal(ne.sigma, 1.0)


def test_marginal_posterior_equals_joint_inference_over_x_and_every_t():
    # Joint Gaussian over (x, t_1..t_D): prior precision blockdiag(lam Q', Sigma_t^-1 ...),
    # likelihood y_i = A_i (x + t_i) + noise.  Its x-block (the Schur complement) must be
    # the marginal posterior of Eq. 3.
    grid, A, y, bins, Sigma_t, eta = binned_problem()
    n, n_bins = grid.n_pix, 4
    Q = gaussian_precision(*grid.differences())
    ne = marginal_normal_equations(A, y, bins, eta, sigma_t=Sigma_t)
    strength = 0.1
    post = gaussian_posterior(ne, Q, strength)
    lam = strength * strength_scale(ne, Q)  # sigma = 1: lam = alpha
    Qp, _ = prior_precision(Q)
    # Design matrix of the joint model: row block i is [A_i, 0 .. A_i .. 0].
    J = np.zeros((len(bins), n * (1 + n_bins)))
    J[:, :n] = A
    for i in range(n_bins):
        J[bins == i, n * (1 + i) : n * (2 + i)] = A[bins == i]
    prior = sl.block_diag(lam * Qp, *[np.linalg.inv(Sigma_t)] * n_bins)
    cov = np.linalg.inv(prior + J.T @ J / eta**2)
    for b in range(2):
        mean = cov @ J.T @ y[b] / eta**2
        np.testing.assert_allclose(post.mean[b], mean[:n], rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(post.std[b], np.sqrt(np.diag(cov)[:n]), rtol=1e-7)


def test_marginal_evidence_equals_dense_likelihood():
    grid, A, y, bins, Sigma_t, eta = binned_problem(n_bands=1)
    ne = marginal_normal_equations(A, y, bins, eta, sigma_t=Sigma_t)
    Qp, _ = prior_precision(gaussian_precision(*grid.differences()), 0.01)
    lam = 3.0
    got = EvidenceSpectrum.from_normal_equations(ne, Qp).log_evidence(lam)[0, 0]
    blocks = [A[bins == i] @ Sigma_t @ A[bins == i].T for i in range(4)]
    C = sl.block_diag(*blocks) + eta**2 * np.eye(len(bins))
    cov_y = A @ np.linalg.inv(lam * Qp) @ A.T + C
    assert np.isclose(got, multivariate_normal(np.zeros(len(bins)), cov_y).logpdf(y[0]))


def test_full_rank_factor_equals_dense_and_truncation_approximates():
    grid, A, y, bins, Sigma_t, eta = binned_problem(n_lon=8, n_lat=4)
    dense = marginal_normal_equations(A, y, bins, eta, sigma_t=Sigma_t)
    full = marginal_normal_equations(A, y, bins, eta, factor=covariance_factor(Sigma_t))
    np.testing.assert_allclose(full.AtA, dense.AtA, rtol=1e-8)
    F = covariance_factor(Sigma_t, energy=0.9)
    k = F.shape[1]
    lam = np.linalg.eigvalsh(Sigma_t)[::-1]
    assert lam[:k].sum() >= 0.9 * lam.sum() > lam[: k - 1].sum()  # fewest modes for 90%
    # Eckart-Young: the Frobenius error of the best rank-k approximation.
    err = np.linalg.norm(F @ F.T - Sigma_t)
    assert np.isclose(err, np.sqrt(np.sum(lam[k:] ** 2)), rtol=1e-8)
    assert covariance_factor(Sigma_t, rank=5).shape == (grid.n_pix, 5)


def test_thread_executor_and_row_order_do_not_change_the_result():
    grid, A, y, bins, Sigma_t, eta = binned_problem(n_bins=9, rows=4)
    serial = marginal_normal_equations(A, y, bins, eta, sigma_t=Sigma_t, group=2)
    with ThreadPoolExecutor(2) as pool:
        threaded = marginal_normal_equations(A, y, bins, eta, sigma_t=Sigma_t, executor=pool)
    np.testing.assert_allclose(threaded.AtA, serial.AtA, rtol=1e-12)
    reader = marginal_normal_equations(lambda rows: A[rows], y, bins, eta, sigma_t=Sigma_t,
                                       n_pix=grid.n_pix)
    np.testing.assert_allclose(reader.AtA, serial.AtA, rtol=1e-12)
    perm = np.random.default_rng(1).permutation(len(bins))  # bins no longer contiguous
    shuffled = marginal_normal_equations(A[perm], y[:, perm], bins[perm], eta, sigma_t=Sigma_t)
    np.testing.assert_allclose(shuffled.AtA, serial.AtA, rtol=1e-10)
    np.testing.assert_allclose(shuffled.Aty, serial.Aty, rtol=1e-10)


def test_requires_exactly_one_covariance():
    grid, A, y, bins, Sigma_t, eta = binned_problem()
    with pytest.raises(ValueError):
        marginal_normal_equations(A, y, bins, eta)


def test_persistent_normal_equations_equal_the_dense_correlated_covariance():
    """Deviations correlated rho**|days| across nights (AR(1)): the Kalman whitening gives
    exactly A^T C^-1 A etc. for the full C, which here is formed and inverted directly.
    Two bins share day 1 (one deviation), days have gaps, and two sites' rows interleave."""
    from moonshine.inference.marginal import persistent_normal_equations

    rng = np.random.default_rng(3)
    n_pix, k, eta, rho = 6, 3, 0.3, 0.6
    bin_day = np.array([0, 1, 1, 4, 5, 9])
    bins = np.repeat(np.arange(6), [3, 2, 4, 5, 3, 4])
    bins[[3, 6]] = bins[[6, 3]]  # rows of bins 1 and 2 interleaved
    A = rng.standard_normal((len(bins), n_pix))
    y = rng.standard_normal((2, len(bins)))
    F = 0.5 * rng.standard_normal((n_pix, k))
    ne = persistent_normal_equations(A, y, bins, bin_day, eta, F, rho)
    d = bin_day[bins]
    C = rho ** np.abs(d[:, None] - d[None, :]) * (A @ F @ F.T @ A.T) + eta**2 * np.eye(len(d))
    Ci = np.linalg.inv(C)
    np.testing.assert_allclose(ne.AtA, A.T @ Ci @ A, atol=1e-10)
    np.testing.assert_allclose(ne.Aty, A.T @ Ci @ y.T, atol=1e-10)
    np.testing.assert_allclose(ne.yty, np.einsum("bi,ij,bj->b", y, Ci, y), atol=1e-10)
    assert ne.logdet_C0 == pytest.approx(np.linalg.slogdet(C)[1], abs=1e-10)


def test_persistence_zero_is_the_blockwise_marginal():
    from moonshine.inference.marginal import persistent_normal_equations

    _, A, y, bins, Sigma_t, eta = binned_problem()
    F = covariance_factor(Sigma_t)
    ne0 = persistent_normal_equations(A, y, bins, np.arange(bins.max() + 1) * 2, eta, F, 0.0)
    ne = marginal_normal_equations(A, y, bins, eta, factor=F)
    np.testing.assert_allclose(ne0.AtA, ne.AtA, atol=1e-10)
    np.testing.assert_allclose(ne0.Aty, ne.Aty, atol=1e-10)
    assert ne0.logdet_C0 == pytest.approx(ne.logdet_C0)
