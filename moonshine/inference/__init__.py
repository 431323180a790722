"""Bayesian reconstruction from normal equations (paper Sec. 2.2).

Pipeline use::

    ne = accumulate(row_chunks(A), y, sigma)            # or marginal_normal_equations(...)
    D, w = grid.differences()
    g = gaussian_posterior(ne, gaussian_precision(D, w), "auto")   # g.mean, g.std
    s = sparse_map(ne, D, w, "auto", p=0.8, gaussian=g)            # s.x, s.objective
"""

from .gaussian import (
    GaussianPosterior,
    NormalEquations,
    accumulate,
    choose_strength,
    gaussian_posterior,
    row_chunks,
)
from .marginal import (
    covariance_factor,
    exponential_covariance,
    marginal_normal_equations,
    persistent_normal_equations,
    whiten_bin,
)
from .priors import gaussian_precision, irls_weights, sparse_penalty
from .sparse import SparseMAP, sparse_map

__all__ = [
    "GaussianPosterior",
    "NormalEquations",
    "SparseMAP",
    "accumulate",
    "choose_strength",
    "covariance_factor",
    "exponential_covariance",
    "gaussian_posterior",
    "gaussian_precision",
    "irls_weights",
    "marginal_normal_equations",
    "persistent_normal_equations",
    "row_chunks",
    "sparse_map",
    "sparse_penalty",
    "whiten_bin",
]
