"""Streamed normal equations and the matrix-free solvers (moonshine.inference.operators).

Every matrix-free result is compared with the dense normal-equation path of
moonshine.inference.gaussian / sparse / marginal (Cholesky), an independent code path,
or with closed forms (dense inverses, exact graph distances).
"""

import h5py
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spl
from scipy.sparse.csgraph import shortest_path

from moonshine.grids import LatLonGrid, unit_vectors
from moonshine.inference import (
    accumulate,
    choose_strength,
    covariance_factor,
    exponential_covariance,
    gaussian_posterior,
    gaussian_precision,
    marginal_normal_equations,
    row_chunks,
    sparse_map,
)
from moonshine.inference import operators as op


def lambert_problem(n_lon=24, n_lat=12, n_rows=480, psnr_db=60.0, seed=0):
    """Smooth nonnegative rows like earthshine's: a Lambertian sphere lit and viewed from
    directions that turn slowly, ``A[t, j] = max(n_j.s_t, 0) max(n_j.v_t, 0) dOmega_j``."""
    grid = LatLonGrid(n_lon, n_lat)
    t = np.linspace(0.0, 14.0 * np.pi, n_rows)
    s = unit_vectors(0.4 * np.sin(t / 7.0), t)
    v = unit_vectors(0.3 * np.cos(t / 5.0), 1.13 * t + 1.0)
    N = grid.normals
    A = np.clip(s @ N.T, 0, None) * np.clip(v @ N.T, 0, None) * grid.solid_angle
    x = 0.3 + 0.1 * np.sin(2 * grid.lon_rad) * np.cos(grid.lat_rad) + 0.05 * np.sign(
        np.sin(5 * grid.lat_rad))
    y0 = A @ x
    sigma = y0.max() / 10 ** (psnr_db / 20)
    y = y0 + sigma * np.random.default_rng(seed).standard_normal(n_rows)
    return grid, A, y, sigma


@pytest.fixture(scope="module")
def problem():
    grid, A, y, sigma = lambert_problem()
    D, w = grid.differences()
    Q = gaussian_precision(D, w)
    ne = accumulate(row_chunks(A), y, sigma)
    sne = op.streamed_normal_equations(None, A, y, sigma, rows_per_task=100)
    return grid, A, y, sigma, D, w, Q, ne, sne


def test_solver_path_rule():
    # 8 n^2 bytes against 4 GB: the largest n on the normal path is floor(sqrt(5e8)) = 22,360.
    assert op.solver_path(22_360) == "normal"
    assert op.solver_path(22_361) == "matrix-free"
    assert op.solver_path(64_800) == "matrix-free"
    assert op.solver_path(2_250, budget=8 * 2_250**2 - 1) == "matrix-free"


def test_row_groups_cover_rows_and_keep_bins_whole():
    bins = np.repeat(np.arange(7), [3, 5, 1, 8, 2, 2, 9])
    groups = op.row_groups(len(bins), 10, bins, rows_per_task=6)
    starts = [g[0] for g in groups]
    assert starts[0] == 0 and groups[-1][1] == len(bins)
    assert all(a[1] == b[0] for a, b in zip(groups[:-1], groups[1:], strict=True))
    for lo, hi, bounds in groups:
        assert lo == 0 or bins[lo] != bins[lo - 1]  # a task starts on a bin edge
        assert bounds[0] == 0 and bounds[-1] == hi - lo
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):  # one whole bin per segment
            assert len(set(bins[lo + a:lo + b])) == 1
            assert lo + b == len(bins) or bins[lo + b] != bins[lo + b - 1]
    with pytest.raises(ValueError, match="non-decreasing"):
        op.row_groups(3, 10, np.array([1, 0, 2]))


def test_streamed_normal_equations_match_accumulate(problem, tmp_path):
    grid, A, y, sigma, D, w, Q, ne, sne = problem
    X = np.random.default_rng(1).standard_normal((grid.n_pix, 3))
    scale = np.abs(ne.AtA @ X).max()
    assert np.abs(sne.AtA @ X - ne.AtA @ X).max() < 1e-12 * scale
    np.testing.assert_allclose(sne.Aty, ne.Aty, rtol=1e-12)
    np.testing.assert_allclose(sne.yty, ne.yty, rtol=1e-12)
    np.testing.assert_allclose(sne.AtA.diagonal(), np.diag(ne.AtA), rtol=1e-12)
    np.testing.assert_allclose(sne.coverage, A.sum(axis=0), rtol=1e-12)
    assert sne.n_obs == ne.n_obs
    x = X[:, 0]
    assert sne.chi2(x, 0) == pytest.approx(ne.chi2(x, 0), rel=1e-10)
    # The same from a chunked HDF5 dataset (the transfer stage's layout).
    path = tmp_path / "a.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("A", data=A, chunks=(64, grid.n_pix))
    with h5py.File(path, "r") as f:
        h5 = op.streamed_normal_equations(None, f["A"], y, sigma, rows_per_task=100)
        assert np.abs(h5.AtA @ X - ne.AtA @ X).max() < 1e-12 * scale
        dense = op.normal_equations(None, f["A"], y, sigma, rows_per_task=70)
    np.testing.assert_allclose(dense.AtA, ne.AtA, rtol=1e-12, atol=1e-14 * ne.AtA.max())
    np.testing.assert_allclose(op.forward(None, A, X, rows_per_task=70), A @ X, rtol=1e-12)


