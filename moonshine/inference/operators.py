"""Streamed normal equations and matrix-free solves (DESIGN.md, "Scale").

**Which path.**  The normal-equation path (:mod:`.gaussian`, :mod:`.sparse`) holds the
dense ``n_pix x n_pix`` matrix ``A^T C0^-1 A``.  Rule (:func:`solver_path`): it is used
while ``8 n_pix**2`` bytes (one such matrix) fit the memory budget (default 4 GB,
``n_pix <= 22,360``); the Cholesky solve then holds about four matrices of that size at
its peak (the Gram, the dense prior, the factor, and for ``auto`` the eigenvectors).
Beyond it, the *matrix-free* path below never forms the matrix: workers hold one row
block of ``A`` and a block of at most ``VECTOR_BYTES`` of vectors; the client holds a
few ``n_pix``-vectors and the ``n_pix x k`` Nystrom factor.

**Where A lives.**  The transfer stage stores ``A`` (HDF5, read once per operator
product; 8 bytes per entry, so about 100 GB at 1 degree over a decade of 190,000 rows).
A source that recomputes each row from the geometry instead (:class:`KernelRows`) needs
no disk but costs a whole transfer per product (at 1 degree, about 18 ms per row against
0.5 ms to read and apply a stored row on these machines, ``bench/bench_scale.py``); the
pipeline does not use it.

**Products.**  Rows are split into tasks (:func:`row_groups`; with bins, whole bins
per task) by rules that depend only on the problem, each task streams its rows in
blocks of about 32 MiB and returns ``A_g^T C_g^-1 A_g X``; the client sums the task
results in task order.  Tasks work on fresh C-ordered copies of their inputs, so a
local run and a Dask run do the same floating-point operations on the same memory
layouts: their results are identical (bitwise on one machine), iterative solves
included.  With bins (the marginalized likelihood of :mod:`.marginal`) a first pass
factors every bin's ``C_i = A_i Sigma_t A_i^T + eta^2 I = R_i R_i^T`` once; products
then apply ``A_i^T R_i^-T R_i^-1 A_i`` bin by bin (per-bin whitening in the product).

**Solver.**  Preconditioned CG on ``M = A^T C0^-1 A + alpha Q'``
(:func:`block_pcg`: independent CG recurrences for several right-hand sides sharing
each product, because a pass over ``A`` costs the same for one vector or many and
``scipy.sparse.linalg.cg`` takes one).  Preconditioner (:class:`NystromPrior`): a
rank-``k`` randomized Nystrom approximation ``U diag(lam) U^T`` of ``A^T C0^-1 A``
from one block product (Tropp, Yurtsever, Udell & Cevher 2017, SIAM J. Matrix Anal.
Appl. 38, 1454, Alg. 3; as a preconditioner: Frangella, Tropp & Udell 2023, SIAM J.
Matrix Anal. Appl. 44, 718), plus the sparse prior term ``S`` exactly:
``P = S + U diag(lam) U^T``, applied by the Woodbury identity with a sparse LU of
``S``.  The data see only a few hundred smooth modes, which the Nystrom factor
captures, and ``S`` handles the rest: on an earth-year-sized problem (2,250 pixels,
19,000 rows) CG reaches a relative residual of 1e-10 in 5 products with ``k = 400``
(22 with ``k = 100``) instead of 437 unpreconditioned.

**Gaussian prior** (:func:`gaussian_posterior_cg`): the mean solves ``M x = A^T C0^-1 y``.
Posterior std: ``sigma_b sqrt(diag(P^-1))`` with ``P = alpha Q' + U diag(lam) U^T``
the preconditioner itself, i.e. the exact posterior of the rank-``k`` Nystrom
approximation of the likelihood.  Its diagonal is exact and cheap: Woodbury, plus
``diag((alpha Q')^-1)`` by selected inversion of the sparse factor (Takahashi's
equations, :func:`sparse_inverse_diagonal`, as for GMRF marginal variances).  Since
``U diag(lam) U^T <= A^T C0^-1 A``, it is an upper bound on the exact std; the gap
closes as ``k`` grows (measured against the Cholesky value in
``tests/test_operators.py``).  ``strength='auto'``: type-II maximum likelihood as on
the normal path, found by MacKay's fixed point (MacKay 1992, Neural Comput. 4, 415;
Bishop 2006, Eq. 3.92, generalized to a prior ``alpha Q'``): the evidence is
stationary where ``alpha = n_bands gamma / sum_b x_b^T Q' x_b / sigma_b^2``,
``gamma = n_pix - alpha tr(M^-1 Q')``, solved by secant steps in ``log alpha``.  The
trace is *probed* (Tang & Saad 2012, Numer. Linear Algebra Appl. 19, 485; random
signs as in Bekas, Kokiopoulou & Saad 2007, Appl. Numer. Math. 57, 1214): pixels
are coloured so that same-colour pixels are at least ``d = 8`` grid steps apart
(:func:`probing_colors`); one probe ``v_c = s * 1[colour = c]`` per colour, solved
with the means in one batched CG per step, gives ``tr(Q' M^-1) ~ sum_c v_c^T Q'
M^-1 v_c``.  The evidence value itself (a log-determinant) is not computed here.

**Sparse prior** (:func:`sparse_map_cg`): the MM-IRLS of :mod:`.sparse` with each step's
system solved by the same preconditioned CG, warm-started from the current map (CG
decreases the quadratic majorizer monotonically from its start, so the objective
still never increases), the Nystrom factor reused and only the sparse part
refactored; ``auto`` uses the discrepancy search of :mod:`.sparse` unchanged.
"""

