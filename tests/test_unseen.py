"""Elimination of unseen pixels against the dense block formulas of the full system."""

import numpy as np
import pytest
import scipy.sparse as sp

from moonshine.grids import LatLonGrid
from moonshine.inference import gaussian_precision
from moonshine.inference.unseen import Elimination, unseen_pixels


def problem(hidden, seed=3):
    """``(AtA, Aty, P)`` on an 8 x 5 grid whose ``hidden`` pixels have zero columns of A."""
    rng = np.random.default_rng(seed)
    grid = LatLonGrid(8, 5)
    A = rng.random((25, grid.n_pix))
    A[:, hidden] = 0.0
    P = (gaussian_precision(*grid.differences()) * 0.7 + 1e-3 * sp.identity(grid.n_pix)).tocsr()
    return A.T @ A, A.T @ rng.random((25, 2)), P


HIDDEN = [*range(8), 9, 10, 17, 30]  # a polar row, a block beside it, isolated pixels


def test_unseen_pixels_are_the_zero_columns():
    AtA, _, _ = problem(HIDDEN)
    assert unseen_pixels(AtA).tolist() == HIDDEN


def test_schur_complement_and_solution_equal_the_full_system():
    AtA, Aty, P = problem(HIDDEN)
    el = Elimination(P, unseen_pixels(AtA))
    s, u = el.s, el.u
    Pd = P.toarray()
    S = Pd[np.ix_(s, s)] - Pd[np.ix_(s, u)] @ np.linalg.solve(Pd[np.ix_(u, u)], Pd[np.ix_(u, s)])
    np.testing.assert_allclose(el.S, S, rtol=1e-12, atol=1e-12)
    x_s = np.linalg.solve(el.seen(AtA) + el.S, Aty[s])
    full = np.linalg.solve(AtA + Pd, Aty)
    np.testing.assert_allclose(el.expand(x_s.T), full.T, rtol=1e-10, atol=1e-13)
    # Only seen pixels with an unseen neighbour couple to the unseen block.
    assert 0 < len(el.b) < len(s)


@pytest.mark.parametrize("scale", [1.0, 40.0])
def test_unseen_variance_is_the_diagonal_of_the_full_inverse(scale):
    AtA, _, P = problem(HIDDEN)
    el = Elimination(P, unseen_pixels(AtA))
    cov_s = np.linalg.inv(el.seen(AtA) + scale * el.S)
    got = el.unseen_variance(cov_s[np.ix_(el.b, el.b)], scale)
    ref = np.diag(np.linalg.inv(AtA + scale * P.toarray()))[el.u]
    np.testing.assert_allclose(got, ref, rtol=1e-10)


def test_every_pixel_seen_is_the_identity():
    AtA, Aty, P = problem([])
    el = Elimination(P, unseen_pixels(AtA))
    assert len(el.u) == 0 and el.seen(AtA) is AtA
    np.testing.assert_array_equal(el.S, P.toarray())
    np.testing.assert_array_equal(el.expand(Aty.T), Aty.T)
