"""Benchmark: disk-integrated Lambert transfer matrix, 10,000 times x 2,250 pixels (75 x 30).

Compares ``planet_matrix`` (exact moments + polygon integral of cut pixels, numba) with
plain numpy pixel-centre sampling, on the grid itself and refined until it meets the
issue's accuracy (max error 1.5e-4 of the full-phase flux against Lambert's phase law).

Then one band's solve from n of those times at 60 dB, as the planet reconstruct stage
does it (the Gaussian posterior with its evidence-chosen strength, then 30 sparse-prior
IRLS steps): in observation space (moonshine.inference.lowrank, the rows kept), against
the same solve with the rows dropped (the dense pixel-space path); the maps are compared.

    .venv/bin/python bench/bench_planet.py [--times 10000] [--repeat 3]
"""

import argparse
import os
import time
import tracemalloc

import numba
import numpy as np
from common import max_rss_mb  # also puts the repository on sys.path

from moonshine.brdf import get_brdf
from moonshine.constants import AU_KM
from moonshine.grids import LatLonGrid
from moonshine.inference import accumulate, gaussian_posterior, gaussian_precision, sparse_map
from moonshine.transport.planet import planet_matrix
from tests.geometry import random_geometry

REQUIRED = 1.5e-4


def lambert_error(A, a):
    """Max |flux / full-phase flux - Lambert's law| (the full-phase flux is 2/3 here)."""
    law = (np.sin(a) + (np.pi - a) * np.cos(a)) / np.pi
    return float(np.abs(A.sum(axis=1, dtype=np.float64) / (2.0 / 3.0) - law).max())


def plain_numpy(s, o, grid, refine=1, block=4_000_000):
    """Baseline: clamped cosines at the pixel centres of a grid refined ``refine`` times
    per axis, summed onto the coarse pixels (no sub-pixel integration)."""
    fine = LatLonGrid(grid.n_lon * refine, grid.n_lat * refine)
    n, w = fine.normals, fine.solid_angle / np.pi
    out = np.empty((len(s), grid.n_pix))
    rows = max(1, block // fine.n_pix)
    for i in range(0, len(s), rows):
        v = np.maximum(s[i:i + rows] @ n.T, 0) * np.maximum(o[i:i + rows] @ n.T, 0) * w
        v = v.reshape(-1, grid.n_lat, refine, grid.n_lon, refine).sum(axis=(2, 4))
        out[i:i + rows] = v.reshape(-1, grid.n_pix)
    return out


def timed(fn, repeat):
    """(best wall s, median wall s, median CPU s of all threads, peak traced MB, result)."""
    walls, cpus, peak, result = [], [], 0.0, None
    for _ in range(repeat):
        del result
        result = None
        tracemalloc.start()
        t0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        peak = max(peak, tracemalloc.get_traced_memory()[1] / 2**20)
        tracemalloc.stop()
    return min(walls), float(np.median(walls)), float(np.median(cpus)), peak, result


def bench_solve(A, grid, sizes=(10, 100, 300, 1000)):
    """Few-observation solves, observation space vs pixel space (module docstring)."""
    from dataclasses import replace

    rng = np.random.default_rng(0)
    x = 0.2 + 0.05 * grid.normals[:, 2] + 0.03 * rng.random(grid.n_pix)
    D, w = grid.differences()
    Q = gaussian_precision(D, w)
    print(f"\n{'solve (Gaussian + 30 IRLS steps)':34s} {'rows kept':>9s} {'dense':>7s} "
          f"{'ratio':>6s} {'max diff':>8s}")
    for n in sizes:
        B = A[rng.choice(len(A), n, replace=False)]
        y = B @ x
        sigma = y.max() / 1e3
        z = (y + sigma * rng.normal(size=n)) / sigma
        ne = replace(accumulate([(slice(None), B / sigma)], z, 1.0), B=B / sigma, z=z[:, None])
        maps, walls = [], []
        for kept in (ne, replace(ne, B=None, z=None)):
            t0 = time.perf_counter()
            g = gaussian_posterior(kept, Q, "auto")
            maps.append(sparse_map(kept, D, w, "auto", gaussian=g, auto_rule="variance",
                                   tol=-1, max_iter=30).x[0])
            walls.append(time.perf_counter() - t0)
        print(f"{f'n = {n}':34s} {walls[0]:8.2f}s {walls[1]:6.2f}s {walls[1] / walls[0]:5.1f}x "
              f"{np.max(np.abs(maps[0] - maps[1])) / np.max(np.abs(maps[1])):8.1e}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--times", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    grid = LatLonGrid(75, 30)
    s, o, a = random_geometry(args.times)
    lam = get_brdf("lambert")
    print(f"{args.times} times x {grid.n_pix} pixels (LatLonGrid 75 x 30), "
          f"{os.cpu_count()} cpus, load average {os.getloadavg()[0]:.1f}")

    t0 = time.perf_counter()
    planet_matrix(s[:4], o[:4], AU_KM, 1.0, grid, 1.0, lam, solar_flux=1.0)
    print(f"first call (numba compile or cache load): {time.perf_counter() - t0:.2f} s")

    rows = []
    for dtype in (np.float64, np.float32):
        *times, A = timed(lambda dt=dtype: planet_matrix(
            s, o, AU_KM, 1.0, grid, 1.0, lam, solar_flux=1.0, dtype=dt), args.repeat)
        rows.append((f"planet_matrix exact, {np.dtype(dtype).name}", *times, lambert_error(A, a)))
        del A
    for refine in (1, 2, 3):
        *times, A = timed(lambda r=refine: plain_numpy(s, o, grid, r), args.repeat)
        rows.append((f"plain numpy, grid refined x{refine}", *times, lambert_error(A, a)))
        del A

    print(f"\n{'method':34s} {'best s':>7s} {'median s':>8s} {'cpu s':>6s} {'peak MB':>7s} "
          f"{'max err':>8s}")
    for name, best, med, cpu, mem, err in rows:
        flag = "ok" if err <= REQUIRED else "FAILS 1.5e-4"
        print(f"{name:34s} {best:7.3f} {med:8.3f} {cpu:6.2f} {mem:7.0f} {err:8.2e}  {flag}")
    print(f"peak RSS {max_rss_mb():.0f} MB; cpu s = all threads (numba uses "
          f"{numba.get_num_threads()})")

    exact = rows[0]
    plain = rows[2]
    meets = next((r for r in rows[2:] if r[-1] <= REQUIRED), None)
    print(f"\nspeed-up (median wall) vs plain numpy on the same grid: {plain[2] / exact[2]:.1f}x "
          f"(whose error is {plain[-1] / exact[-1]:.0f}x larger)")
    if meets is not None:
        print(f"speed-up vs plain numpy refined to meet 1.5e-4 ({meets[0]}): "
              f"{meets[2] / exact[2]:.1f}x")
    # Pixel-centre error falls as refine^-2: matching the exact path's error would take
    print(f"refinement for plain sampling to match the exact path's {exact[-1]:.1e}: "
          f"about x{np.sqrt(plain[-1] / exact[-1]):.0f} per axis "
          f"({plain[-1] / exact[-1]:.0f}x the samples; not run)")
    bench_solve(planet_matrix(s, o, AU_KM, 1.0, grid, 1.0, lam, solar_flux=1.0), grid)


if __name__ == "__main__":
    main()