import os
import time
import warnings
from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.linalg as sl
import scipy.sparse as sp

from ..executor import LocalExecutor, default_task_rows
from .gaussian import (
    AUTO_STRENGTHS,
    DEFAULT_RIDGE,
    GaussianPosterior,
    NormalEquations,
    _as_bands,
    ridge_of,
    sparse_prior_precision,
    strength_scale,
)
from .marginal import bin_factor
from .priors import DEFAULT_EXPONENT, gaussian_precision, irls_weights
from .sparse import DEFAULT_EPS_REL, DEFAULT_SEARCH_ITER, SparseMAP, _BandIRLS, band_maps
from .unseen import symmetric_factor

#: Memory budget of the normal-equation path, bytes (one n_pix x n_pix float64 matrix).
DEFAULT_MEMORY_BUDGET = 4e9
#: Bytes of A read per block inside a task, and per task; bytes of one block of
#: vectors in a product (wider blocks are applied in several passes).
BLOCK_BYTES = 2**25
PRODUCT_TASK_BYTES = 2**28
VECTOR_BYTES = 2**26
#: Nystrom rank of the preconditioner, CG tolerance (relative residual) and cap.
DEFAULT_RANK = 400
DEFAULT_RTOL = 1e-10
DEFAULT_MAXITER = 2000
#: Probing distance (grid steps) of the trace in the auto strength.
DEFAULT_PROBE_DISTANCE = 8


# --- rules ------------------------------------------------------------------------------

def solver_path(n_pix, budget=DEFAULT_MEMORY_BUDGET):
    """``'normal'`` if one dense ``n_pix x n_pix`` float64 matrix fits ``budget`` bytes,
    else ``'matrix-free'``."""
    return "normal" if 8.0 * n_pix**2 <= budget else "matrix-free"


def matrix_free_bytes(n_pix, rank=DEFAULT_RANK):
    """Peak client memory of the matrix-free solve, bytes: :meth:`GramOperator.nystrom`
    holds five ``n_pix x rank`` float64 arrays at once (test vectors, their product, the
    triangular solve, and the SVD's copy and factor)."""
    return 5 * 8.0 * n_pix * min(rank, n_pix)


# --- sources of rows of A -------------------------------------------------------------

@dataclass
class ArrayRows:
    """Rows of an in-memory ``A`` (tests and small problems; shipped whole to workers)."""

    A: np.ndarray

    @property
    def shape(self):
        return self.A.shape

    def __call__(self, rows):
        return np.asarray(self.A[rows], dtype=float)


_H5 = {}


@dataclass(frozen=True)
class H5Rows:
    """Rows of a 2-D HDF5 dataset, opened read-only once per process (picklable)."""

    path: str
    dataset: str
    shape: tuple

    def __call__(self, rows):
        import h5py

        st = os.stat(self.path)
        key = (self.path, st.st_ino, st.st_mtime_ns)
        if key not in _H5:
            _H5[key] = h5py.File(self.path, "r")
        return np.asarray(_H5[key][self.dataset][rows], dtype=float)


@dataclass
class KernelRows:
    """Rows of the earthshine ``A`` recomputed from the geometry of its (kept) times.

    ``geometry``: dict of :data:`moonshine.executor.GEOMETRY_KEYS` arrays, one row per
    row of ``A``; ``kernel``: :class:`moonshine.executor.EarthshineKernel`.
    """

    geometry: dict
    kernel: object

    @property
    def shape(self):
        return (len(self.geometry["sun_km"]), self.kernel.n_pix)

    def __call__(self, rows):
        return self.kernel.rows({k: v[rows] for k, v in self.geometry.items()})[0]


def close_files():
    """Close the HDF5 files :class:`H5Rows` opened in this process."""
    for f in _H5.values():
        f.close()
    _H5.clear()


def as_source(A):
    """A row source for ``A``: numpy array, h5py dataset, or a source already."""
    import h5py

    if isinstance(A, (ArrayRows, H5Rows, KernelRows)):
        return A
    if isinstance(A, h5py.Dataset):
        return H5Rows(os.path.abspath(A.file.filename), A.name, tuple(A.shape))
    if isinstance(A, np.ndarray):
        return ArrayRows(A)
    if callable(A) and hasattr(A, "shape"):
        return A
    raise TypeError(f"cannot read rows from {type(A).__name__}")


# --- partition into tasks ---------------------------------------------------------------

def block_rows(n_pix, block_bytes=BLOCK_BYTES):
    """Rows per read inside a task (about ``block_bytes`` of float64)."""
    return default_task_rows(n_pix, block_bytes)


def row_groups(n_rows, n_pix, bins=None, rows_per_task=None):
    """Task items ``(start, stop, bin_bounds)``: contiguous row ranges.

    Without ``bins`` the ranges have ``rows_per_task`` rows (default: 256 MiB of
    ``A``); with ``bins`` (non-decreasing, one per row) each task holds whole bins,
    about ``rows_per_task`` rows, and ``bin_bounds`` are the bins' row offsets within it.
    Depends only on the problem, never on the executor.
    """
    step = int(rows_per_task or default_task_rows(n_pix, PRODUCT_TASK_BYTES))
    if bins is None:
        return [(lo, min(lo + step, n_rows), None) for lo in range(0, n_rows, step)]
    bins = np.asarray(bins)
    if len(bins) != n_rows:
        raise ValueError(f"bins has {len(bins)} entries for {n_rows} rows")
    if np.any(np.diff(bins) < 0):
        raise ValueError("bins must be non-decreasing (rows in time order) on the streamed path")
    edges = np.concatenate([[0], np.flatnonzero(np.diff(bins)) + 1, [n_rows]])
    items, first = [], 0
    for k in range(1, len(edges)):
        if edges[k] - edges[first] >= step or k == len(edges) - 1:
            items.append((int(edges[first]), int(edges[k]), edges[first:k + 1] - edges[first]))
            first = k
    return items


