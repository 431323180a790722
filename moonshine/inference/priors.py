"""Derivative priors on a map: Gaussian (quadratic) and sparse (``|z|^p``).

Both priors act on the weighted first differences ``z = D x`` of a grid
(:meth:`moonshine.grids.LatLonGrid.differences` returns ``(D, w)``, with ``w``
inversely proportional to pixel area so that the poles are penalized more for
non-smoothness; paper Sec. 3.1).

Gaussian prior (paper Sec. 2.2, "penalizing the sum of squared derivatives")::

    -log p(x) = (lam / 2) * sum_e w_e z_e**2 + const = (lam / 2) x^T Q x,   Q = D^T diag(w) D

Sparse prior (paper Sec. 2.2, after Levin et al. 2007 [10])::

    -log p(x) = lam * sum_e w_e phi(z_e),    phi(z) = (z**2 + eps**2) ** (p / 2)

``phi`` is ``|z|^p`` smoothed near zero by ``eps`` so that it is differentiable
and its IRLS weights stay finite; ``eps -> 0`` recovers ``|z|^p`` (``p = 0.8``
in the paper).  For ``p <= 2``, ``phi`` is a concave function of ``u = z**2``,
so its tangent in ``u`` lies above it::

    phi(z) <= phi(z0) + c(z0) * (z**2 - z0**2),    c(z0) = (p / 2) (z0**2 + eps**2) ** (p/2 - 1)

This quadratic majorizer is the majorize-minimize (MM) form of IRLS
(Hunter & Lange 2004, "A tutorial on MM algorithms"; Chartrand & Yin 2008):
minimizing it at every step can only decrease the objective.
"""

import numpy as np
import scipy.sparse as sp

DEFAULT_EXPONENT = 0.8


def gaussian_precision(D, w):
    """Prior precision shape ``Q = D^T diag(w) D`` (sparse CSR, ``(n_pix, n_pix)``).

    ``x^T Q x = sum_e w_e (D x)_e**2``.  ``Q`` is a weighted graph Laplacian: the
    constant map is in its null space, so a solver adds a small ridge to make the
    prior proper (see :func:`moonshine.inference.gaussian.prior_precision`).
    """
    D = sp.csr_matrix(D)
    return (D.T @ sp.diags(np.asarray(w, float)) @ D).tocsr()


def sparse_penalty(z, w, p=DEFAULT_EXPONENT, eps=0.0):
    """``sum_e w_e (z_e**2 + eps**2) ** (p/2)`` over the last axis of ``z`` (differences)."""
    z = np.asarray(z, float)
    return np.sum(w * (z * z + eps * eps) ** (0.5 * p), axis=-1)


def irls_weights(z, p=DEFAULT_EXPONENT, eps=0.0):
    """Curvature ``c(z0) = (p/2) (z0**2 + eps**2) ** (p/2 - 1)`` of the MM majorizer.

    With ``eps = 0`` and ``z0 = 0`` the weight is infinite for ``p < 2``: use
    ``eps > 0`` in iterations.
    """
    z = np.asarray(z, float)
    return 0.5 * p * (z * z + eps * eps) ** (0.5 * p - 1.0)
