"""MAP estimate under the sparse derivative prior, by majorize-minimize IRLS.

Objective per band ``b`` (multiplied by ``sigma_b**2`` so that one dimensionless
strength serves all bands, as in :mod:`.gaussian`)::

    J_b(x) = 1/2 (y_b - A x)^T C0^-1 (y_b - A x)
             + beta * [sum_e w_e phi(z_e) + r ||x||**2],   z = D x,
    phi(z) = (z**2 + eps**2) ** (p/2),   beta = strength * trace(AtA) / trace(Q)

(paper Sec. 2.2: ``g(z) = |z|^0.8`` after Levin et al. 2007; ``eps`` smooths it
at 0, ``r`` is the ridge of :func:`.gaussian.prior_precision`).  Each IRLS step
minimizes the quadratic majorizer of :mod:`.priors` at the current iterate::

    (AtA + 2 beta [D^T diag(w c(z_k)) D + r I]) x_{k+1} = Aty_b

so ``J_b`` never increases (Hunter & Lange 2004).  Only the prior term changes
between iterations: ``AtA`` is reused and each step is one Cholesky of the seen
pixels' block, the unseen ones (zero columns of ``A``) eliminated exactly
(:mod:`.unseen`), or with few observations one of ``n_obs`` size (:mod:`.lowrank`).
The weights depend on the band's own map, so bands are solved one after the other
(the objective separates over bands).

``eps`` default: ``1e-3`` times the peak-to-peak range of the band's warm start, or
of a thousandth of its largest value if the range is smaller (differences much smaller
than that are treated as quadratic).  A step that raises the objective (which a
majorizer cannot, so only rounding can) ends the run at the previous map, with a warning.

``strength='auto'``: Morozov's discrepancy principle (Morozov 1966; Hansen 2010,
"Discrete Inverse Problems", Sec. 5.2), per band: the ``beta`` whose MAP leaves a
whitened misfit ``chi2_b / sigma_b**2`` equal to its expectation for the true
map, ``n_obs``.  It is found by a root search in ``log beta`` over short
warm-started IRLS runs (``search_iter`` steps each, a continuation path from the
Gaussian solution), then the final run at that ``beta`` iterates to convergence
from the nearest trial's solution.  Where no ``beta`` reaches the target (a model
error makes the misfit exceed ``n_obs`` for every ``beta``), it falls back, with a
warning, to the Gaussian-matched strength of :func:`matched_strength`.
"""

import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sl
import scipy.sparse as sp
from scipy.optimize import brentq
from scipy.special import gammaln

from . import lowrank
from .gaussian import (
    DEFAULT_RIDGE,
    GaussianPosterior,
    gaussian_posterior,
    ridge_of,
    strength_scale,
)
from .priors import DEFAULT_EXPONENT, gaussian_precision, irls_weights, sparse_penalty
from .unseen import Elimination, unseen_pixels

DEFAULT_EPS_REL = 1e-3
DEFAULT_SEARCH_ITER = 10  # IRLS steps per trial strength of the discrepancy search
MAX_BRACKET = 8  # x4 steps in beta while bracketing the discrepancy root
MAX_ROOT_STEPS = 20  # brentq iterations; xtol 0.1 over a log(4)-wide bracket needs < 10
#: Relative rise of the objective in one IRLS step taken as a numerical failure (the
#: recorded values share a rounding offset of about 1e-16 of y^T y, far below this).
RISE_TOL = 1e-9


@dataclass
class SparseMAP:
    """Result of :func:`sparse_map`.

    ``x`` (n_bands, n_pix) map units; ``strength`` (n_bands,) dimensionless and
    ``beta`` (n_bands,) absolute; ``eps`` (n_bands,) smoothing used; ``objective``:
    per band, ``J_b`` at the start of the final run and after every iteration
    (non-increasing; all values share one rounding offset of order ``1e-16 * yty``);
    ``iterations``, ``converged`` per band; ``search``: per band, the
    ``(beta, chi2 / sigma**2)`` pairs tried by the auto search; ``gaussian``: the
    warm start posterior.
    """

    x: np.ndarray
    strength: np.ndarray
    beta: np.ndarray
    p: float
    eps: np.ndarray
    objective: list = field(default_factory=list)
    iterations: np.ndarray | None = None
    converged: np.ndarray | None = None
    search: list = field(default_factory=list)
    gaussian: GaussianPosterior | None = None


