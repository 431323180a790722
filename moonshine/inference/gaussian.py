"""Normal equations and the Gaussian-prior posterior (paper Sec. 2.2).

Likelihood: per band ``b``, ``y_b = A x_b + n_b`` with ``n_b ~ N(0, sigma_b**2 C0)``;
``C0`` is a noise-covariance *shape* shared by all bands (the identity for white
noise, the block-diagonal cloud covariance of :mod:`.marginal`).  Everything the
solvers need from ``A`` and ``y`` is in :class:`NormalEquations`::

    AtA = A^T C0^-1 A   (n_pix, n_pix)     Aty = A^T C0^-1 y_b   (n_pix, n_bands)
    yty = y_b^T C0^-1 y_b   (n_bands,)

accumulated over row chunks of ``A`` (an HDF5 dataset is never read whole).

Gaussian prior ``x_b ~ N(0, (lam_b Q')^-1)`` with ``Q' = Q + r I`` (``Q`` from
:func:`.priors.gaussian_precision`; the ridge ``r`` keeps the constant map proper
where the data do not fix it).  The posterior (Bishop 2006, Eq. 3.53-3.54; the
paper's ``Sigma = (Sigma_x^-1 + A^T A / eta^2)^-1``) is::

    P_b = AtA / sigma_b**2 + lam_b Q' = M(alpha) / sigma_b**2,   M(alpha) = AtA + alpha Q'
    mean_b = M^-1 Aty_b,   Cov_b = sigma_b**2 M^-1,   alpha = lam_b sigma_b**2

One strength ``alpha`` for all bands (the prior strength relative to each band's
noise) means one Cholesky factor of ``M`` serves every band: multi-band is one
factorization and ``n_bands`` right-hand sides.  With noise set by a PSNR,
``sigma_b`` scales with each band's signal and a shared ``alpha`` is the natural
choice.  ``strength`` (what configs give) is dimensionless:
``alpha = strength * trace(AtA) / trace(Q)``.

``strength='auto'`` is type-II maximum likelihood (the evidence; MacKay 1992,
Bishop 2006 Sec. 3.5): one generalized eigendecomposition ``AtA v = s Q' v``
(``V^T Q' V = I``) makes the log evidence an ``O(n_pix)`` sum for every alpha::

    log p(y_b | alpha) = -1/2 [yty_b - sum_k c_kb**2 / (s_k + alpha)] / sigma_b**2
                         + 1/2 sum_k log(alpha / (s_k + alpha))
                         - n_obs/2 log(2 pi sigma_b**2) - 1/2 log det C0,   c = V^T Aty
"""

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sl
import scipy.sparse as sp
from scipy.linalg import blas, lapack
from scipy.optimize import minimize_scalar

from . import lowrank
from .unseen import Elimination, unseen_pixels

DEFAULT_RIDGE = 1e-6
AUTO_STRENGTHS = np.logspace(-8, 4, 121)


@dataclass
class NormalEquations:
    """Sufficient statistics of a linear-Gaussian likelihood (see module docstring).

    ``sigma`` (n_bands,) is the per-band noise scale (``C_b = sigma_b**2 C0``);
    ``logdet_C0`` is ``log det C0`` (0 for white noise), needed only for the
    absolute value of the evidence.  ``B`` (n_obs, n_pix) and ``z`` (n_obs, n_bands),
    the whitened rows ``C0^-1/2 A`` and data, are kept when there are fewer
    observations than pixels, for the observation-space solvers of :mod:`.lowrank`.
    """

    AtA: np.ndarray
    Aty: np.ndarray
    yty: np.ndarray
    n_obs: int
    sigma: np.ndarray
    logdet_C0: float = 0.0
    B: np.ndarray | None = None
    z: np.ndarray | None = None

    @property
    def n_pix(self):
        return self.AtA.shape[0]

    @property
    def n_bands(self):
        return self.Aty.shape[1]

    def chi2(self, x, band=None):
        """``(y_b - A x_b)^T C0^-1 (y_b - A x_b)``: per band for maps ``x`` (n_bands, n_pix),
        or for one band's map ``x`` (n_pix,) if ``band`` is given."""
        if band is not None:
            x = np.asarray(x, float)
            return float(self.yty[band] - 2.0 * x @ self.Aty[:, band] + x @ self.AtA @ x)
        x = np.atleast_2d(x)
        if x.shape != (self.n_bands, self.n_pix):
            raise ValueError(f"x has shape {x.shape}, expected {(self.n_bands, self.n_pix)}")
        return (
            self.yty
            - 2.0 * np.einsum("bi,ib->b", x, self.Aty)
            + np.einsum("bi,ij,bj->b", x, self.AtA, x)
        )

    def __add__(self, other):
        """Sum of the statistics of disjoint sets of rows (a reduction across tasks;
        the rows themselves are not kept)."""
        if not np.allclose(self.sigma, other.sigma):
            raise ValueError("cannot add normal equations with different sigma")
        return NormalEquations(
            self.AtA + other.AtA,
            self.Aty + other.Aty,
            self.yty + other.yty,
            self.n_obs + other.n_obs,
            self.sigma,
            self.logdet_C0 + other.logdet_C0,
        )