def _blocks(start, stop, bounds, block):
    """Contiguous reads ``(lo, hi, [bin bounds within the read])`` covering a task."""
    if bounds is None:
        for lo in range(start, stop, block):
            yield lo, min(lo + block, stop), None
        return
    k = 0
    while k < len(bounds) - 1:
        j = k + 1
        while j < len(bounds) - 1 and bounds[j + 1] - bounds[k] <= block:
            j += 1
        yield start + bounds[k], start + bounds[j], bounds[k:j + 1] - bounds[k]
        k = j


# --- tasks (module level: picklable) ----------------------------------------------------
# Tasks copy their inputs into fresh C-ordered arrays: a local task would otherwise get
# views (strided slices) where a Dask task gets unpickled copies, and numpy and BLAS may
# sum in another order for another memory layout.  With copies, local and Dask runs
# perform the same floating-point operations on the same layouts: identical results.

def _fresh(a):
    return np.array(a, dtype=float, order="C", copy=True)


def _prepass_task(item, *, source, block, cov=None):
    """Right-hand sides, ``y^T C^-1 y``, ``diag(A^T C^-1 A)``, column sums, bin factors."""
    (start, stop, bounds), y = item
    y = _fresh(y)
    n_pix = source.shape[1]
    Wz = np.zeros((n_pix, y.shape[0]))
    zz = np.zeros(y.shape[0])
    diag = np.zeros(n_pix)
    colsum = np.zeros(n_pix)
    logdet, factors = 0.0, []
    if cov is not None:
        cov = {k: (v if k == "eta" or v is None else _fresh(v)) for k, v in cov.items()}
    for lo, hi, bb in _blocks(start, stop, bounds, block):
        Ab = _fresh(source(slice(lo, hi)))
        yb = _fresh(y[:, lo - start:hi - start].T)
        colsum += Ab.sum(axis=0)
        if bb is None:
            W, z = Ab, yb
        else:
            W, z = np.empty_like(Ab), np.empty_like(yb)
            for a, b in zip(bb[:-1], bb[1:], strict=True):
                R = bin_factor(Ab[a:b], cov["eta"], cov.get("sigma_t"), cov.get("factor"))
                W[a:b] = sl.solve_triangular(R, Ab[a:b], lower=True, check_finite=False)
                z[a:b] = sl.solve_triangular(R, yb[a:b], lower=True, check_finite=False)
                logdet += 2.0 * float(np.sum(np.log(np.diag(R))))
                factors.append(R)
        Wz += W.T @ z
        zz += np.einsum("mb,mb->b", z, z)
        diag += np.einsum("mp,mp->p", W, W)
    return Wz, zz, diag, colsum, logdet, factors


def _matmat_task(item, *, source, block, X):
    """``A_g^T C_g^-1 A_g X`` for one task's rows (``item = ((start, stop, bounds), R_list)``)."""
    (start, stop, bounds), factors = item
    X = _fresh(X)
    out = np.zeros_like(X)
    f = 0
    for lo, hi, bb in _blocks(start, stop, bounds, block):
        Ab = _fresh(source(slice(lo, hi)))
        U = Ab @ X
        if bb is not None:
            for a, b in zip(bb[:-1], bb[1:], strict=True):
                R = _fresh(factors[f])
                f += 1
                U[a:b] = sl.solve_triangular(
                    R, sl.solve_triangular(R, U[a:b], lower=True, check_finite=False),
                    lower=True, trans="T", check_finite=False)
        out += Ab.T @ U
    return out


def _forward_task(item, *, source, block, X):
    start, stop, _ = item
    X = _fresh(X)
    return np.concatenate([_fresh(source(slice(lo, hi))) @ X
                           for lo, hi, _ in _blocks(start, stop, None, block)])


def _gram_task(item, *, source, block):
    """Lower-triangle Gram, ``W^T z``, ``z^T z`` of one task's rows (normal path)."""
    from .gaussian import _GramAccumulator

    (start, stop, _), y = item
    y = _fresh(y)
    acc = _GramAccumulator(source.shape[1], y.shape[0])
    for lo, hi, _ in _blocks(start, stop, None, block):
        acc.add(_fresh(source(slice(lo, hi))), _fresh(y[:, lo - start:hi - start].T))
    return acc.G, acc.Wz, acc.zz, acc.n_obs


# --- passes over A -----------------------------------------------------------------------

def normal_equations(executor, A, y, sigma=None, *, rows_per_task=None):
    """:class:`.gaussian.NormalEquations` (white noise) accumulated by independent tasks.

    Same result as ``accumulate(row_chunks(A), y, sigma)`` up to the order of the
    floating-point sums; identical across executors.  Each task returns one Gram
    matrix (``8 n_pix**2`` bytes), summed on the client in task order.
    """
    executor = executor or LocalExecutor()
    src = as_source(A)
    y = _as_bands(y)
    n_rows, n_pix = src.shape
    sigma = np.ones(y.shape[0]) if sigma is None else np.broadcast_to(
        np.asarray(sigma, float), (y.shape[0],)).copy()
    items = [(g, y[:, g[0]:g[1]]) for g in row_groups(n_rows, n_pix, None, rows_per_task)]
    G = np.zeros((n_pix, n_pix), order="F")
    Wz, zz, n = np.zeros((n_pix, y.shape[0])), np.zeros(y.shape[0]), 0
    for g, wz, z2, m in executor.map(_gram_task, items, source=executor.scatter(src),
                                     block=block_rows(n_pix)):
        G += g
        Wz += wz
        zz += z2
        n += m
    G = np.tril(G)
    G += np.tril(G, -1).T
    return NormalEquations(np.ascontiguousarray(G), Wz, zz, n, sigma)


