"""Pixels the data never see, eliminated exactly from the posterior's linear system.

A pixel whose column of ``A`` is zero (the rim's Earth beyond the lunar horizon or the
terminator, Mars's south pole) enters ``M = AtA + P`` only through the prior precision
``P``.  With seen pixels ``s`` and unseen ``u``, ``AtA_su = AtA_uu = 0`` and
``(A^T y)_u = 0``, so block elimination gives the same solution as the full system::

    (AtA_ss + S) x_s = (A^T y)_s,     x_u = -P_uu^-1 P_us x_s,
    S = P_ss - P_su P_uu^-1 P_us

``S``, the Schur complement of ``P_uu``, is the prior precision of ``x_s`` with ``x_u``
integrated out, and given ``x_s`` the unseen pixels have mean ``-P_uu^-1 P_us x_s`` and
precision ``P_uu`` (Rue & Held 2005, "Gaussian Markov Random Fields", Thm. 2.5), so::

    Cov(x_u) = P_uu^-1 + K Cov(x_s) K^T,   K = P_uu^-1 P_us

The dense factorizations then have the size of the seen pixels: the 0.4" rim sees 653 of
2250, which makes each Cholesky about 40 times cheaper.  ``P_uu`` is a sparse grid
operator, factored once by SuperLU; only the seen pixels with an unseen neighbour (the
boundary ``b``) have non-zero columns in ``P_us``, so ``K`` is ``Z = P_uu^-1 P_ub`` on
those columns and the correction to ``S`` is a dense ``b x b`` block.
"""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl


def symmetric_factor(S):
    """SuperLU factor of a sparse SPD ``S`` with a symmetric ordering and no pivoting,
    ``S = L D L^T``: the factor Takahashi's selected inversion needs
    (:func:`.operators.sparse_inverse_diagonal`)."""
    return spl.splu(sp.csc_matrix(S), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                    options={"SymmetricMode": True})


def unseen_pixels(AtA):
    """Indices of the pixels with a zero column of ``A`` (``diag(A^T A) = 0``)."""
    return np.flatnonzero(np.asarray(AtA.diagonal()) <= 0.0)


class Elimination:
    """The prior precision ``P`` (n, n; sparse or dense, positive definite) with the
    pixels ``unseen`` eliminated (module docstring).

    ``s``, ``u``: seen and unseen indices; ``S`` (n_s, n_s) dense: the seen pixels'
    prior precision; ``b``: positions in ``s`` of the boundary; ``Z`` (n_u, n_b).
    With no unseen pixel ``S`` is ``P`` itself, dense.
    """

    def __init__(self, P, unseen):
        P = sp.csr_matrix(P)
        n = P.shape[0]
        self.n = n
        self.u = np.asarray(unseen, dtype=np.int64)
        self.s = np.setdiff1d(np.arange(n), self.u)
        if not len(self.u):
            self.S, self.b, self.Z, self.lu = P.toarray(), np.zeros(0, np.int64), None, None
            return
        self._puu_inv_diag = None
        Pus = P[self.u][:, self.s].tocsc()
        self.b = np.flatnonzero(np.diff(Pus.indptr))
        Pub = Pus[:, self.b]
        self.lu = symmetric_factor(P[self.u][:, self.u])  # diag(P_uu^-1) needs its kind
        self.Z = self.lu.solve(Pub.toarray())
        S = P[self.s][:, self.s].toarray()
        S[np.ix_(self.b, self.b)] -= Pub.T @ self.Z
        self.S = S

    def seen(self, H):
        """The seen block of a dense (n, n) ``H`` (``H`` itself when every pixel is seen)."""
        return H[np.ix_(self.s, self.s)] if len(self.u) else H

    def expand(self, x_s):
        """Full maps (..., n) from seen-pixel maps ``x_s`` (..., n_s): ``x_u = -Z x_b``."""
        x_s = np.asarray(x_s, float)
        if not len(self.u):
            return x_s
        x = np.empty(x_s.shape[:-1] + (self.n,))
        x[..., self.s] = x_s
        x[..., self.u] = -(x_s[..., self.b] @ self.Z.T)
        return x

    def unseen_variance(self, cov_bb, scale=1.0):
        """``diag Cov(x_u)`` (n_u,) for the prior ``scale * P``, from the boundary block
        ``cov_bb`` (n_b, n_b) of ``Cov(x_s)`` (module docstring)."""
        from .operators import sparse_inverse_diagonal  # numba: only when needed

        if self._puu_inv_diag is None:
            self._puu_inv_diag = sparse_inverse_diagonal(self.lu)
        return self._puu_inv_diag / scale + np.sum((self.Z @ cov_bb) * self.Z, axis=1)
