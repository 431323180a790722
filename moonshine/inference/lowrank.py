"""Fewer observations than pixels: the solvers' linear algebra in observation space.

With whitened rows ``B = C0^-1/2 A`` (n_obs, n_pix) and data ``z = C0^-1/2 y``,
``AtA = B^T B`` has rank at most ``n_obs``.  Two identities then replace a dense
``n_pix`` factorization by ``n_obs``-sized ones:

* the posterior mean under a sparse positive definite prior precision ``P`` (an IRLS
  step), by the push-through identity (the matrix inversion lemma, Rasmussen & Williams
  2006, Eq. A.9; the mean of their Sec. 2.2 in weight-space form)::

      (B^T B + P)^-1 B^T z = G (B G + I)^-1 z,   G = P^-1 B^T

  (one sparse factor of ``P``, ``n_obs`` sparse solves, an ``n_obs`` Cholesky);

* the evidence spectrum of :class:`.gaussian.EvidenceSpectrum`: with the seen pixels'
  prior precision ``S = L L^T`` (:mod:`.unseen`), ``AtA_ss v = s S v`` is the eigenproblem
  of ``C = F F^T``, ``F = L^-1 B_s^T`` (n_seen, n_obs).  The thin SVD ``F = W diag(sqrt s)
  U^T`` gives its ``n_obs`` non-zero eigenvalues with ``V = L^-T W`` and
  ``c = V^T Aty = W^T L^-1 Aty_s``; the other ``n_seen - n_obs`` are zero with ``c = 0``
  and add nothing to the log evidence.  The dense generalized solver returns them as
  rounding noise of order ``1e-16 s_max``, which at small strengths biases the log
  evidence (0.6 nats for 10 Mars observations at strength 1e-6); the SVD of ``F`` (not an
  eigensolver on ``F F^T``, which squares its condition) keeps small ``s`` accurate.

Cost rules (measured on the Mars 75 x 30 grid, about 2,170 seen pixels, one thread):
an IRLS step takes 12 / 26 / 50 / 156 / 326 ms here at 10 / 100 / 300 / 600 / 1,000
observations against about 100 ms for the dense Cholesky; the evidence spectrum 0.34 /
1.1 / 3.3 / 5.3 s at 300 / 1,000 / 1,500 / 2,000 against 2.6-2.9 s for the dense
generalized eigensolver.
"""

import numpy as np
import scipy.linalg as sl

from .unseen import symmetric_factor

#: Use the observation-space IRLS step when ``n_obs <= STEP_RATIO * n_seen``.
STEP_RATIO = 0.2
#: Use the observation-space evidence spectrum when ``n_obs <= EVIDENCE_RATIO * n_seen``.
EVIDENCE_RATIO = 0.5


def applies(ne, n_seen, ratio):
    """Whether ``ne`` keeps its whitened rows and has at most ``ratio * n_seen`` of them."""
    return ne.B is not None and ne.n_obs <= ratio * n_seen


def posterior_mean(B, P, z):
    """``(B^T B + P)^-1 B^T z`` (n_pix,) for a sparse SPD ``P`` (n_pix, n_pix), rows ``B``
    (n_obs, n_pix) and data ``z`` (n_obs,), by the push-through identity.

    ``P`` is a difference operator plus a ridge, so the constant map ``e`` is its
    eigenvector with the tiny eigenvalue ``lam0`` (the ridge).  Taken whole, ``P^-1``
    would carry ``e`` at ``1 / lam0`` and the identity would lose about six digits to it;
    it is split off exactly: with ``G = Pi P^-1 Pi B^T`` (``Pi`` the projector off ``e``),
    ``C = B G + I``, ``u = C^-1 z``, ``v = C^-1 B e`` and ``m = e.B^T u / (lam0 + e.B^T v)``
    (Sherman-Morrison), the mean is ``G (u - m v) + m e``.
    """
    e = np.full(P.shape[0], 1.0 / np.sqrt(P.shape[0]))
    Pe = P @ e
    lam0 = float(e @ Pe)
    if np.max(np.abs(Pe - lam0 * e)) > 1e-12 * np.max(np.abs(P.diagonal())):
        raise ValueError("P must have the constant map as an eigenvector")
    b = B @ e
    G = symmetric_factor(P).solve(np.asfortranarray(B.T - np.outer(e, b)))
    G -= np.outer(e, e @ G)  # the solver's rounding along e, amplified by 1 / lam0
    C = B @ G
    C[np.diag_indices_from(C)] += 1.0
    cf = sl.cho_factor(C, lower=True, overwrite_a=True, check_finite=False)
    u = sl.cho_solve(cf, z, check_finite=False)
    v = sl.cho_solve(cf, b, check_finite=False)
    m = (b @ u) / (lam0 + b @ v)
    return G @ (u - m * v) + m * e


def evidence_spectrum(B_s, S, Aty_s):
    """Non-zero generalized eigenvalues ``s`` (n_obs,) of ``(B_s^T B_s, S)`` and
    ``c = V^T Aty_s`` (n_obs, n_bands), ``V^T S V = I`` (module docstring).

    ``B_s`` (n_obs, n_seen): rows on the seen pixels; ``S`` (n_seen, n_seen) dense SPD.
    """
    L = sl.cholesky(S, lower=True, check_finite=False)
    F = sl.solve_triangular(L, B_s.T, lower=True, check_finite=False)
    W, sv, _ = sl.svd(F, full_matrices=False, check_finite=False)
    c = W.T @ sl.solve_triangular(L, Aty_s, lower=True, check_finite=False)
    return sv**2, c