def forward(executor, A, X, *, rows_per_task=None):
    """``A @ X`` (``(n_rows,)`` or ``(n_rows, k)``), streamed by row tasks."""
    executor = executor or LocalExecutor()
    src = as_source(A)
    X = np.asarray(X, float)
    n_rows, n_pix = src.shape
    parts = executor.map(_forward_task, row_groups(n_rows, n_pix, None, rows_per_task),
                         source=executor.scatter(src), block=block_rows(n_pix),
                         X=executor.scatter(X))
    return np.concatenate(list(parts))


class GramOperator:
    """``A^T C0^-1 A`` as an operator: each product is one streamed pass over ``A``.

    ``@`` / :meth:`matmat` take ``(n_pix,)`` or ``(n_pix, k)`` (more than
    ``VECTOR_BYTES`` of vectors take several passes); :meth:`diagonal` is exact (from
    the first pass); ``passes`` and ``seconds`` count the passes and their time.
    """

    def __init__(self, executor, source, items, factors, diag, block):
        self.executor, self.items, self.block = executor, items, block
        self.source = executor.scatter(source)
        self.factors = factors  # per task: list of bin Cholesky factors, or None
        self._diag = diag
        self.shape = (len(diag), len(diag))
        self.passes, self.seconds = 0, 0.0
        self._nystrom = {}

    def diagonal(self):
        return self._diag

    def matmat(self, X):
        X = np.asarray(X, float)
        t0 = time.perf_counter()
        X2 = X.reshape(len(X), -1)
        # At most VECTOR_BYTES of vectors per pass, so a worker holds a bounded block of
        # vectors and results whatever the number of columns (e.g. the Nystrom pass).
        width = max(1, VECTOR_BYTES // (8 * len(X)))
        out = np.empty_like(X2)
        for c in range(0, X2.shape[1], width):
            Xh = self.executor.scatter(np.ascontiguousarray(X2[:, c:c + width]))
            acc = None
            for part in self.executor.map(_matmat_task, list(zip(self.items, self.factors,
                                                                  strict=True)),
                                          source=self.source, block=self.block, X=Xh):
                acc = part if acc is None else acc + part
            out[:, c:c + width] = acc
            self.passes += 1
        self.seconds += time.perf_counter() - t0
        return out.reshape(X.shape)

    __matmul__ = matmat

    def nystrom(self, rank=DEFAULT_RANK, seed=0):
        """Randomized Nystrom factor ``(U, lam)``, ``A^T C0^-1 A ~ U diag(lam) U^T``.

        One product with ``rank`` Gaussian test vectors (Tropp et al. 2017, Alg. 3,
        with the stabilizing shift ``nu``); cached per ``(rank, seed)``.
        """
        n = self.shape[0]
        rank = int(min(rank, n))
        if (rank, seed) not in self._nystrom:
            Om, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((n, rank)))
            Y = self.matmat(Om)
            nu = np.sqrt(n) * np.finfo(float).eps * np.linalg.norm(Y, 2)
            Y += nu * Om
            C = sl.cholesky(Om.T @ Y, lower=True, check_finite=False)
            B = sl.solve_triangular(C, Y.T, lower=True, check_finite=False).T
            U, s, _ = sl.svd(B, full_matrices=False, check_finite=False)
            self._nystrom[(rank, seed)] = (U, np.maximum(s**2 - nu, 0.0))
        return self._nystrom[(rank, seed)]


@dataclass
class StreamedNormalEquations(NormalEquations):
    """The matrix-free analogue of :class:`.gaussian.NormalEquations`.

    Same fields and meaning, but ``AtA`` is a :class:`GramOperator` (products only);
    ``coverage``: column sums of ``A`` (unwhitened).  ``dataclasses.replace`` on
    ``Aty``, ``yty``, ``sigma`` selects right-hand sides, as for the dense class.
    """

    coverage: np.ndarray | None = None

    def __add__(self, other):
        raise TypeError("streamed normal equations are built in one pass; they do not add")

    def chi2(self, x, band=None):
        """``(y_b - A x_b)^T C0^-1 (y_b - A x_b)`` (one pass over ``A``)."""
        if band is not None:
            x = np.asarray(x, float)
            return float(self.yty[band] - 2.0 * x @ self.Aty[:, band] + x @ (self.AtA @ x))
        x = np.atleast_2d(x)
        Hx = self.AtA @ x.T
        return self.yty - 2.0 * np.einsum("bi,ib->b", x, self.Aty) + np.einsum("bi,ib->b", x, Hx)


