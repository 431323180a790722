"""Marginalizing a per-bin time-varying map component (paper Sec. 2.2, Eq. 2-3).

Observations are split into bins (nights) ``i``; within a bin the map is
``x + t_i`` with ``t_i ~ N(0, Sigma_t)`` independent across bins (Eq. 2).
Integrating the ``t_i`` out leaves a Gaussian likelihood for the stable map ``x``
with block-diagonal covariance (Eq. 3)::

    y_i ~ N(A_i x, C_i),   C_i = A_i Sigma_t A_i^T + eta**2 I   (m_i x m_i)

so the normal equations are sums over bins of ``A_i^T C_i^-1 A_i`` and
``A_i^T C_i^-1 y_i``.  ``C`` is never formed whole: each bin factors its own
small ``C_i = R_i R_i^T`` (Cholesky) and contributes the whitened rows
``W_i = R_i^-1 A_i`` and data ``z_i = R_i^-1 y_i``, whose Gram sums are
accumulated as in :func:`.gaussian.accumulate`.  A bin has tens of rows while
``Sigma_t`` has thousands of modes, so this direct ``m_i x m_i`` Cholesky is
cheaper than Woodbury's ``rank x rank`` system.  ``A_i Sigma_t A_i^T`` is formed
from the dense ``Sigma_t`` (exact) or from a low-rank factor ``F`` with
``Sigma_t ~ F F^T`` (:func:`covariance_factor`).

Clouds persist for days, so deviations of nights ``g`` days apart are correlated,
``Cov(t_i, t_j) = rho**g Sigma_t`` (AR(1) in days, as the cloud model).  With
``Sigma_t = F F^T``, ``t_d = F s_d`` and the state ``s_d = rho^g s_{d-g} + sqrt(1 -
rho^2g) e_d`` is a linear-Gaussian state-space model: a Kalman filter over days gives the
innovations of every column of ``[A | y]`` at once (its gains do not depend on the
data), and the whitened innovations are exactly the rows of ``C^-1/2 [A | y]`` for the
full, no longer block-diagonal ``C`` (the prediction-error decomposition, Harvey 1989,
Sec. 3.4).  :func:`persistent_normal_equations`; with ``rho = 0`` and one night per day
it is Eq. 3 again (nights on one day share one deviation, as in the scene).

The result is a :class:`.gaussian.NormalEquations` with ``C0 = C`` (``sigma = 1``
for every band: ``eta`` and ``Sigma_t`` are in data units and shared by all bands),
so the Gaussian and sparse solvers apply unchanged, and the Gaussian evidence is
the marginal likelihood of Eq. 3.
"""

from functools import partial

import numpy as np
import scipy.linalg as sl

from ..grids import great_circle_rad
from .gaussian import _as_bands, _GramAccumulator


def exponential_covariance(grid, sigma_t, length_deg):
    """``Sigma_t = sigma_t**2 exp(-d / length)``, ``d`` the great-circle distance.

    ``sigma_t`` in map units (e.g. albedo), ``length_deg`` in degrees.  The
    exponential of geodesic distance is positive definite on the sphere
    (Gneiting 2013, Bernoulli 19, Table 1).
    """
    d = great_circle_rad(grid.normals, grid.normals)
    return sigma_t**2 * np.exp(-d / np.radians(length_deg))


def covariance_factor(Sigma, rank=None, energy=None):
    """Low-rank factor ``F`` (n, k) with ``Sigma ~ F F^T`` from the top eigenpairs.

    Keep ``rank`` modes, or the fewest whose eigenvalues sum to ``energy`` (a
    fraction of the trace); with neither, all positive modes (exact).
    """
    n = Sigma.shape[0]
    if rank is not None:
        lam, V = sl.eigh(Sigma, subset_by_index=(n - int(rank), n - 1))
    else:
        lam, V = sl.eigh(Sigma)
        if energy is not None:
            cum = np.cumsum(lam[::-1]) / lam.sum()
            k = int(np.searchsorted(cum, energy)) + 1
            lam, V = lam[-k:], V[:, -k:]
    keep = lam > 0
    return V[:, keep] * np.sqrt(lam[keep])


def whiten_bin(A_i, y_i, eta, sigma_t=None, factor=None):
    """One bin's whitened rows: ``(W_i, z_i, log det C_i)``.

    ``A_i`` (m, n_pix), ``y_i`` (m, n_bands), ``eta`` noise std (data units);
    give ``sigma_t`` (n_pix, n_pix) or ``factor`` F (n_pix, k), ``Sigma_t = F F^T``.
    ``C_i = A_i Sigma_t A_i^T + eta**2 I = R R^T``; ``W_i = R^-1 A_i``, ``z_i = R^-1 y_i``,
    so ``W_i^T W_i = A_i^T C_i^-1 A_i`` and ``W_i^T z_i = A_i^T C_i^-1 y_i``.
    """
    A_i = np.asarray(A_i, float)
    R = bin_factor(A_i, eta, sigma_t, factor)
    W = sl.solve_triangular(R, A_i, lower=True, check_finite=False)
    z = sl.solve_triangular(R, y_i, lower=True, check_finite=False)
    return W, z, 2.0 * float(np.sum(np.log(np.diag(R))))


