"""Benchmark of the rim transfer matrix (moonshine.transport.rim), the paper's Fig. 3 case.

Geometry from the ephemeris module: Boston, 2010-08-03 06:00 UTC.  The matrix is the
paper's: 45 lines x 55 points (2,475 rows), 4 x 4 sub-samples per point, the 75 x 30
Earth grid (2,250 pixels).  Target: at most 20 s for one experiment's matrix.

Then one band's solve as the reconstruct stage does it, at 60 dB: the Gaussian posterior
with its evidence-chosen strength, then 30 sparse-prior IRLS steps, on the seen pixels
with the unseen ones eliminated (moonshine.inference.unseen).  Its baseline is the same
linear algebra on all 2,250 pixels (the generalized eigendecomposition, the Cholesky
factor and the inverse diagonal, then each IRLS step's dense Cholesky), timed over
``--baseline-steps`` steps and scaled to 30; the two maps are compared.

The baseline is plain numpy, one point at a time (vectorized over its sub-samples and
the sunlit Earth pixels, the horizon ramp written with ``np.where`` and the BRDF from
``moonshine.brdf.hapke`` on the pairs that pass the visibility tests); it is timed on
``--baseline-points`` evenly spaced rows and scaled to all rows, and its rows are
compared with the kernel's.

    .venv/bin/python bench/bench_rim.py [--resolution 0.4] [--baseline-points 60]
                                        [--baseline-steps 5]
"""

import argparse
import time

import numba
import numpy as np
import scipy.linalg as sl

from moonshine import ephemeris
from moonshine.brdf import hapke
from moonshine.grids import LatLonGrid
from moonshine.inference import accumulate, gaussian_posterior, gaussian_precision, sparse_map
from moonshine.inference.gaussian import _inverse_diagonal, prior_precision
from moonshine.inference.priors import irls_weights
from moonshine.transport import rim
from moonshine.transport.earthshine import solar_flux


def _ramp_numpy(h, a, b):
    """Numpy transcription of the horizon ramp (moonshine.transport.rim._ramp)."""
    a, b = np.maximum(a, b), np.minimum(a, b)
    a = np.maximum(a, 1e-300)
    u = np.abs(h)
    ln = a + b - u
    c = a - b - u
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(u >= a + b, 0.0, np.where(u >= a - b, ln**2 / (8 * a * b), (a - u) / (2 * a)))
        g = np.where(u >= a + b, 0.0, np.where(u >= a - b, ln**3 / (24 * a * b),
                                               c**2 / (4 * a) + b * c / (2 * a) + b**2 / (3 * a)))
    return np.where(h > 0, 1 - q, q), np.where(h > 0, h + g, g)


def baseline_rows(samples, sun_km, earth_rot, grid, rows):
    """Rows of A for ``rows`` with plain numpy, one point at a time."""
    px = rim.earth_pixels(grid, earth_rot)
    s_hat = sun_km / np.linalg.norm(sun_km)
    cos_sun = px["normal"] @ s_hat
    lit = cos_sun > 0
    X, N, E, Nn = (px[k][lit] for k in ("position_km", "normal", "east", "north"))
    he, hn, area, parent = (px[k][lit] for k in ("half_east_km", "half_north_km", "area_km2",
                                                  "parent"))
    n_sub = samples["on_disk"].shape[1]
    scale = solar_flux(np.linalg.norm(sun_km)) / np.pi / n_sub
    out = np.zeros((len(rows), grid.n_pix))
    for i, r in enumerate(rows):
        on = samples["on_disk"][r]
        q, m = samples["position_km"][r][on], samples["normal"][r][on]
        o, mu = -samples["direction"][r][on], samples["cos_obs"][r][on]
        d = X[None] - q[:, None]  # (S, K, 3)
        nd = np.einsum("kc,skc->sk", N, d)
        hc = np.einsum("sc,skc->sk", m, d)
        ra = np.abs(m @ E.T) * he
        rb = np.abs(m @ Nn.T) * hn
        ok = (nd < 0) & (hc > -(ra + rb))
        frac, hpos = _ramp_numpy(hc[ok], ra[ok], rb[ok])
        good = (frac > 1e-12) & (hpos > 0)
        s_idx, k_idx = np.nonzero(ok)
        s_idx, k_idx, frac, hpos = s_idx[good], k_idx[good], frac[good], hpos[good]
        dd = d[s_idx, k_idx]
        rr = np.linalg.norm(dd, axis=1)
        cos_inc = np.minimum(hpos / (frac * rr), 1.0)
        cos_g = np.minimum(np.einsum("pc,pc->p", o[s_idx], dd) / rr, 1.0)
        f = hapke(cos_inc, mu[s_idx], cos_g)
        val = scale * cos_sun[lit][k_idx] * area[k_idx] * (-nd[s_idx, k_idx] / rr) * (
            hpos / rr) * f / rr**2
        out[i] = np.bincount(parent[k_idx], weights=val, minlength=grid.n_pix)
    return out