def streamed_normal_equations(executor, A, y, sigma=None, *, bins=None, eta=None,
                              sigma_t=None, factor=None, rows_per_task=None):
    """:class:`StreamedNormalEquations` from one pass over ``A``.

    White noise (``C0 = I``, per-band ``sigma``) unless ``bins`` is given: then the
    marginalized likelihood of :mod:`.marginal` (``eta`` white-noise std in data
    units, ``sigma_t`` dense or ``factor`` F with ``Sigma_t = F F^T``; ``sigma = 1``),
    with ``bins`` non-decreasing.  ``A``: array, h5py dataset or row source.
    """
    executor = executor or LocalExecutor()
    src = as_source(A)
    y = _as_bands(y)
    n_rows, n_pix = src.shape
    cov = None
    if bins is not None:
        if (sigma_t is None) == (factor is None) or eta is None:
            raise ValueError("marginalized: give eta and exactly one of sigma_t, factor")
        cov = {"eta": float(eta), "factor": None if factor is None else executor.scatter(
            np.asarray(factor, float)), "sigma_t": None if sigma_t is None else
            executor.scatter(np.asarray(sigma_t, float))}
        sigma = np.ones(y.shape[0])
    elif sigma is None:
        sigma = np.ones(y.shape[0])
    sigma = np.broadcast_to(np.asarray(sigma, float), (y.shape[0],)).copy()
    groups = row_groups(n_rows, n_pix, bins, rows_per_task)
    block = block_rows(n_pix)
    src_h = executor.scatter(src)
    Wz, zz = np.zeros((n_pix, y.shape[0])), np.zeros(y.shape[0])
    diag, colsum, logdet, factors = np.zeros(n_pix), np.zeros(n_pix), 0.0, []
    # cov holds futures on Dask; pass it only where used so local runs pickle nothing.
    extra = {} if cov is None else {"cov": cov}
    for wz, z2, d, c, ld, fs in executor.map(
            _prepass_task, [(g, y[:, g[0]:g[1]]) for g in groups], source=src_h, block=block,
            **extra):
        Wz += wz
        zz += z2
        diag += d
        colsum += c
        logdet += ld
        factors.append(fs if bins is not None else None)
    op = GramOperator(executor, src, groups, factors, diag, block)
    return StreamedNormalEquations(op, Wz, zz, n_rows, sigma, logdet, coverage=colsum)


# --- conjugate gradients -------------------------------------------------------------------

@dataclass
class CGInfo:
    """Per column: iterations, final relative residual, and the largest Ritz value of
    the preconditioned operator (from the CG coefficients: the Lanczos tridiagonal,
    Saad 2003, Sec. 6.7.3); total products; whether every column converged."""

    iterations: np.ndarray
    residual: np.ndarray
    ritz_max: np.ndarray
    products: int
    converged: bool


def _ritz_max(steps, betas):
    """Largest eigenvalue of the Lanczos matrix of one CG run (``steps`` = CG alphas)."""
    from scipy.linalg import eigvalsh_tridiagonal

    a, b = np.asarray(steps), np.asarray(betas[:len(steps) - 1])
    if not len(a):
        return np.nan
    d = 1.0 / a
    d[1:] += b / a[:-1]
    return float(eigvalsh_tridiagonal(d, np.sqrt(b) / a[:-1])[-1])


def block_pcg(apply, B, X0=None, precond=None, rtol=DEFAULT_RTOL, maxiter=DEFAULT_MAXITER,
              R0=None):
    """Independent preconditioned CG recurrences for the columns of ``B`` (Hestenes &
    Stiefel 1952; Saad 2003, Alg. 9.1), sharing every ``apply`` of the SPD operator.

    ``apply(P)`` and ``precond(R)`` act on ``(n, k)`` blocks; a column stops when its
    residual norm is below ``rtol`` (scalar or per column) times the norm of its
    right-hand side; it is then left out of the products.  ``X0`` warm start;
    ``R0 = B - apply(X0)`` if known (saves one product).  Returns ``(X, CGInfo)``.
    """
    B = np.asarray(B, float)
    vec = B.ndim == 1
    B = B.reshape(len(B), -1)
    k = B.shape[1]
    precond = precond or (lambda R: R)
    X = np.zeros_like(B) if X0 is None else np.array(np.asarray(X0, float).reshape(B.shape))
    products = 0
    if R0 is not None:
        R = np.array(np.asarray(R0, float).reshape(B.shape))
    elif X0 is None or not np.any(X):
        R = B.copy()
    else:
        R = B - apply(X)
        products += 1
    bnorm = np.linalg.norm(B, axis=0)
    target = np.broadcast_to(np.asarray(rtol, float), (k,)) * np.where(bnorm > 0, bnorm, 1.0)
    rnorm = np.linalg.norm(R, axis=0)
    active = rnorm > target
    its = np.zeros(k, int)
    steps, betas = [[] for _ in range(k)], [[] for _ in range(k)]
    Z = precond(R[:, active]) if active.any() else R[:, active]
    P = np.zeros_like(B)
    P[:, active] = Z
    rz = np.zeros(k)
    rz[active] = np.einsum("ij,ij->j", R[:, active], Z)
    for _ in range(maxiter):
        if not active.any():
            break
        a = np.flatnonzero(active)
        AP = apply(P[:, a])
        products += 1
        step = rz[a] / np.einsum("ij,ij->j", P[:, a], AP)
        X[:, a] += step * P[:, a]
        R[:, a] -= step * AP
        its[a] += 1
        for j, v in zip(a, step, strict=True):
            steps[j].append(v)
        rnorm[a] = np.linalg.norm(R[:, a], axis=0)
        still = rnorm[a] > target[a]
        active[a[~still]] = False
        a = a[still]
        if not len(a):
            break
        Z = precond(R[:, a])
        rz_new = np.einsum("ij,ij->j", R[:, a], Z)
        beta = rz_new / rz[a]
        for j, v in zip(a, beta, strict=True):
            betas[j].append(v)
        P[:, a] = Z + beta * P[:, a]
        rz[a] = rz_new
    ritz = np.array([_ritz_max(steps[j], betas[j]) for j in range(k)])
    info = CGInfo(its, rnorm / np.where(bnorm > 0, bnorm, 1.0), ritz, products,
                  not active.any())
    return (X[:, 0] if vec else X), info