def bin_factor(A_i, eta, sigma_t=None, factor=None):
    """Lower Cholesky factor ``R`` of one bin's ``C_i = A_i Sigma_t A_i^T + eta**2 I``
    (arguments as :func:`whiten_bin`)."""
    if factor is not None:
        B = A_i @ factor
        C = B @ B.T
    else:
        C = A_i @ (sigma_t @ A_i.T)
    C[np.diag_indices_from(C)] += eta**2
    return sl.cholesky(C, lower=True, overwrite_a=True, check_finite=False)


def bin_rows(bins):
    """Row selectors per bin, in order of bin value: slices where rows are contiguous."""
    bins = np.asarray(bins)
    order = np.argsort(bins, kind="stable")
    values, starts = np.unique(bins[order], return_index=True)
    groups = np.split(order, starts[1:])
    return [
        slice(int(g[0]), int(g[-1]) + 1) if g[-1] - g[0] + 1 == len(g) else g for g in groups
    ]


def _bin_task(rows, A, y, eta, sigma_t, factor):
    """Read and whiten one bin (``rows``: slice or index array); for ``executor.map``."""
    A_i = np.asarray(A(rows) if callable(A) else A[rows], float)
    return whiten_bin(A_i, y[:, rows].T, eta, sigma_t, factor)


def marginal_normal_equations(A, y, bins, eta, sigma_t=None, factor=None, executor=None,
                              group=16, n_pix=None):
    """Normal equations of Eq. 3, ``sum_i A_i^T C_i^-1 A_i`` etc., bin by bin.

    ``A`` (n_obs, n_pix) array or h5py dataset, or a picklable callable
    ``rows -> A[rows]`` (for process or cluster executors; then give ``n_pix``);
    ``y`` (n_bands, n_obs) or (n_obs,);
    ``bins`` (n_obs,) integer bin per row; ``eta`` white-noise std (data units);
    ``sigma_t`` dense (n_pix, n_pix) or ``factor`` (n_pix, k) for ``Sigma_t``;
    ``executor``: anything with a concurrent.futures-style ``map`` (e.g.
    ``ThreadPoolExecutor``, ``distributed.Client.get_executor()``); bins are mapped
    ``group`` at a time, so memory stays ``O(group * rows per bin * n_pix)``.
    Returns :class:`.gaussian.NormalEquations` with ``sigma = 1``, ``logdet_C0 = log det C``.
    """
    if (sigma_t is None) == (factor is None):
        raise ValueError("give exactly one of sigma_t, factor")
    y = _as_bands(y)
    task = partial(_bin_task, A=A, y=y, eta=float(eta), sigma_t=sigma_t, factor=factor)
    mapper = map if executor is None else executor.map
    selectors = bin_rows(bins)
    acc = _GramAccumulator(A.shape[1] if n_pix is None else n_pix, y.shape[0])
    for start in range(0, len(selectors), group):
        parts = list(mapper(task, selectors[start : start + group]))
        acc.add(
            np.concatenate([p[0] for p in parts]),
            np.concatenate([p[1] for p in parts]),
            sum(p[2] for p in parts),
        )
    return acc.result(np.ones(y.shape[0]))


def persistent_normal_equations(A, y, bins, bin_day, eta, factor, rho):
    """Normal equations of the marginal likelihood with deviations persisting across days.

    As :func:`marginal_normal_equations` with ``factor`` F (n_pix, k), but the deviation
    of a night on day ``d`` is ``F s_d`` with the AR(1) state of the module docstring,
    ``rho`` the correlation per day (0: independent days, 1: one deviation for all; nights
    on one day share one deviation).  ``bin_day`` (n_bins,) integer day of each bin.
    Sequential over days: per day the rows ``B = A_d F`` and a Kalman update of the state
    mean (one column per column of ``[A | y]``) and covariance, ``O(m k (n_pix + k))``
    for ``m`` rows.
    """
    if not 0.0 <= rho <= 1.0:
        raise ValueError(f"rho must be in [0, 1], got {rho}")
    y = _as_bands(y)
    n_pix, k = A.shape[1], factor.shape[1]
    day_of_row = np.asarray(bin_day)[np.asarray(bins)]
    # Rows of one day share the state; days in order (sites' nights may interleave).
    groups = bin_rows(day_of_row)
    days = np.unique(day_of_row)
    mean = np.zeros((k, n_pix + y.shape[0]))  # predicted state, per column of [A | y]
    cov = np.eye(k)
    acc = _GramAccumulator(n_pix, y.shape[0])
    prev_day = days[0] if len(days) else 0
    for d, rows in zip(days, groups, strict=True):
        g = rho ** float(d - prev_day)  # 1 on the first day: the stationary prior
        mean *= g
        cov = g * g * cov + (1.0 - g * g) * np.eye(k)
        prev_day = d
        A_d = np.asarray(A[rows], float)
        B = A_d @ factor
        V = np.hstack([A_d, y[:, rows].T]) - B @ mean  # innovations
        PB = cov @ B.T
        S = B @ PB
        S[np.diag_indices_from(S)] += eta**2
        R = sl.cholesky(S, lower=True, check_finite=False)
        W = sl.solve_triangular(R, V, lower=True, check_finite=False)
        acc.add(W[:, :n_pix], W[:, n_pix:], 2.0 * float(np.sum(np.log(np.diag(R)))))
        G = sl.solve_triangular(R, PB.T, lower=True, check_finite=False)  # R^-1 B P
        mean += G.T @ W
        cov -= G.T @ G
        cov = 0.5 * (cov + cov.T)
    return acc.result(np.ones(y.shape[0]))