class _GramAccumulator:
    """Running ``W^T W``, ``W^T z``, ``z^T z`` over row chunks (BLAS syrk: half the flops)."""

    def __init__(self, n_pix, n_bands):
        self.G = np.zeros((n_pix, n_pix), order="F")
        self.Wz = np.zeros((n_pix, n_bands))
        self.zz = np.zeros(n_bands)
        self.n_obs = 0
        self.logdet = 0.0

    def add(self, W, z, logdet=0.0):
        """Add whitened rows ``W`` (m, n_pix) and data ``z`` (m, n_bands)."""
        W = np.ascontiguousarray(W, dtype=float)
        # W.T is Fortran-ordered (n_pix, m): syrk forms W^T W into the lower triangle in place.
        self.G = blas.dsyrk(1.0, W.T, beta=1.0, c=self.G, trans=0, lower=1, overwrite_c=1)
        self.Wz += W.T @ z
        self.zz += np.einsum("mb,mb->b", z, z)
        self.n_obs += W.shape[0]
        self.logdet += logdet

    def result(self, sigma):
        G = np.tril(self.G)
        G = G + np.tril(G, -1).T
        return NormalEquations(
            np.ascontiguousarray(G), self.Wz, self.zz, self.n_obs, sigma, self.logdet
        )


#: Largest read of :func:`row_chunks`, bytes: a fine grid's rows are long (one row of a
#: 3600 x 1800 grid is 52 MB), so a fixed row count alone can exhaust memory.
CHUNK_BYTES = 2**28