class NystromPrior:
    """Preconditioner ``P^-1`` for ``H + S``: ``P = S + U diag(lam) U^T`` by Woodbury.

    ``S`` sparse SPD (the prior term, factored ``S = L D L^T`` by SuperLU without
    pivoting), ``(U, lam)`` the Nystrom factor of ``H`` (:meth:`GramOperator.nystrom`)::

        P^-1 = S^-1 - S^-1 U K^-1 U^T S^-1,   K = diag(1/lam) + U^T S^-1 U

    ``U diag(lam) U^T <= H`` (a Nystrom approximation never exceeds the matrix), so
    ``P <= H + S`` and ``diag(P^-1)`` bounds ``diag((H + S)^-1)`` from above.
    """

    def __init__(self, S, U, lam):
        keep = lam > 1e-14 * max(float(lam.max()), 1e-300) if len(lam) else lam > 0
        U, lam = U[:, keep], lam[keep]
        self.lu = symmetric_factor(S)
        self.U = U
        self.SU = self.lu.solve(np.asfortranarray(U)) if U.shape[1] else U
        K = np.diag(1.0 / lam) + U.T @ self.SU
        self.K = sl.cholesky(0.5 * (K + K.T), lower=True, check_finite=False)

    def __call__(self, R):
        s = self.lu.solve(np.asfortranarray(R))
        if not self.U.shape[1]:
            return s
        return s - self.SU @ sl.cho_solve((self.K, True), self.U.T @ s, check_finite=False)

    def inverse_diagonal(self):
        """Exact ``diag(P^-1)``: selected inversion of ``S`` minus the Woodbury term."""
        d = sparse_inverse_diagonal(self.lu)
        if self.U.shape[1]:
            W = sl.solve_triangular(self.K, self.SU.T, lower=True, check_finite=False)
            d = d - np.einsum("ki,ki->i", W, W)
        return d


def sparse_inverse_diagonal(lu):
    """``diag(S^-1)`` of a sparse SPD ``S`` from its SuperLU factor (no pivoting).

    Takahashi's equations (Takahashi, Fagan & Chen 1973; Erisman & Tinney 1975,
    Commun. ACM 18, 177), the selected inversion that gives GMRF marginal variances
    (Rue & Martino 2007, J. Stat. Plan. Inference 137, 3177): with ``S = L D L^T``,
    ``Z = S^-1`` on the filled pattern of ``L`` obeys, column by column from the last,
    ``Z_ji = -sum_k L_ki Z_kj`` and ``Z_ii = 1/D_i - sum_k L_ki Z_ki`` over the
    below-diagonal rows ``k`` of column ``i``.  ``lu``: :func:`.unseen.symmetric_factor`.
    """
    if not np.array_equal(lu.perm_r, lu.perm_c):
        raise ValueError("the factor pivoted: factor with diag_pivot_thresh=0, SymmetricMode")
    L = sp.csc_matrix(sp.tril(lu.L, -1, format="csc"))
    L.sort_indices()
    z = _takahashi(L.indptr.astype(np.int64), L.indices.astype(np.int64), L.data,
                   lu.U.diagonal().astype(float))
    out = np.empty_like(z)
    out[np.argsort(lu.perm_c)] = z
    return out


@numba.njit(cache=True)
def _takahashi(indptr, indices, data, d):
    """Diagonal of ``(L D L^T)^-1``; ``L`` strictly lower, CSC with sorted rows."""
    n = len(d)
    z = np.zeros(len(data))  # Z on the strictly-lower pattern of L
    zd = np.zeros(n)
    pos = np.full(n, -1, np.int64)  # row -> offset within the current column
    acc = np.zeros(n)
    for i in range(n - 1, -1, -1):
        lo, hi = indptr[i], indptr[i + 1]
        for a in range(lo, hi):
            pos[indices[a]] = a - lo
            acc[a - lo] = 0.0
        # acc_j = sum_k L_ki Z_kj over k in column i: visit each column k once; its
        # pattern holds every later row j of column i (the filled graph's clique).
        for b in range(lo, hi):
            k, lki = indices[b], data[b]
            acc[b - lo] += lki * zd[k]
            found = 0
            for c in range(indptr[k], indptr[k + 1]):
                p = pos[indices[c]]
                if p >= 0:
                    acc[p] += lki * z[c]
                    acc[b - lo] += data[lo + p] * z[c]
                    found += 1
            if found != hi - b - 1:
                raise ValueError("factor pattern is not closed under fill")
        s = 0.0
        for a in range(lo, hi):
            z[a] = -acc[a - lo]
            s += data[a] * z[a]
            pos[indices[a]] = -1
        zd[i] = 1.0 / d[i] - s
    return zd


# --- probing ------------------------------------------------------------------------------

def probing_colors(adjacency, distance=DEFAULT_PROBE_DISTANCE):
    """Greedy colouring with any two same-colour pixels at least ``distance`` graph steps
    apart.  ``adjacency``: sparse ``(n, n)`` whose pattern links neighbouring pixels (the
    prior precision ``Q`` will do).  Returns ``(n,)`` colour indices.
    """
    A = sp.csr_matrix(adjacency, dtype=bool)
    A = (A + sp.eye(A.shape[0], dtype=bool, format="csr")).astype(np.int8)
    ball = A.copy()
    for _ in range(max(0, int(distance) - 2)):
        ball = ((ball @ A) > 0).astype(np.int8)
    ball = ball.tocsr()
    colors = np.full(A.shape[0], -1, np.int64)
    ind, ptr = ball.indices, ball.indptr
    for i in range(A.shape[0]):
        used = colors[ind[ptr[i]:ptr[i + 1]]]
        used = np.unique(used[used >= 0])
        gaps = np.flatnonzero(used != np.arange(len(used)))
        colors[i] = gaps[0] if len(gaps) else len(used)
    return colors