def test_marginal_streamed_matches_dense_marginal(problem):
    grid, A, y, sigma, *_ = problem
    bins = np.repeat(np.arange(24), 20)
    F = covariance_factor(exponential_covariance(grid, 0.05, 20.0), rank=40)
    ref = marginal_normal_equations(A, y, bins, sigma, factor=F)
    sne = op.streamed_normal_equations(None, A, y, bins=bins, eta=sigma, factor=F,
                                       rows_per_task=90)
    X = np.random.default_rng(2).standard_normal((grid.n_pix, 2))
    # Whitening by the bins' Cholesky factors rounds differently in the two codes
    # (C_i is ill-conditioned): agreement to 1e-10 of the largest entry.
    rel = lambda a, b: np.abs(a - b).max() / np.abs(b).max()
    assert rel(sne.AtA @ X, ref.AtA @ X) < 1e-10
    assert rel(sne.Aty, ref.Aty) < 1e-10
    assert rel(sne.AtA.diagonal(), np.diag(ref.AtA)) < 1e-10
    np.testing.assert_allclose(sne.yty, ref.yty, rtol=1e-10)
    assert sne.logdet_C0 == pytest.approx(ref.logdet_C0, rel=1e-12)


def test_block_pcg_matches_direct_solve():
    rng = np.random.default_rng(3)
    G = rng.standard_normal((60, 60))
    M = G @ G.T + 0.1 * np.eye(60)
    B = rng.standard_normal((60, 4))
    B[:, 2] = 0.0  # a zero right-hand side stays zero
    X, info = op.block_pcg(lambda P: M @ P, B, rtol=1e-12, maxiter=500)
    np.testing.assert_allclose(X, np.linalg.solve(M, B), rtol=1e-8, atol=1e-10)
    assert info.converged and info.iterations[2] == 0
    # One column against scipy's CG, same tolerance, same iteration count.
    count = [0]
    x_sp, _ = spl.cg(M, B[:, 0], rtol=1e-8, callback=lambda _: count.__setitem__(0, count[0] + 1))
    x1, info1 = op.block_pcg(lambda P: M @ P, B[:, 0], rtol=1e-8, maxiter=500)
    assert info1.iterations[0] == count[0]
    np.testing.assert_allclose(x1, x_sp, rtol=1e-6)


def test_sparse_inverse_diagonal_is_exact():
    grid = LatLonGrid(20, 10)
    D, w = grid.differences()
    S = (gaussian_precision(D, w) + 1e-3 * sp.eye(grid.n_pix)).tocsc()
    lu = spl.splu(S, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                  options={"SymmetricMode": True})
    np.testing.assert_allclose(op.sparse_inverse_diagonal(lu), np.diag(np.linalg.inv(S.toarray())),
                               rtol=1e-10)


def test_probing_colors_keep_same_colour_pixels_apart():
    grid = LatLonGrid(24, 12)
    Q = gaussian_precision(*grid.differences())
    for d in (2, 5):
        colors = op.probing_colors(Q, d)
        dist = shortest_path(sp.csr_matrix(Q != 0), unweighted=True)
        same = colors[:, None] == colors[None, :]
        np.fill_diagonal(same, False)
        assert dist[same].min() >= d
        assert colors.max() + 1 <= 2 * d * d  # a handful of colours, not n_pix


def test_cg_mean_reproduces_cholesky(problem):
    """Fixed strength: CG (relative residual 1e-10) against the Cholesky mean."""
    grid, A, y, sigma, D, w, Q, ne, sne = problem
    exact = gaussian_posterior(ne, Q, 0.01)
    cg = op.gaussian_posterior_cg(sne, Q, 0.01, rank=60)
    assert cg.alpha == pytest.approx(exact.alpha, rel=1e-12)
    err = np.linalg.norm(cg.mean - exact.mean) / np.linalg.norm(exact.mean)
    assert err < 1e-6
    assert np.max(np.abs(cg.mean - exact.mean) / exact.std) < 1e-4
    assert max(cg.cg_iterations[-1]) < 60  # the preconditioner works (unpreconditioned: >200)