def row_chunks(A, chunk_rows=4096):
    """Yield ``(row_slice, A_chunk)`` over the rows of ``A`` (numpy array or h5py dataset),
    at most ``chunk_rows`` rows and :data:`CHUNK_BYTES` (float64) at a time."""
    n = A.shape[0]
    chunk_rows = max(1, min(chunk_rows, CHUNK_BYTES // (8 * max(1, A.shape[1]))))
    for start in range(0, n, chunk_rows):
        s = slice(start, min(start + chunk_rows, n))
        yield s, np.asarray(A[s], dtype=float)


def _as_bands(y):
    """``y`` as (n_bands, n_obs)."""
    y = np.asarray(y, float)
    return y[None, :] if y.ndim == 1 else y


def accumulate(chunks, y, sigma=None):
    """Normal equations ``A^T A``, ``A^T y``, ``y^T y`` from row chunks of ``A``.

    ``chunks`` yields ``(row_slice, A_chunk)`` (see :func:`row_chunks`); ``y`` is
    (n_bands, n_obs) or (n_obs,) in the units of ``A x``; ``sigma`` (n_bands,) the
    per-band white-noise std in the same units (default 1).  ``C0 = I``.
    """
    y = _as_bands(y)
    sigma = np.ones(y.shape[0]) if sigma is None else np.broadcast_to(
        np.asarray(sigma, float), (y.shape[0],)
    ).copy()
    acc = None
    for s, Ac in chunks:
        if acc is None:
            acc = _GramAccumulator(Ac.shape[1], y.shape[0])
        acc.add(Ac, y[:, s].T)
    if acc is None:
        raise ValueError("no rows in chunks")
    return acc.result(sigma)


def ridge_of(Q, ridge=DEFAULT_RIDGE):
    """The absolute ridge ``r = ridge * mean(diag Q)`` (dense or sparse ``Q``): it makes
    ``Q`` (singular: constant maps cost nothing) positive definite at a relative size."""
    return ridge * float(np.mean(Q.diagonal()))


def prior_precision(Q, ridge=DEFAULT_RIDGE):
    """Dense ``Q' = Q + r I`` with ``r`` of :func:`ridge_of`; returns ``(Q', r)``."""
    Qd = Q.toarray() if sp.issparse(Q) else np.array(Q, float)
    r = ridge_of(Qd, ridge)
    Qd[np.diag_indices_from(Qd)] += r
    return Qd, r


def sparse_prior_precision(Q, ridge=DEFAULT_RIDGE):
    """Sparse (CSR) ``Q' = Q + r I`` with ``r`` of :func:`ridge_of`; ``(Q', r)``."""
    Q = sp.csr_matrix(Q, dtype=float)
    r = ridge_of(Q, ridge)
    return (Q + r * sp.identity(Q.shape[0], format="csr")).tocsr(), r


def strength_scale(ne, Q):
    """``trace(AtA) / trace(Q)``: converts a dimensionless strength to ``alpha``."""
    tq = float(Q.diagonal().sum())
    ta = float(ne.AtA.diagonal().sum())  # an array or a streamed operator
    return ta / tq if ta > 0 else 1.0


@dataclass
class EvidenceSpectrum:
    """Generalized eigen-solution ``AtA v_k = s_k Q' v_k`` and ``c = V^T Aty``.

    Solved on the seen pixels with the unseen ones eliminated (:mod:`.unseen`): the
    eigenvalues are those of the full problem less its ``n_unseen`` zeros, whose ``c``
    vanish, so every sum of the log evidence is unchanged.  With few observations
    (:mod:`.lowrank`) only the ``n_obs`` non-zero ones are kept, for the same reason.
    """

    s: np.ndarray
    c: np.ndarray
    ne: NormalEquations

    @classmethod
    def from_normal_equations(cls, ne, Qp, elimination=None):
        """``Qp`` (dense or sparse) is ``Q'``; ``elimination`` its
        :class:`.unseen.Elimination` if already made."""
        el = elimination or Elimination(Qp, unseen_pixels(ne.AtA))
        if lowrank.applies(ne, len(el.s), lowrank.EVIDENCE_RATIO):
            return cls(*lowrank.evidence_spectrum(ne.B[:, el.s], el.S, ne.Aty[el.s]), ne)
        s, V = sl.eigh(el.seen(ne.AtA), el.S, check_finite=False)
        return cls(np.clip(s, 0.0, None), V.T @ ne.Aty[el.s], ne)

    def log_evidence(self, alpha):
        """Log evidence (n_alpha, n_bands) for ``alpha`` values (see module docstring)."""
        a = np.atleast_1d(np.asarray(alpha, float))[:, None]
        ne = self.ne
        fit = ne.yty[None, :] - (1.0 / (self.s[None, :] + a)) @ (self.c**2)
        logdet = 0.5 * np.sum(np.log(a / (self.s[None, :] + a)), axis=1, keepdims=True)
        s2 = ne.sigma**2
        return (
            -0.5 * fit / s2
            + logdet
            - 0.5 * ne.n_obs * np.log(2 * np.pi * s2)
            - 0.5 * ne.logdet_C0
        )


@dataclass
class GaussianPosterior:
    """Posterior of the Gaussian prior.

    ``mean``, ``std``: (n_bands, n_pix), map units (``std`` None if not asked);
    ``strength``: dimensionless; ``alpha = strength * scale``; ``lam`` (n_bands,):
    prior precision scale ``alpha / sigma_b**2`` in 1/(map units)**2;
    ``log_evidence`` (n_bands,) at the chosen strength (None for a fixed strength);
    ``curve``: ``(strengths, total log evidence)`` of the auto search, else None.
    """

    mean: np.ndarray
    std: np.ndarray | None
    strength: float
    alpha: float
    lam: np.ndarray
    ridge: float
    log_evidence: np.ndarray | None = None
    curve: tuple | None = None


def seen_prior(ne, Q, ridge=DEFAULT_RIDGE):
    """``Q' = Q + r I`` (sparse, ``r`` of :func:`ridge_of`) eliminated to the pixels the
    data see (:mod:`.unseen`): ``(Elimination, r)``."""
    Qp, r = sparse_prior_precision(Q, ridge)
    return Elimination(Qp, unseen_pixels(ne.AtA)), r


def choose_strength(ne, Q, ridge=DEFAULT_RIDGE, strengths=AUTO_STRENGTHS, elimination=None):
    """Type-II ML strength shared by all bands.

    Evaluates the summed log evidence on the grid ``strengths`` (dimensionless),
    then refines the best point by a bounded scalar search in log strength;
    ``elimination``: :func:`seen_prior`'s, if already made.
    Returns ``(strength, log_evidence per band, (strengths, curve))``.
    """
    el = elimination or seen_prior(ne, Q, ridge)[0]
    scale = strength_scale(ne, Q)
    spec = EvidenceSpectrum.from_normal_equations(ne, None, el)
    strengths = np.asarray(strengths, float)
    curve = spec.log_evidence(strengths * scale).sum(axis=1)
    k = int(np.argmax(curve))
    if k in (0, len(strengths) - 1):
        warnings.warn(
            f"evidence maximum at the edge of the strength grid ({strengths[k]:.3g})",
            stacklevel=2,
        )
        best = strengths[k]
    else:
        lo, hi = np.log(strengths[k - 1]), np.log(strengths[k + 1])
        res = minimize_scalar(
            lambda t: -spec.log_evidence(np.exp(t) * scale).sum(),
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-4},
        )
        best = float(np.exp(res.x)) if -res.fun >= curve[k] else strengths[k]
    return best, spec.log_evidence(best * scale)[0], (strengths, curve)


def _inverse_factor(L):
    """``L^-1`` of a lower triangular ``L`` (LAPACK ``trtri``)."""
    Linv, info = lapack.dtrtri(L, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"dtrtri failed: info={info}")
    return np.tril(Linv)


def _inverse_diagonal(L):
    """``diag(M^-1)`` from the lower Cholesky factor ``M = L L^T``.

    ``M^-1 = L^-T L^-1``, so the diagonal is the column sums of squares of ``L^-1``
    (one triangular inverse; no general inverse of ``M``).
    """
    Linv = _inverse_factor(L)
    return np.einsum("ki,ki->i", Linv, Linv)


def _posterior_variance(L, el, alpha):
    """``diag(M^-1)`` (n_pix,) for ``M = AtA + alpha Q'``: on the seen pixels from the
    factor ``L`` of their block ``AtA_ss + alpha S``, on the unseen ones by
    :meth:`.unseen.Elimination.unseen_variance`."""
    Linv = _inverse_factor(L)
    var_s = np.einsum("ki,ki->i", Linv, Linv)
    if not len(el.u):
        return var_s
    Lb = Linv[:, el.b]
    var = np.empty(el.n)
    var[el.s] = var_s
    var[el.u] = el.unseen_variance(Lb.T @ Lb, alpha)
    return var


def gaussian_posterior(ne, Q, strength="auto", *, ridge=DEFAULT_RIDGE, std=True,
                       strengths=AUTO_STRENGTHS):
    """Posterior mean and per-pixel std under the Gaussian derivative prior.

    ``ne``: :class:`NormalEquations`; ``Q``: prior precision shape (sparse or dense,
    :func:`.priors.gaussian_precision`); ``strength``: ``'auto'`` (type-II ML,
    :func:`choose_strength`) or a dimensionless number; ``ridge``: relative ridge of
    :func:`prior_precision`.  Returns a :class:`GaussianPosterior`.
    """
    log_ev = curve = None
    el, r = seen_prior(ne, Q, ridge)
    if isinstance(strength, str):
        if strength != "auto":
            raise ValueError(f"strength must be 'auto' or a number, got {strength!r}")
        strength, log_ev, curve = choose_strength(ne, Q, ridge, strengths, el)
    strength = float(strength)
    alpha = strength * strength_scale(ne, Q)
    M = alpha * el.S
    M += el.seen(ne.AtA)
    L = sl.cholesky(M, lower=True, overwrite_a=True, check_finite=False)
    mean = el.expand(sl.cho_solve((L, True), ne.Aty[el.s], check_finite=False).T)
    x_std = None
    if std:
        x_std = ne.sigma[:, None] * np.sqrt(_posterior_variance(L, el, alpha))[None, :]
    return GaussianPosterior(
        mean=mean,
        std=x_std,
        strength=strength,
        alpha=alpha,
        lam=alpha / ne.sigma**2,
        ridge=r,
        log_evidence=log_ev,
        curve=curve,
    )