def probe_vectors(colors, seed=0):
    """Probes ``(n, n_colors)``: ``v_c = s * 1[colour = c]``, random signs ``s``."""
    n = len(colors)
    s = np.random.default_rng(seed).choice([-1.0, 1.0], n)
    V = np.zeros((n, int(colors.max()) + 1))
    V[np.arange(n), colors] = s
    return V


# --- Gaussian prior ----------------------------------------------------------------------

@dataclass
class CGGaussianPosterior(GaussianPosterior):
    """:class:`.gaussian.GaussianPosterior` plus the matrix-free diagnostics.

    ``kappa``: largest eigenvalue of ``P^-1 M`` (Ritz value of the final CG; the
    smallest is 1 since ``P <= M``), so ``M^-1 <= P^-1 <= kappa M^-1`` and the exact
    std lies in ``[std / sqrt(kappa), std]``: a certificate of the std approximation.
    NaN with ``strength: auto``, whose final CG starts from the search's converged
    solution and stops within a few iterations: a Ritz value that early falls far below
    the largest eigenvalue (measured: 1 against 1.3e6), and would certify a std 400 times
    too large.
    """

    cg_iterations: list = field(default_factory=list)
    products: int = 0
    strength_method: str = ""
    std_method: str = ""
    kappa: float = float("nan")


#: Smallest strength of the matrix-free Gaussian solve (fixed, or the low end of the
#: evidence search; the dense path's grid reaches 1e-8).  Below it the Woodbury form of
#: the preconditioner loses its positive definiteness to rounding (alpha Q' tiny beside
#: the Nystrom part: CG breaks down at 1e-9, and at 1e-8 on 120 dB data).
CG_MIN_STRENGTH = 1e-6


def gaussian_posterior_cg(ne, Q, strength="auto", *, ridge=DEFAULT_RIDGE, std=True,
                          rank=DEFAULT_RANK, rtol=DEFAULT_RTOL, maxiter=DEFAULT_MAXITER,
                          probe_distance=DEFAULT_PROBE_DISTANCE, probe_rtol=1e-6, seed=0,
                          alpha_tol=1e-3, max_alpha_iter=30, strength0=1e-2):
    """Posterior mean and std under the Gaussian prior, matrix-free (module docstring).

    ``ne``: :class:`StreamedNormalEquations`; ``Q`` sparse prior precision shape;
    ``strength``: ``'auto'`` (evidence fixed point from ``strength0``, secant steps in
    ``log alpha`` until they change it by less than ``alpha_tol``) or a dimensionless
    number, as in :func:`.gaussian.gaussian_posterior`.  Mean: CG to relative residual
    ``rtol``.  ``std``: ``sigma_b sqrt(diag(P^-1))`` of the rank-``rank`` Nystrom
    preconditioner (an upper bound that tightens with ``rank``).  The auto trace
    uses probes at ``probe_distance`` solved to ``probe_rtol``.  Returns
    :class:`CGGaussianPosterior` (``log_evidence`` None; ``curve``: the
    ``(strength, gamma)`` of each fixed-point step).
    """
    H = ne.AtA
    n, nb = ne.n_pix, ne.n_bands
    Qp, r = sparse_prior_precision(Q, ridge)
    scale = strength_scale(ne, Q)
    U, lam = H.nystrom(rank, seed)
    auto = isinstance(strength, str)
    if auto and strength != "auto":
        raise ValueError(f"strength must be 'auto' or a number, got {strength!r}")
    products0 = H.passes
    its, history = [], []

    def solve(alpha, B, X0, tol):
        prec = NystromPrior(alpha * Qp, U, lam)
        X, info = block_pcg(lambda P: H @ P + alpha * (Qp @ P), B, X0, prec, tol, maxiter)
        its.append(info.iterations.tolist())
        if not info.converged:
            warnings.warn(f"CG did not converge in {maxiter} iterations (relative residual "
                          f"{info.residual.max():.2e})", stacklevel=3)
        return X, prec, info

    if auto:
        V = probe_vectors(probing_colors(Q, probe_distance), seed)
        B = np.column_stack([ne.Aty, V])
        tol = np.r_[np.full(nb, rtol), np.full(V.shape[1], probe_rtol)]
        X = None

        def step(t):
            """``log(n_bands gamma / E) - log alpha`` at ``alpha = exp(t)`` (0 at the optimum)."""
            nonlocal X
            alpha = np.exp(t)
            X, _, _ = solve(alpha, B, X, tol)
            means, T = X[:, :nb], X[:, nb:]
            gamma = n - alpha * float(np.sum(V * (Qp @ T)))  # probed tr(Q' M^-1)
            energy = float(np.sum(np.einsum("ib,ib->b", means, Qp @ means) / ne.sigma**2))
            history.append((alpha / scale, gamma))
            with np.errstate(divide="ignore"):  # zero data: no energy, alpha to its bound
                return np.log(nb * max(gamma, 1e-12) / np.float64(energy)) - t

        lo, hi = (np.log(v * scale) for v in (CG_MIN_STRENGTH, AUTO_STRENGTHS[-1]))
        t0 = np.log(strength0 * scale)
        f0 = step(t0)
        t1 = float(np.clip(t0 + f0, lo, hi))  # a MacKay fixed-point step, then secant steps
        for _ in range(max_alpha_iter):
            f1 = step(t1)
            dt = -f1 * (t1 - t0) / (f1 - f0) if f1 != f0 else f1
            dt = float(np.clip(dt, -3.0, 3.0))
            t0, f0, t1 = t1, f1, float(np.clip(t1 + dt, lo, hi))
            if abs(t1 - t0) < alpha_tol:
                break
        else:
            warnings.warn("evidence fixed point did not converge", stacklevel=2)
        if t1 in (lo, hi):
            warnings.warn("evidence maximum at the edge of the strength grid "
                          f"({np.exp(t1) / scale:.3g})", stacklevel=2)
        alpha = float(np.exp(t1))
        X0 = X[:, :nb]
    else:
        if float(strength) < CG_MIN_STRENGTH:
            raise ValueError(f"reconstruction.strength: {float(strength):g} is below "
                             f"{CG_MIN_STRENGTH:g}, the smallest the matrix-free solver "
                             "(grids too large for the normal matrix) keeps stable; use auto "
                             "or a larger strength")
        alpha, X0 = float(strength) * scale, None
    X, prec, info = solve(alpha, ne.Aty, X0, rtol)
    x_std = None
    if std:
        x_std = ne.sigma[:, None] * np.sqrt(np.clip(prec.inverse_diagonal(), 0.0, None))[None, :]
    return CGGaussianPosterior(
        mean=X.T, std=x_std, strength=alpha / scale, alpha=alpha, lam=alpha / ne.sigma**2,
        ridge=r, log_evidence=None, curve=(np.array(history).T if history else None),
        cg_iterations=its, products=H.passes - products0,
        strength_method=("type-II maximum likelihood: evidence fixed point (MacKay), "
                         f"trace probed at distance {probe_distance}" if auto else "fixed"),
        std_method=f"diag of the rank-{U.shape[1]} Nystrom + prior inverse (upper bound)"
        if std else "",
        kappa=float(np.nanmax(info.ritz_max)) if X0 is None and info.iterations.any()
        else float("nan"))


