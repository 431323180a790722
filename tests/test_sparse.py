"""Sparse-prior MAP by MM-IRLS: monotone objective, stationarity, limiting cases, edges."""

import warnings

import numpy as np
import pytest
import scipy.sparse as sp

from moonshine.grids import LatLonGrid
from moonshine.inference import (
    accumulate,
    gaussian_posterior,
    gaussian_precision,
    row_chunks,
    sparse_map,
)
from moonshine.inference.gaussian import ridge_of
from moonshine.inference.sparse import MAX_BRACKET, MAX_ROOT_STEPS, search_steps
from moonshine.metrics import psnr_db


def chain(n):
    D = sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n)).tocsr()
    return D, np.ones(n - 1)


def blur_problem(n=120, noise=0.01, seed=0):
    """Piecewise-constant 1-D signal seen through a Gaussian blur (std 3 samples)."""
    x = np.zeros(n)
    x[20:45], x[45:70], x[70:100] = 0.6, 0.3, 0.9
    k = np.arange(n)
    A = np.exp(-0.5 * ((k[:, None] - k[None, :]) / 3.0) ** 2)
    A /= A.sum(axis=1, keepdims=True)
    y = A @ x + noise * np.random.default_rng(seed).normal(size=n)
    return x, A, y, noise


def grid_problem(psnr=50.0, n_obs=400, seed=2):
    rng = np.random.default_rng(seed)
    grid = LatLonGrid(12, 6)
    A = rng.random((n_obs, grid.n_pix)) ** 3
    x = np.where(grid.normals @ np.array([0.6, 0.0, 0.8]) > 0.5, 0.8, 0.2)
    y0 = A @ x
    sigma = y0.max() / 10 ** (psnr / 20)
    return grid, A, x, y0 + sigma * rng.normal(size=n_obs), sigma


@pytest.mark.parametrize("p", [0.5, 0.8, 1.0])
def test_objective_never_increases(p):
    grid, A, _, y, sigma = grid_problem()
    D, w = grid.differences()
    res = sparse_map(accumulate(row_chunks(A), y, sigma), D, w, 1e-3, p=p, tol=-1, max_iter=30)
    J = res.objective[0]
    assert len(J) == 31
    assert np.all(np.diff(J) <= 1e-15 * J[0])
    assert J[-1] < J[0]


def test_recorded_objective_equals_direct_evaluation():
    grid, A, _, y, sigma = grid_problem()
    D, w = grid.differences()
    res = sparse_map(accumulate(row_chunks(A), y, sigma), D, w, 1e-3, ridge=0.0, max_iter=5,
                     gaussian_strength=1e-3)
    x, beta, eps = res.x[0], res.beta[0], res.eps[0]
    direct = 0.5 * np.sum((y - A @ x) ** 2) + beta * np.sum(w * ((D @ x) ** 2 + eps**2) ** 0.4)
    assert np.isclose(res.objective[0][-1], direct, rtol=1e-10)


@pytest.mark.parametrize("hidden", [[], [*range(5), *range(50, 62)]])
def test_converged_map_is_stationary(hidden):
    # Gradient of J (from A directly): A^T (A x - y) + beta D^T (w p z (z^2 + eps^2)^(p/2 - 1)).
    # ``hidden`` samples have zero columns in A (an end and an inner block): their values
    # come from the eliminated prior (moonshine.inference.unseen), the gradient is the full one.
    x_true, A, y, noise = blur_problem()
    A[:, hidden] = 0.0
    D, w = chain(len(x_true))
    ne = accumulate(row_chunks(A), y, noise)
    warm = gaussian_posterior(ne, gaussian_precision(D, w), 0.1, std=False)
    res = sparse_map(ne, D, w, 0.3, ridge=0.0, eps=1e-2, gaussian=warm, tol=1e-15,
                     max_iter=2000)
    x, beta, p = res.x[0], res.beta[0], res.p
    z = D @ x
    grad = A.T @ (A @ x - y) + beta * (D.T @ (w * p * z * (z * z + 1e-4) ** (p / 2 - 1)))
    assert np.linalg.norm(grad) < 1e-6 * np.linalg.norm(A.T @ y)


def test_exponent_two_is_the_gaussian_posterior_mean():
    # p = 2, eps = 0: beta sum w z^2 is the Gaussian prior (alpha/2) x^T Q x with alpha = 2 beta.
    grid, A, _, y, sigma = grid_problem()
    D, w = grid.differences()
    ne = accumulate(row_chunks(A), y, sigma)
    res = sparse_map(ne, D, w, 0.02, p=2.0, eps=0.0, ridge=1e-3, tol=1e-14)
    ref = gaussian_posterior(ne, gaussian_precision(D, w), 0.04, ridge=1e-3, std=False)
    np.testing.assert_allclose(res.x, ref.mean, rtol=1e-9, atol=1e-12)