def matched_strength(D, w, x_gauss, alpha, p=DEFAULT_EXPONENT, eps=0.0):
    """Absolute ``beta`` whose first IRLS system matches a Gaussian prior ``alpha`` at ``x_gauss``.

    ``2 beta sum_e w c(z) z**2 = alpha sum_e w z**2`` with ``z = D x_gauss``: both
    priors exert the same total restoring force on the Gaussian solution's
    differences (``beta = alpha / 2`` for ``p = 2``).
    """
    z = D @ np.asarray(x_gauss, float)
    return alpha * np.sum(w * z * z) / (2.0 * np.sum(w * irls_weights(z, p, eps) * z * z))


def variance_matched_strength(w, alpha, sigma, p=DEFAULT_EXPONENT):
    """Absolute ``beta`` whose sparse prior gives a difference the Gaussian prior's variance.

    Per edge the Gaussian prior ``exp(-alpha w z^2 / (2 sigma^2))`` has variance
    ``sigma^2 / (alpha w)``; the sparse one ``exp(-beta w |z|^p / sigma^2)`` is a
    generalized normal with variance ``(sigma^2 / (beta w))^(2/p) Gamma(3/p) / Gamma(1/p)``
    (Nadarajah 2005, J. Appl. Stat. 32, 685).  Equating them edge by edge needs a
    ``beta`` per edge for ``p != 2``; the geometric mean over edges is used::

        log beta = log sigma^2 + p/2 [log(alpha / sigma^2) + lnG(3/p) - lnG(1/p)]
                   + (p/2 - 1) mean(log w)

    (``beta = alpha / 2`` for ``p = 2``).  Unlike :func:`matched_strength` it does not
    depend on the Gaussian solution, whose differences are far smoother than the
    sparse prior's typical ones.
    """
    w = np.asarray(w, float)
    log_w = np.log(w[w > 0]).mean()
    log_s2 = 2.0 * np.log(sigma)
    return float(np.exp(log_s2 + 0.5 * p * (np.log(alpha) - log_s2 + gammaln(3.0 / p)
                                            - gammaln(1.0 / p)) + (0.5 * p - 1.0) * log_w))


class _BandIRLS:
    """MM-IRLS for one band; the surrogate changes only in its prior term."""

    def __init__(self, ne, b, D, w, p, eps, r, x_ref):
        self.ne, self.b, self.D, self.w = ne, b, D, w
        self.p, self.eps, self.r = p, eps, r
        # chi2 about a reference map: the rounding of y^T y - 2 x.A^T y + x^T A^T A x
        # (~1e-16 y^T y) then offsets every recorded objective alike, so their
        # differences (the monotone decrease) stay exact to rounding of their own size.
        self.x_ref = np.array(x_ref, float)
        self.Hx_ref = ne.AtA @ self.x_ref  # one product for both
        self.chi2_ref = float(ne.yty[b] - 2.0 * self.x_ref @ ne.Aty[:, b]
                              + self.x_ref @ self.Hx_ref)
        self.g_ref = ne.Aty[:, b] - self.Hx_ref
        self._unseen = unseen_pixels(ne.AtA)
        self._lowrank = lowrank.applies(ne, len(x_ref) - len(self._unseen),
                                        lowrank.STEP_RATIO)
        self._seen = None  # (AtA_ss, Aty_s): made by the first dense step

    def chi2(self, x):
        d = x - self.x_ref
        return self.chi2_ref + d @ (self.ne.AtA @ d - 2.0 * self.g_ref)

    def objective(self, x, beta):
        prior = sparse_penalty(self.D @ x, self.w, self.p, self.eps) + self.r * (x @ x)
        return 0.5 * self.chi2(x) + beta * prior

    def misfit(self, x):
        """Whitened misfit ``chi2_b / sigma_b**2``."""
        return self.chi2(x) / self.ne.sigma[self.b] ** 2

    def step(self, x, beta):
        """Minimizer of the quadratic majorizer at ``x``: in observation space when there
        are few observations (:mod:`.lowrank`), else on the seen pixels with the unseen
        ones eliminated (:mod:`.unseen`)."""
        c = irls_weights(self.D @ x, self.p, self.eps)
        n = len(x)
        P = 2.0 * beta * (gaussian_precision(self.D, self.w * c)
                          + self.r * sp.identity(n, format="csr"))
        if self._lowrank:
            return lowrank.posterior_mean(self.ne.B, P, self.ne.z[:, self.b])
        el = Elimination(P, self._unseen)
        if self._seen is None:
            self._seen = el.seen(self.ne.AtA), self.ne.Aty[el.s, self.b]
        M = el.S
        M += self._seen[0]
        L = sl.cholesky(M, lower=True, overwrite_a=True, check_finite=False)
        return el.expand(sl.cho_solve((L, True), self._seen[1], check_finite=False))

    def run(self, x, beta, tol, max_iter, progress=None):
        """Iterate from ``x`` until the relative objective decrease is below ``tol``.

        ``progress(n)`` is told of each iteration, and of the ones left at convergence
        (``max_iter`` in all).  Returns ``(x, objectives, iterations, converged)``.
        """
        tick = progress or (lambda n=1: None)
        J = [self.objective(x, beta)]
        for k in range(1, max_iter + 1):
            x_new = self.step(x, beta)
            J_new = self.objective(x_new, beta)
            tick(1)
            if J_new - J[-1] > RISE_TOL * abs(J[-1]):
                # A majorizer never lets J rise: rounding has swamped the step (the
                # weights |z|^(p-2) at tiny eps, a huge strength).  Keep the last good map.
                warnings.warn(f"band {self.b}: the sparse objective rose at IRLS step {k} "
                              f"(beta {beta:.3g}, eps {self.eps:.3g}: ill-conditioned "
                              "weights); the map is the previous step's", stacklevel=3)
                tick(max_iter - k)
                return x, np.array(J), k - 1, False
            x = x_new
            J.append(J_new)
            if J[-2] - J[-1] <= tol * abs(J[-1]):  # tol < 0: run max_iter steps
                tick(max_iter - k)
                return x, np.array(J), k, True
        return x, np.array(J), max_iter, False