# --- sparse prior -----------------------------------------------------------------------

class _BandIRLSCG(_BandIRLS):
    """MM-IRLS for one band with CG steps: ``sparse._BandIRLS`` with a streamed ``A^T A``.

    Its own ``chi2`` and ``step``; the set-up, objective, misfit and iteration are
    inherited.
    """

    def __init__(self, ne, b, D, w, p, eps, r, x_ref, rank, rtol, maxiter, seed):
        super().__init__(ne, b, D, w, p, eps, r, x_ref)
        self.rank, self.rtol, self.maxiter, self.seed = rank, rtol, maxiter, seed
        self._last = (self.x_ref.copy(), np.zeros_like(self.x_ref))
        self.cg_iterations = []

    def _Hd(self, x):
        """``A^T C0^-1 A (x - x_ref)`` (one pass), remembered for the last ``x``: the
        objective and the next CG start both need it."""
        if not np.array_equal(x, self._last[0]):
            self._last = (np.array(x), self.ne.AtA @ (x - self.x_ref))
        return self._last[1]

    def chi2(self, x):
        # About a reference map, as in sparse._BandIRLS: rounding offsets all values alike.
        d = x - self.x_ref
        return self.chi2_ref + d @ (self._Hd(x) - 2.0 * self.g_ref)

    def step(self, x, beta):
        c = irls_weights(self.D @ x, self.p, self.eps)
        n = len(x)
        S = 2.0 * beta * (gaussian_precision(self.D, self.w * c)
                          + self.r * sp.eye(n, format="csr"))
        U, lam = self.ne.AtA.nystrom(self.rank, self.seed)
        rhs = self.ne.Aty[:, self.b]
        R0 = rhs - (self.Hx_ref + self._Hd(x)) - S @ x
        xn, info = block_pcg(lambda P: self.ne.AtA @ P + S @ P, rhs, x, NystromPrior(S, U, lam),
                             self.rtol, self.maxiter, R0=R0)
        self.cg_iterations.append(int(info.iterations[0]))
        return xn


@dataclass
class CGSparseMAP(SparseMAP):
    """:class:`.sparse.SparseMAP` plus the CG iterations of every IRLS step, per band."""

    cg_iterations: list = field(default_factory=list)
    products: int = 0


def sparse_map_cg(ne, D, w, strength="auto", *, p=DEFAULT_EXPONENT, eps=None,
                  eps_rel=DEFAULT_EPS_REL, gaussian=None, gaussian_strength="auto",
                  ridge=DEFAULT_RIDGE, tol=1e-6, max_iter=100,
                  search_iter=DEFAULT_SEARCH_ITER, auto_rule="discrepancy",
                  rank=DEFAULT_RANK, rtol=1e-8, maxiter=DEFAULT_MAXITER, seed=0,
                  progress=None):
    """:func:`.sparse.sparse_map` on :class:`StreamedNormalEquations` (same arguments and
    result, plus ``rank``, ``rtol``, ``maxiter`` of the inner CG solves)."""
    Q = gaussian_precision(D, w)
    if gaussian is None:
        gaussian = gaussian_posterior_cg(ne, Q, gaussian_strength, ridge=ridge, std=False,
                                         rank=rank, seed=seed)
    r = ridge_of(Q, ridge)
    products0 = ne.AtA.passes
    out = band_maps(ne, D, w, Q, strength, p, eps, eps_rel, gaussian, tol, max_iter,
                    search_iter, auto_rule, lambda b, eps_b: _BandIRLSCG(
                        ne, b, D, w, p, eps_b, r, gaussian.mean[b], rank, rtol, maxiter,
                        seed), progress)
    irls = out.pop("irls")
    return CGSparseMAP(**out, gaussian=gaussian, cg_iterations=[i.cg_iterations for i in irls],
                       products=ne.AtA.passes - products0)
