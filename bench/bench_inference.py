"""Benchmark of the reconstruction library on an earth-year-sized synthetic problem.

    .venv/bin/python bench/bench_inference.py [--baseline-iters 3] [--sparse-auto]
                                              [--blas-threads 1]

Problem: 75 x 30 grid (2,250 pixels), 235 bins ("nights") of 81 rows (19,035
observations); each row is a Lambertian kernel cos(sun) cos(view) dOmega whose sun
and view directions turn slowly within a bin (smooth, nonnegative, correlated
rows like real earthshine geometry).  ``A`` is written to a temporary HDF5 file
and the library streams it in row chunks; baselines get ``A`` whole in memory.

Sections (seconds, peak traced memory, speed ratio vs baseline):
1. Gaussian: normal equations + evidence-chosen strength + mean and std,
   vs ``numpy.linalg.lstsq`` on ``[A; sqrt(alpha) W^1/2 D; sqrt(alpha r) I]``
   (mean only, at the same strength).
2. Sparse: 30 MM-IRLS iterations reusing ``A^T A``, vs an IRLS that rebuilds
   ``A^T A`` from ``A`` every iteration (``--baseline-iters`` measured, scaled to 30).
3. Marginalized clouds (Eq. 3): per-bin accumulation over 235 bins, serial vs a
   2-thread ``ThreadPoolExecutor``, exact dense ``Sigma_t`` and a rank-500 factor.

On a shared machine, multi-threaded OpenBLAS slows down badly when other
processes hold the cores (threads spin waiting for each other): ``--blas-threads 1``
sets ``OPENBLAS_NUM_THREADS`` before numpy loads.
"""

import argparse
import os
import resource
import sys
import tempfile
import time
import tracemalloc
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

if "--blas-threads" in sys.argv:  # must be set before numpy loads OpenBLAS
    os.environ["OPENBLAS_NUM_THREADS"] = sys.argv[sys.argv.index("--blas-threads") + 1]

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg as sl  # noqa: E402
from common import Peak  # noqa: E402  (also puts the repository on sys.path)

from moonshine.grids import LatLonGrid  # noqa: E402
from moonshine.inference import (  # noqa: E402
    accumulate,
    covariance_factor,
    exponential_covariance,
    gaussian_posterior,
    gaussian_precision,
    marginal_normal_equations,
    row_chunks,
    sparse_map,
)
from moonshine.inference.priors import irls_weights  # noqa: E402
from moonshine.metrics import psnr_db  # noqa: E402
from tests.geometry import _rot_z  # noqa: E402

N_BINS, ROWS_PER_BIN = 235, 81
MB = 2.0**20


class Section(Peak):
    """A timed block (:class:`common.Peak`) that prints its line and is remembered."""

    results = {}

    def __init__(self, name):
        self.name = name

    def __exit__(self, *exc):
        super().__exit__(*exc)
        Section.results[self.name] = self
        print(f"  {self.name:<44s} {self.seconds:8.2f} s   peak {self.peak_mb:8.1f} MB",
              flush=True)


def make_rows(grid, rng):
    """All rows: per bin a random sun and view direction, turning 0.75 deg per row."""
    sun, view = rng.normal(size=(2, N_BINS, 3))
    sun /= np.linalg.norm(sun, axis=-1, keepdims=True)
    view /= np.linalg.norm(view, axis=-1, keepdims=True)
    spin = _rot_z(np.radians(0.75) * np.arange(ROWS_PER_BIN))  # body turns under both
    N = grid.normals
    A = np.empty((N_BINS * ROWS_PER_BIN, grid.n_pix))
    for i in range(N_BINS):
        s = np.einsum("rij,j->ri", spin, sun[i])
        v = np.einsum("rij,j->ri", spin, view[i])
        rows = slice(i * ROWS_PER_BIN, (i + 1) * ROWS_PER_BIN)
        A[rows] = np.clip(s @ N.T, 0, None) * np.clip(v @ N.T, 0, None) * grid.solid_angle
    return A, np.repeat(np.arange(N_BINS), ROWS_PER_BIN)


def truth_map(grid, rng):
    c = rng.normal(size=(12, 3))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    x = 0.25 + (grid.normals @ c.T > 0.85) @ rng.uniform(0.1, 0.4, 12)
    return np.clip(x, 0, 1)