def test_sparse_prior_recovers_edges_better_than_gaussian():
    x_true, A, y, noise = blur_problem()
    D, w = chain(len(x_true))
    ne = accumulate(row_chunks(A), y, noise)
    g = gaussian_posterior(ne, gaussian_precision(D, w), "auto", std=False)
    s = sparse_map(ne, D, w, "auto", gaussian=g)
    edges = np.flatnonzero(D @ x_true)
    jump = np.abs(D @ x_true)[edges]

    def edge_fraction(x):
        """Share of each true jump carried by differences within one sample of it."""
        z = np.abs(D @ x)
        return np.array([z[e - 1 : e + 2].sum() for e in edges]) / jump

    rmse = lambda x: np.sqrt(np.mean((x - x_true) ** 2))
    assert np.all(edge_fraction(s.x[0]) > 0.9)
    assert np.all(edge_fraction(g.mean[0]) < 0.8)
    assert rmse(s.x[0]) < 0.25 * rmse(g.mean[0])


def piecewise_constant_scene():
    """"Continents" on a floor and bright polar caps, seen through Lambertian rows, 60 dB."""
    rng = np.random.default_rng(1)
    grid = LatLonGrid(24, 12)
    N = grid.normals
    x = np.full(grid.n_pix, 0.1)
    for c in rng.normal(size=(5, 3)):
        x[N @ (c / np.linalg.norm(c)) > 0.8] = 0.5
    x[np.abs(grid.lat_rad) > np.radians(70)] = 0.8
    s_dir, v_dir = rng.normal(size=(2, 1500, 3))
    A = np.clip(s_dir @ N.T, 0, None) * np.clip(v_dir @ N.T, 0, None) * grid.solid_angle
    y0 = A @ x
    sigma = y0.max() / 1e3
    ne = accumulate(row_chunks(A), y0 + sigma * rng.normal(size=y0.shape), sigma)
    D, w = grid.differences()
    g = gaussian_posterior(ne, gaussian_precision(D, w), "auto", std=False)
    return ne, D, w, x, sigma, g


def test_auto_sparse_beats_gaussian_on_piecewise_constant_map():
    ne, D, w, x, sigma, g = piecewise_constant_scene()
    s = sparse_map(ne, D, w, "auto", gaussian=g)
    # Morozov: the auto strength leaves chi2 / sigma^2 = n_obs (to the root tolerance).
    assert abs(ne.chi2(s.x)[0] / sigma**2 / ne.n_obs - 1) < 0.02
    assert psnr_db(s.x, x) > psnr_db(g.mean, x) + 1.0


def test_progress_counts_the_discrepancy_search():
    """The bar's total is known before the search: each band reports exactly
    search_steps() + max_iter steps, however many trials its root search takes."""
    ne, D, w, x, sigma, g = piecewise_constant_scene()
    steps = []
    s = sparse_map(ne, D, w, "auto", gaussian=g, max_iter=50, progress=steps.append)
    assert len(s.search[0]) < 1 + MAX_BRACKET + MAX_ROOT_STEPS  # the search did stop early
    assert sum(steps) == search_steps() + 50
    steps.clear()
    sparse_map(ne, D, w, 1e-3, gaussian=g, max_iter=50, progress=steps.append)
    assert sum(steps) == 50


@pytest.mark.slow
def test_auto_sparse_within_1p5db_of_best_fixed():
    ne, D, w, x, sigma, g = piecewise_constant_scene()
    auto = psnr_db(sparse_map(ne, D, w, "auto", gaussian=g).x, x)
    sweep = [psnr_db(sparse_map(ne, D, w, k, gaussian=g).x, x) for k in np.logspace(-4, -2, 9)]
    assert auto > max(sweep) - 1.5


@pytest.mark.parametrize("strength", [1e-3, "auto"])
def test_multiband_equals_per_band(strength):
    grid, A, x, y, sigma = grid_problem()
    D, w = grid.differences()
    rng = np.random.default_rng(9)
    Y = np.stack([y, A @ (1 - x) + 2 * sigma * rng.normal(size=len(y))])
    sig = np.array([sigma, 2 * sigma])
    kw = dict(gaussian_strength=1e-2, tol=-1, max_iter=40)  # same iterations for both
    joint = sparse_map(accumulate(row_chunks(A), Y, sig), D, w, strength, **kw)
    for b in range(2):
        single = sparse_map(accumulate(row_chunks(A), Y[b], sig[b]), D, w, strength, **kw)
        np.testing.assert_allclose(joint.x[b], single.x[0], rtol=1e-8, atol=1e-10)


