"""Derivative priors: closed-form quadratic forms and the MM majorizer inequality."""

import numpy as np
import scipy.sparse as sp

from moonshine.grids import LatLonGrid
from moonshine.inference.priors import (
    gaussian_precision,
    irls_weights,
    sparse_penalty,
)


def chain_differences(n):
    """1-D first differences ``x[k+1] - x[k]`` (n-1, n), unit weights."""
    D = sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n)).tocsr()
    return D, np.ones(n - 1)


def test_chain_precision_is_the_path_laplacian():
    # The path graph Laplacian: degree on the diagonal (1 at the ends, 2 inside), -1 off it.
    D, w = chain_differences(5)
    expected = np.array(
        [
            [1, -1, 0, 0, 0],
            [-1, 2, -1, 0, 0],
            [0, -1, 2, -1, 0],
            [0, 0, -1, 2, -1],
            [0, 0, 0, -1, 1],
        ],
        float,
    )
    np.testing.assert_array_equal(gaussian_precision(D, w).toarray(), expected)


def test_quadratic_form_is_weighted_sum_of_squared_neighbour_differences():
    grid = LatLonGrid(6, 4)
    D, w = grid.differences()
    Q = gaussian_precision(D, w)
    x = np.random.default_rng(0).normal(size=grid.n_pix)
    # Independent path: loop over neighbour pairs and the grid's own weights.
    i, j = grid.neighbour_pairs()
    direct = sum(we * (x[b] - x[a]) ** 2 for a, b, we in zip(i, j, w, strict=True))
    assert np.isclose(x @ (Q @ x), direct, rtol=1e-12)
    # The constant map is in the null space (a Laplacian's rows sum to zero).
    np.testing.assert_allclose(Q @ np.ones(grid.n_pix), 0.0, atol=1e-12)


def test_polar_differences_weigh_more():
    """Weights inversely proportional to the pair's mean area (the paper, Sec. 3.1), by
    hand on an 8 x 6 grid: row areas (2 pi / 8)(sin top - sin bottom) for 30-degree bands;
    diag(Q) of a pixel sums its two longitude edges and its one or two latitude edges."""
    grid = LatLonGrid(8, 6)
    Q = gaussian_precision(*grid.differences()).diagonal().reshape(grid.shape)
    edges = np.radians([90.0, 60.0, 30.0, 0.0, -30.0, -60.0, -90.0])
    area = (2 * np.pi / 8) * (np.sin(edges[:-1]) - np.sin(edges[1:]))
    mean = area.mean()
    expected = [2 * mean / area[r] + sum(mean / (0.5 * (area[r] + area[q]))
                                         for q in (r - 1, r + 1) if 0 <= q < 6)
                for r in range(6)]
    for c in range(8):
        np.testing.assert_allclose(Q[:, c], expected, rtol=1e-12)


def test_sparse_penalty_closed_form():
    w = np.array([3.0, 0.5])
    z = np.array([2.0, -4.0])
    assert np.isclose(sparse_penalty(z, w, p=0.5), 3 * np.sqrt(2) + 0.5 * 2.0)
    # Smoothed: (z^2 + eps^2)^(p/2) with z = 3, eps = 4 -> 5^p.
    assert np.isclose(sparse_penalty(np.array([3.0]), np.array([1.0]), p=0.8, eps=4.0), 5**0.8)


def test_irls_weight_is_derivative_in_z_squared():
    # c(z0) = d phi / d(z^2): check by central finite differences of phi in u = z^2.
    p, eps = 0.8, 0.05
    u = np.array([0.01, 0.3, 2.0])
    h = 1e-6
    phi = lambda uu: (uu + eps**2) ** (p / 2)
    fd = (phi(u + h) - phi(u - h)) / (2 * h)
    np.testing.assert_allclose(irls_weights(np.sqrt(u), p, eps), fd, rtol=1e-7)


def test_majorizer_lies_above_penalty():
    # phi(z) <= phi(z0) + c(z0) (z^2 - z0^2) for p <= 2 (concavity in z^2), equality at z0.
    rng = np.random.default_rng(3)
    z0, z = rng.normal(size=2000), 3 * rng.normal(size=2000)
    for p in (0.5, 0.8, 1.0, 2.0):
        phi = lambda t, p=p: (t * t + 1e-4) ** (p / 2)
        bound = phi(z0) + irls_weights(z0, p, 1e-2) * (z * z - z0 * z0)
        assert np.all(phi(z) <= bound + 1e-12)


def test_weighted_precision_exact_case():
    """``D^T diag(v) D`` on a 4-node chain, by hand (the quadratic form of an IRLS step)."""
    D, _ = chain_differences(4)
    v = np.array([1.0, 2.0, 3.0])
    expected = np.array([[1, -1, 0, 0], [-1, 3, -2, 0], [0, -2, 5, -3], [0, 0, -3, 3]], float)
    np.testing.assert_array_equal(gaussian_precision(D, v).toarray(), expected)