def baseline_solve(AtA, Aty, Q, D, w, alpha, beta, p, eps, r, steps):
    """The full-size system: eigh, Cholesky and inverse diagonal, then ``steps`` IRLS
    steps.  Returns ``(map, seconds before the steps, seconds per step)``."""
    t0 = time.perf_counter()
    Qp, _ = prior_precision(Q)
    sl.eigh(AtA, Qp, check_finite=False)
    L = sl.cholesky(AtA + alpha * Qp, lower=True, check_finite=False)
    _inverse_diagonal(L)
    x = sl.cho_solve((L, True), Aty, check_finite=False)
    t1 = time.perf_counter()
    for _ in range(steps):
        c = irls_weights(D @ x, p, eps)
        M = AtA + 2 * beta * (gaussian_precision(D, w * c).toarray() + r * np.eye(len(x)))
        x = sl.cho_solve((sl.cholesky(M, lower=True, check_finite=False), True), Aty)
    return x, t1 - t0, (time.perf_counter() - t1) / steps


def bench_solve(A, grid, steps):
    """One band's reconstruction at 60 dB, eliminated vs full size (module docstring)."""
    rng = np.random.default_rng(0)
    x = 0.3 + 0.1 * grid.normals[:, 2] + 0.05 * rng.random(grid.n_pix)
    y0 = A @ x
    sigma = y0.max() / 1e3
    ne = accumulate([(slice(None), A)], y0 + sigma * rng.normal(size=len(y0)), sigma)
    D, w = grid.differences()
    Q = gaussian_precision(D, w)
    n_seen = int(np.count_nonzero(np.diagonal(ne.AtA) > 0))
    t0 = time.perf_counter()
    g = gaussian_posterior(ne, Q, "auto")
    s = sparse_map(ne, D, w, 1e-3, gaussian=g, tol=-1, max_iter=30)
    t_ours = time.perf_counter() - t0
    print(f"  {f'solve on {n_seen} seen of {grid.n_pix} pixels (30 steps)':<44} {t_ours:.2f} s")
    xb, t_fixed, t_step = baseline_solve(ne.AtA, ne.Aty[:, 0], Q, D, w, g.alpha, s.beta[0],
                                         s.p, s.eps[0], g.ridge, steps)
    t_full = t_fixed + 30 * t_step
    print(f"  {f'full-size baseline ({steps} steps, scaled to 30)':<44} {t_full:.2f} s")
    print(f"  {'speed-up over the baseline':<44} {t_full / t_ours:.1f} x")
    xs = sparse_map(ne, D, w, 1e-3, gaussian=g, tol=-1, max_iter=steps).x[0]
    print(f"  {f'max |baseline - ours| / max x after {steps} steps':<44} "
          f"{np.max(np.abs(xb - xs)) / np.max(np.abs(xs)):.2e}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=float, default=0.4, help="arcsec (0.4 or 0.07)")
    ap.add_argument("--baseline-points", type=int, default=60)
    ap.add_argument("--baseline-steps", type=int, default=5)
    args = ap.parse_args()

    t = ephemeris.timescale().utc(2010, 8, 3, 6, 0, [0.0])
    d = ephemeris.compute(t, ephemeris.SITES["boston"])
    sun, moon, obs, erot, mrot = (d[k][0] for k in ("sun_km", "moon_km", "observer_km",
                                                    "earth_rot", "moon_rot"))
    grid = LatLonGrid(75, 30)
    print(f"rim transfer benchmark: {numba.get_num_threads()} numba threads, "
          f"{args.resolution:g}\" resolution")

    t0 = time.perf_counter()
    small = rim.rim_samples(sun, moon, obs, 1, 2, args.resolution, 1)
    rim.rim_matrix(small, sun, erot, grid)
    print(f"  {'JIT compile / load (first call)':<44} {time.perf_counter() - t0:.2f} s")

    t0 = time.perf_counter()
    s = rim.rim_samples(sun, moon, obs, 45, 55, args.resolution, 4, moon_rot=mrot)
    t_samp = time.perf_counter() - t0
    t0 = time.perf_counter()
    A = rim.rim_matrix(s, sun, erot, grid)
    t_mat = time.perf_counter() - t0
    n_rows, n_sub = s["on_disk"].shape
    print(f"  {'sampling (45 lines x 55 points, 4x4 sub)':<44} {t_samp:.2f} s")
    print(f"  {f'matrix {n_rows} x {grid.n_pix}, {n_rows * n_sub} sub-samples':<44} "
          f"{t_mat:.2f} s   (target <= 20 s)")

    rows = np.unique(np.linspace(0, n_rows - 1, args.baseline_points).round().astype(int))
    t0 = time.perf_counter()
    B = baseline_rows(s, sun, erot, grid, rows)
    t_base = (time.perf_counter() - t0) / len(rows) * n_rows
    err = np.max(np.abs(B - A[rows])) / np.max(np.abs(A))
    print(f"  {f'numpy baseline ({len(rows)} rows, scaled to {n_rows})':<44} {t_base:.2f} s")
    print(f"  {'speed-up over the baseline':<44} {t_base / t_mat:.1f} x")
    print(f"  {'max |baseline - kernel| / max A':<44} {err:.2e}")
    bench_solve(A, grid, args.baseline_steps)


if __name__ == "__main__":
    main()