def test_variance_matched_strength_gives_the_gaussian_variance():
    """The sparse prior exp(-beta w |z|^p / sigma^2) at the 'variance' strength has, by
    numerical integration, the Gaussian prior's variance sigma^2 / (alpha w) per
    difference; at p = 2 the strength is alpha / 2 (the same prior)."""
    from scipy.integrate import quad

    from moonshine.inference.sparse import variance_matched_strength

    alpha, sigma, w = 3.7, 0.02, 1.3
    assert variance_matched_strength(np.full(5, w), alpha, sigma, 2.0) == pytest.approx(
        alpha / 2, rel=1e-12)
    for p in (0.8, 1.0, 1.5):
        beta = variance_matched_strength(np.full(5, w), alpha, sigma, p)
        def dens(z, beta=beta, p=p):
            return np.exp(-beta * w * abs(z) ** p / sigma**2)

        norm = 2 * quad(dens, 0, np.inf)[0]
        var = 2 * quad(lambda z, d=dens: z * z * d(z), 0, np.inf)[0] / norm
        assert var == pytest.approx(sigma**2 / (alpha * w), rel=1e-6)


@pytest.mark.parametrize("rule", ["matched", "variance", "discrepancy"])
def test_zero_data_give_the_zero_map(rule):
    """All-zero data: the Gaussian warm start is 0, which no difference can be matched
    to; every rule still gives a finite strength and the exact answer, x = 0."""
    grid, A, _, _, sigma = grid_problem()
    D, w = grid.differences()
    ne = accumulate(row_chunks(A), np.zeros(A.shape[0]), sigma)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = sparse_map(ne, D, w, "auto", auto_rule=rule)
    said = [str(c.message) for c in caught]
    assert any("edge of the strength grid" in m for m in said)  # no data favour any
    assert not any("rose" in m for m in said)
    assert np.isfinite(res.strength).all() and np.all(res.x == 0) and res.converged[0]


def test_a_nearly_flat_warm_start_keeps_eps_at_its_level():
    """A warm start flat to 1e-4 of its level (a strong prior) gets eps = 1e-3 of a
    thousandth of its level, not of its range (weights eps^(p-2) would swamp A^T A)."""
    grid, A, _, y, sigma = grid_problem()
    D, w = grid.differences()
    ne = accumulate(row_chunks(A), y, sigma)
    g = gaussian_posterior(ne, gaussian_precision(D, w), 1e6, std=False)
    assert np.ptp(g.mean) < 1e-4 * g.mean.max()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no rising step either
        res = sparse_map(ne, D, w, 1e6, gaussian=g)
    assert res.converged[0]
    assert res.eps[0] == pytest.approx(1e-6 * np.abs(g.mean).max())
    assert np.all(np.diff(res.objective[0]) <= 1e-12 * res.objective[0][0])
    # The best constant map under ||y - A x||^2 / 2 + beta r ||x||^2 (the ridge), which so
    # strong a prior all but reaches: c = s.y / (s.s + 2 beta r n), s = A 1.
    s, r = A.sum(axis=1), ridge_of(gaussian_precision(D, w))
    best = (s @ y) / (s @ s + 2.0 * res.beta[0] * r * grid.n_pix)
    assert np.max(np.abs(res.x - best)) < 1e-4 * best


def test_a_step_that_raises_the_objective_ends_the_run(monkeypatch):
    """A majorizer cannot raise the objective; if rounding does, the run stops at the
    map before, reports it as not converged, and says so."""
    from moonshine.inference import sparse as S

    grid, A, _, y, sigma = grid_problem()
    D, w = grid.differences()
    ne = accumulate(row_chunks(A), y, sigma)
    step = S._BandIRLS.step
    calls = []

    def spoiled(self, x, beta):
        calls.append(1)
        out = step(self, x, beta)
        return out + 0.5 if len(calls) == 3 else out

    monkeypatch.setattr(S._BandIRLS, "step", spoiled)
    with pytest.warns(UserWarning, match="band 0: the sparse objective rose at IRLS step 3"):
        res = sparse_map(ne, D, w, 1e-3, tol=-1, max_iter=10)
    assert res.iterations[0] == 2 and not res.converged[0] and len(res.objective[0]) == 3
    ref = sparse_map(ne, D, w, 1e-3, tol=-1, max_iter=2)
    monkeypatch.setattr(S._BandIRLS, "step", step)
    assert np.array_equal(res.x, ref.x)