def baseline_irls(A, y, D, w, x0, beta, p, eps, r, iters):
    """IRLS that rebuilds A^T A from A every iteration (the naive implementation)."""
    x = x0.copy()
    for _ in range(iters):
        c = irls_weights(D @ x, p, eps)
        M = A.T @ A + 2 * beta * (gaussian_precision(D, w * c).toarray() + r * np.eye(len(x)))
        x = sl.cho_solve(sl.cho_factor(M, lower=True), A.T @ y)
    return x


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-iters", type=int, default=3,
                    help="IRLS baseline iterations actually run (time scaled to 30)")
    ap.add_argument("--sparse-auto", action="store_true", help="also time strength='auto'")
    ap.add_argument("--blas-threads", help="OPENBLAS_NUM_THREADS for this run")
    args = ap.parse_args()
    t_start = time.perf_counter()
    print(f"numpy {np.__version__}, {os.cpu_count()} cpus, "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}")

    rng = np.random.default_rng(2010)
    grid = LatLonGrid(75, 30)
    A, bins = make_rows(grid, rng)
    x_true = truth_map(grid, rng)
    y0 = A @ x_true
    sigma = y0.max() / 10 ** (60 / 20)
    y = y0 + sigma * rng.normal(size=y0.shape)
    D, w = grid.differences()
    Q = gaussian_precision(D, w)
    print(f"A: {A.shape[0]} x {A.shape[1]} ({A.nbytes / MB:.0f} MB), {N_BINS} bins, 60 dB")

    tmp = tempfile.TemporaryDirectory()
    path = Path(tmp.name) / "A.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("A", data=A, chunks=(ROWS_PER_BIN * 8, grid.n_pix))
    tracemalloc.start()

    print("\n1. Gaussian prior")
    with h5py.File(path, "r") as f:
        with Section("ours: normal equations (HDF5 stream)") as s_ne:
            ne = accumulate(row_chunks(f["A"], 2048), y, sigma)
    with Section("ours: auto strength + mean + std") as s_g:
        g = gaussian_posterior(ne, Q, "auto")
    with Section("ours: fixed strength, mean + std") as s_fixed:
        gaussian_posterior(ne, Q, g.strength)
    r = g.ridge
    with Section("baseline: lstsq on stacked system (mean)") as s_ls:
        S = np.vstack([A, np.sqrt(g.alpha) * (D.multiply(np.sqrt(w)[:, None])).toarray(),
                       np.sqrt(g.alpha * r) * np.eye(grid.n_pix)])
        rhs = np.concatenate([y, np.zeros(S.shape[0] - len(y))])
        x_ls = np.linalg.lstsq(S, rhs, rcond=None)[0]
        del S
    ours_g = s_ne.seconds + s_g.seconds
    print(f"  ours total (auto) {ours_g:.2f} s (target <= 10 s); "
          f"lstsq / ours = {s_ls.seconds / ours_g:.1f}x "
          f"(vs fixed: {s_ls.seconds / (s_ne.seconds + s_fixed.seconds):.1f}x)")
    print(f"  max |mean - lstsq| = {np.abs(g.mean[0] - x_ls).max():.2e}; "
          f"strength {g.strength:.3g}; PSNR {psnr_db(g.mean, x_true):.2f} dB; "
          f"median std {np.median(g.std):.3g}")

    print("\n2. Sparse prior (p = 0.8), 30 IRLS iterations")
    beta_strength = g.strength / 4
    with Section("ours: 30 MM-IRLS iterations") as s_sp:
        sp_res = sparse_map(ne, D, w, beta_strength, gaussian=g, tol=-1, max_iter=30)
    J = sp_res.objective[0]
    print(f"  objective {J[0]:.6g} -> {J[-1]:.6g}, non-increasing: "
          f"{bool(np.all(np.diff(J) <= 1e-15 * abs(J[0])))}; "
          f"PSNR {psnr_db(sp_res.x, x_true):.2f} dB")
    k = args.baseline_iters
    with Section(f"baseline: rebuild-from-A IRLS, {k} iterations") as s_bl:
        x_bl = baseline_irls(A, y, D, w, g.mean[0], sp_res.beta[0], 0.8, sp_res.eps[0],
                             r, k)
    with Section(f"ours: {k} iterations (for the comparison)"):
        sp_k = sparse_map(ne, D, w, beta_strength, gaussian=g, tol=-1, max_iter=k)
    per_iter_bl = s_bl.seconds / k
    print(f"  baseline scaled to 30 iterations: {30 * per_iter_bl:.1f} s; "
          f"baseline / ours = {30 * per_iter_bl / s_sp.seconds:.1f}x; "
          f"max |x_ours - x_baseline| after {k}: {np.abs(sp_k.x[0] - x_bl).max():.2e}")
    if args.sparse_auto:
        with Section("ours: sparse strength='auto' (Morozov)"):
            sa = sparse_map(ne, D, w, "auto", gaussian=g)
        print(f"  auto strength {sa.strength[0]:.3g}, {len(sa.search[0])} trials, "
              f"{sa.iterations[0]} final iterations, PSNR {psnr_db(sa.x, x_true):.2f} dB")

    print("\n3. Marginalized per-bin clouds (Eq. 3), 235 bins")
    Sigma_t = exponential_covariance(grid, 0.05, 10.0)
    eta = sigma
    with h5py.File(path, "r") as f:
        with Section("ours: serial, exact Sigma_t") as s_m1:
            ne_m = marginal_normal_equations(f["A"], y, bins, eta, sigma_t=Sigma_t)
        with ThreadPoolExecutor(2) as pool, Section("ours: 2 threads, exact Sigma_t") as s_m2:
            ne_t = marginal_normal_equations(f["A"], y, bins, eta, sigma_t=Sigma_t,
                                             executor=pool)
        with Section("rank-500 factor (eigh)") as s_f:
            F = covariance_factor(Sigma_t, rank=500)
        with Section("ours: serial, rank-500 factor") as s_m3:
            ne_f = marginal_normal_equations(f["A"], y, bins, eta, factor=F)
    print(f"  threads / serial speed-up {s_m1.seconds / s_m2.seconds:.2f}x; "
          f"threaded == serial: {np.allclose(ne_t.AtA, ne_m.AtA, rtol=1e-10)}; "
          f"rank-500 speed-up {s_m1.seconds / (s_m3.seconds + s_f.seconds):.2f}x, "
          f"rel. error of AtA {np.linalg.norm(ne_f.AtA - ne_m.AtA) / np.linalg.norm(ne_m.AtA):.1e}")
    best_m = min(s_m1.seconds, s_m2.seconds)
    print(f"  best marginal accumulation {best_m:.2f} s (target <= 30 s)")

    tracemalloc.stop()
    tmp.cleanup()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nmax RSS {rss:.0f} MB (includes A in memory for the baselines, "
          f"{A.nbytes / MB:.0f} MB); total {time.perf_counter() - t_start:.1f} s")


if __name__ == "__main__":
    main()