def search_steps(search_iter=DEFAULT_SEARCH_ITER):
    """IRLS steps :func:`discrepancy_beta` reports to ``progress``: its most trials
    (the start, ``MAX_BRACKET`` bracketing and ``MAX_ROOT_STEPS`` root steps) each of
    ``search_iter`` steps."""
    return search_iter * (1 + MAX_BRACKET + MAX_ROOT_STEPS)


def discrepancy_beta(irls, x0, beta0, target, search_iter=DEFAULT_SEARCH_ITER, xtol=0.1,
                     progress=None):
    """``beta`` with ``chi2 / sigma**2 = target`` (Morozov), or None if not bracketed.

    Root search in ``log beta`` (``brentq``, tolerance ``xtol`` in ``log beta``);
    each trial runs ``search_iter`` IRLS steps from the solution of the nearest
    trial so far.  ``progress(n)`` is told of each step, and of the steps left of
    :func:`search_steps` at the end.  Returns ``(beta or None, [(beta, misfit), ...],
    x)``, ``x`` the solution of the trial nearest the root (a warm start for the final
    run).
    """
    tick = progress or (lambda n=1: None)
    tried = {}  # log beta -> (x, misfit)

    def f(t):
        if t not in tried:
            start = x0 if not tried else tried[min(tried, key=lambda s: abs(s - t))][0]
            x, *_ = irls.run(start, np.exp(t), 0.0, search_iter, tick)
            tried[t] = (x, irls.misfit(x))
        return tried[t][1] / target - 1.0

    def done():
        tick(search_steps(search_iter) - search_iter * len(tried))
        return sorted((np.exp(s), m) for s, (_, m) in tried.items())

    t0 = np.log(beta0)
    f0 = f(t0)
    step = np.log(4.0) * (1.0 if f0 < 0 else -1.0)  # misfit grows with beta
    t1 = t0
    for _ in range(MAX_BRACKET):
        t1 = t1 + step
        if np.sign(f(t1)) != np.sign(f0):
            break
        t0 = t1
    else:
        return None, done(), x0
    t = brentq(f, min(t0, t1), max(t0, t1), xtol=xtol, maxiter=MAX_ROOT_STEPS, disp=False)
    nearest = tried[min(tried, key=lambda s: abs(s - t))][0]
    return float(np.exp(t)), done(), nearest