def test_cg_std_is_an_upper_bound_close_to_exact(problem):
    """The Nystrom + prior posterior std against the exact Cholesky std (288 pixels)."""
    grid, A, y, sigma, D, w, Q, ne, sne = problem
    exact = gaussian_posterior(ne, Q, 0.01).std[0]
    rel = {}
    for rank in (80, 120, grid.n_pix):
        cg = op.gaussian_posterior_cg(sne, Q, 0.01, rank=rank)
        approx = cg.std[0]
        assert np.all(approx >= exact * (1 - 1e-8))  # P <= M: an upper bound
        assert np.all(exact >= approx / np.sqrt(cg.kappa) * (1 - 1e-8))  # the certificate
        rel[rank] = approx / exact - 1
    # Measured: rank 80: median 2.8%, max 5.8% (kappa 1.90); rank 120: 1.05%, 2.4% (1.23).
    assert np.median(rel[80]) < 0.04 and rel[80].max() < 0.08
    assert np.median(rel[120]) < 0.015 and rel[120].max() < 0.035
    assert np.abs(rel[grid.n_pix]).max() < 1e-6  # full rank: exact


def test_auto_strength_matches_evidence_maximum(problem):
    grid, A, y, sigma, D, w, Q, ne, sne = problem
    best, _, _ = choose_strength(ne, Q)  # exact evidence maximum (eigendecomposition)
    cg = op.gaussian_posterior_cg(sne, Q, "auto", rank=80)
    assert cg.strength == pytest.approx(best, rel=0.02)  # measured: -0.45%
    exact = gaussian_posterior(ne, Q, cg.strength)
    assert np.linalg.norm(cg.mean - exact.mean) < 1e-5 * np.linalg.norm(exact.mean)
    assert np.isnan(cg.kappa)  # a warm-started final CG has no trustworthy Ritz value


def test_sparse_cg_reproduces_cholesky_irls(problem):
    grid, A, y, sigma, D, w, Q, ne, sne = problem
    g = gaussian_posterior(ne, Q, 0.01, std=False)
    ref = sparse_map(ne, D, w, 0.005, gaussian=g, tol=1e-9, max_iter=40)
    cg = op.sparse_map_cg(sne, D, w, 0.005, gaussian=g, tol=1e-9, max_iter=40, rank=80,
                          rtol=1e-11)
    assert np.linalg.norm(cg.x - ref.x) / np.linalg.norm(ref.x) < 1e-6  # measured 4e-9
    J = cg.objective[0]
    assert np.all(np.diff(J) <= 1e-12 * abs(J[0]))  # MM with CG steps never increases J
    assert abs(int(cg.iterations[0]) - int(ref.iterations[0])) <= 2


def test_marginalized_cg_solve_matches_cholesky(problem):
    grid, A, y, sigma, D, w, Q, *_ = problem
    bins = np.repeat(np.arange(24), 20)
    F = covariance_factor(exponential_covariance(grid, 0.05, 20.0), rank=40)
    ref = gaussian_posterior(marginal_normal_equations(A, y, bins, sigma, factor=F), Q, 0.01)
    sne = op.streamed_normal_equations(None, A, y, bins=bins, eta=sigma, factor=F)
    cg = op.gaussian_posterior_cg(sne, Q, 0.01, rank=80)
    assert np.linalg.norm(cg.mean - ref.mean) / np.linalg.norm(ref.mean) < 1e-6


@pytest.mark.slow
def test_cg_reproduces_cholesky_at_earth_year_size():
    """2,250 pixels x 19,000 rows (the earth-year problem's size), evidence strength."""
    grid, A, y, sigma = lambert_problem(75, 30, 19_000)
    D, w = grid.differences()
    Q = gaussian_precision(D, w)
    exact = gaussian_posterior(accumulate(row_chunks(A), y, sigma), Q, "auto")
    sne = op.streamed_normal_equations(None, A, y, sigma)
    cg = op.gaussian_posterior_cg(sne, Q, exact.strength)
    assert np.linalg.norm(cg.mean - exact.mean) / np.linalg.norm(exact.mean) < 1e-6
    assert np.max(np.abs(cg.mean - exact.mean) / exact.std) < 1e-3
    rel = cg.std / exact.std - 1
    assert rel.min() > -1e-8 and np.median(rel) < 0.02 and rel.max() < 0.05


def test_cg_strengths_stay_where_its_preconditioner_is_stable():
    """Below CG_MIN_STRENGTH the Woodbury preconditioner loses its definiteness to
    rounding: a fixed strength there is refused naming the field, and the evidence search
    at 120 dB (whose optimum lies lower) stops at that bound with the edge warning; the
    mean is then the dense solve's at that strength."""
    grid, A, y0, sigma = lambert_problem(psnr_db=120.0)
    Q = gaussian_precision(*grid.differences())
    sne = op.streamed_normal_equations(None, A, y0, sigma, rows_per_task=100)
    with pytest.raises(ValueError, match=r"reconstruction.strength: 1e-09 is below 1e-06"):
        op.gaussian_posterior_cg(sne, Q, 1e-9)
    with pytest.warns(UserWarning, match=r"edge of the strength grid \(1e-06\)"):
        cg = op.gaussian_posterior_cg(sne, Q, "auto")
    assert cg.strength == pytest.approx(op.CG_MIN_STRENGTH)
    dense = gaussian_posterior(accumulate(row_chunks(A), y0, sigma), Q, op.CG_MIN_STRENGTH,
                               std=False)
    assert np.allclose(cg.mean, dense.mean, rtol=1e-6, atol=0)