def sparse_map(ne, D, w, strength="auto", *, p=DEFAULT_EXPONENT, eps=None,
               eps_rel=DEFAULT_EPS_REL, gaussian=None, gaussian_strength="auto",
               ridge=DEFAULT_RIDGE, tol=1e-6, max_iter=100, search_iter=DEFAULT_SEARCH_ITER,
               auto_rule="discrepancy", progress=None):
    """MAP map under the sparse prior ``sum w |D x|^p`` by MM-IRLS (module docstring).

    ``ne``: :class:`.gaussian.NormalEquations`; ``(D, w)``: grid differences;
    ``strength``: ``'auto'`` or a dimensionless number (``beta = strength *
    trace(AtA) / trace(Q)``); ``auto_rule`` picks what ``'auto'`` means:
    ``'discrepancy'`` (chi2 = n_obs, per band), ``'matched'`` (the strength matched
    to the evidence-optimal Gaussian prior at its solution, :func:`matched_strength`)
    or ``'variance'`` (the same variance per difference as that Gaussian prior,
    :func:`variance_matched_strength`); ``eps``: absolute
    smoothing (map units) or None for ``eps_rel * ptp(warm start)`` per band (module docstring);
    ``gaussian``: a precomputed :class:`GaussianPosterior` used as warm start
    (else computed with ``gaussian_strength``); ``tol``: stop when the objective
    decreases by less than ``tol * |J|`` in one iteration (``tol < 0``: always run
    ``max_iter`` iterations); ``max_iter``: cap; ``progress(n)``: told of
    ``max_iter`` steps per band (:meth:`_BandIRLS.run`), after the
    :func:`search_steps` of the discrepancy rule's search.
    Returns :class:`SparseMAP`.
    """
    Q = gaussian_precision(D, w)
    if gaussian is None:
        gaussian = gaussian_posterior(ne, Q, gaussian_strength, ridge=ridge, std=False)
    r = ridge_of(Q, ridge)
    out = band_maps(ne, D, w, Q, strength, p, eps, eps_rel, gaussian, tol, max_iter,
                    search_iter, auto_rule, lambda b, eps_b: _BandIRLS(
                        ne, b, D, w, p, eps_b, r, gaussian.mean[b]), progress)
    return SparseMAP(**{k: v for k, v in out.items() if k != "irls"}, gaussian=gaussian)


def band_maps(ne, D, w, Q, strength, p, eps, eps_rel, gaussian, tol, max_iter, search_iter,
              auto_rule, irls_of, progress=None):
    """The per-band strength choice and IRLS run shared by :func:`sparse_map` and the
    streamed solver; ``irls_of(b, eps_b)`` makes band ``b``'s iteration.  Returns the
    :class:`SparseMAP` fields (without ``gaussian``) and the iterations (``irls``)."""
    x0 = gaussian.mean
    if eps is None:
        # The warm start's range, or a thousandth of its level when it is nearly flat (a
        # strong prior): an eps near 0 would make the weights eps^(p-2) swamp A^T A.
        spread = np.maximum(np.ptp(x0, axis=1), 1e-3 * np.max(np.abs(x0), axis=1))
        eps = eps_rel * np.where(spread > 0, spread, 1.0)
    eps = np.broadcast_to(np.asarray(eps, float), (ne.n_bands,)).copy()
    scale = strength_scale(ne, Q)
    auto = isinstance(strength, str)
    if auto and strength != "auto":
        raise ValueError(f"strength must be 'auto' or a number, got {strength!r}")
    if auto_rule not in ("discrepancy", "matched", "variance"):
        raise ValueError("auto_rule must be 'discrepancy', 'matched' or 'variance', got "
                         f"{auto_rule!r}")
    out = {k: [] for k in ("x", "beta", "J", "k", "conv", "search", "irls")}
    for b in range(ne.n_bands):
        irls = irls_of(b, eps[b])
        start, history = x0[b], []
        if not auto:
            beta = float(strength) * scale
        elif auto_rule == "variance":
            beta = variance_matched_strength(w, gaussian.alpha, ne.sigma[b], p)
        else:
            with np.errstate(invalid="ignore", divide="ignore"):
                beta = matched_strength(D, w, x0[b], gaussian.alpha, p, eps[b])
            if not np.isfinite(beta):  # a flat warm start (zero data) has nothing to match
                beta = variance_matched_strength(w, gaussian.alpha, ne.sigma[b], p)
            if auto_rule == "discrepancy":
                found, history, start = discrepancy_beta(irls, x0[b], beta, ne.n_obs,
                                                         search_iter, progress=progress)
                if found is None:
                    warnings.warn(f"band {b}: no sparse strength reaches chi2 = n_obs; "
                                  "using the Gaussian-matched strength", stacklevel=3)
                else:
                    beta = found
        x, J, k, conv = irls.run(start, beta, tol, max_iter, progress)
        for key, v in zip(out, (x, beta, J, k, conv, history, irls), strict=True):
            out[key].append(v)
    beta = np.array(out["beta"])
    return {"x": np.array(out["x"]), "strength": beta / scale, "beta": beta, "p": float(p),
            "eps": eps, "objective": out["J"], "iterations": np.array(out["k"]),
            "converged": np.array(out["conv"]), "search": out["search"], "irls": out["irls"]}
