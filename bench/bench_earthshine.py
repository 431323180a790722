"""Benchmark of the earthshine transfer matrix (moonshine.transport.earthshine).

Synthetic, realistic geometry: the Sun on a circle at 1 AU in the ecliptic, the Moon on
a circular 384,400 km orbit inclined 5.145 deg (sidereal period 27.321661 d), the Earth
rotating at 360.9856 deg/day, an observer in Boston on the Earth's surface.  Times: a
3-minute cadence over a year, kept where the paper's limits hold (Moon > 2 deg up, Sun
< -8 deg, illuminated fraction < 0.85), the first ``--times`` of them (19,000 default,
close to the paper's year).  The grid is the paper's 75 x 30, the points ``bbso10``.

The baseline is plain numpy, one time step at a time (vectorized over the lit pixels
and usable points, the BRDF evaluated only on the pairs that pass the visibility
tests); it is timed on ``--baseline-times`` evenly spaced rows and scaled to all rows.

    .venv/bin/python bench/bench_earthshine.py [--times 19000] [--baseline-times 600]
"""

import argparse
import os
import resource
import time

import numba
import numpy as np
from common import ROOT  # noqa: F401  (puts the repository on sys.path)

from moonshine.brdf import hapke
from moonshine.grids import LatLonGrid, coarsen
from moonshine.transport import earthshine as es
from tests.geometry import synthetic


def observable_times(n_times):
    """Days of the first ``n_times`` observable 3-minute steps (the paper's limits)."""
    days = np.arange(0.0, 400.0, 3.0 / 1440.0)
    sun, moon, obs, _, _ = synthetic(days)
    up = obs / np.linalg.norm(obs, axis=1, keepdims=True)

    def alt(v):
        x = v - obs
        return np.degrees(np.arcsin(np.sum(x * up, 1) / np.linalg.norm(x, axis=1)))

    c = np.sum(sun * moon, 1) / np.linalg.norm(sun, axis=1) / np.linalg.norm(moon, axis=1)
    illuminated = (1.0 - c) / 2.0  # (1 + cos phase) / 2 with phase ~ 180 - elongation
    ok = (alt(moon) > 2.0) & (alt(sun) < -8.0) & (illuminated < 0.85)
    return days[ok][:n_times]


def baseline_rows(sun, moon, obs, erot, mrot, grid, lat, lon, rows_t, supersample=1,
                  all_pairs=False):
    """Plain numpy, one time at a time: rows of A for the input times ``rows_t``.

    Vectorized over (lit pixels x usable points); the BRDF is evaluated with
    ``moonshine.brdf.hapke`` on every pair (``all_pairs``, the straightforward code) or
    only on the pairs that pass the visibility tests.  The direction cosines are formed
    with the kernel's arithmetic, component by component: Hapke's roughness azimuth
    ``psi = arccos((cos g - cos i cos e) / (sin i sin e))`` is ill-conditioned near
    ``psi = 0`` (a 1e-16 change of its argument moves psi by 1e-8), so two codes
    agree to 1e-10 only if they feed the BRDF the same bits.
    """
    geo = es.lunar_point_geometry(sun, moon, obs, mrot, lat, lon)
    if supersample == 1:
        fine, parent = grid, np.arange(grid.n_pix)
    else:
        fine, parent = grid.supersampled(supersample)
    area = fine.solid_angle * es.EARTH_RADIUS_KM**2
    a = fine.normals
    sun_dist = np.linalg.norm(sun, axis=1)
    out = np.zeros((len(rows_t), grid.n_pix))
    for row, t in enumerate(rows_t):
        use = geo["usable"][t]
        s = sun_dist[t]
        sx, sy, sz = sun[t] / s
        R = erot[t]
        nx = R[0, 0] * a[:, 0] + R[0, 1] * a[:, 1] + R[0, 2] * a[:, 2]
        ny = R[1, 0] * a[:, 0] + R[1, 1] * a[:, 1] + R[1, 2] * a[:, 2]
        nz = R[2, 0] * a[:, 0] + R[2, 1] * a[:, 1] + R[2, 2] * a[:, 2]
        cos_sun = nx * sx + ny * sy + nz * sz
        lit = cos_sun > 0
        nx, ny, nz = nx[lit, None], ny[lit, None], nz[lit, None]
        q, m, o = (geo[k][t, use].T[:, None, :] for k in ("position_km", "normal", "to_observer"))
        r_e = es.EARTH_RADIUS_KM
        dx, dy, dz = r_e * nx - q[0], r_e * ny - q[1], r_e * nz - q[2]
        nd = nx * dx + ny * dy + nz * dz
        md = m[0] * dx + m[1] * dy + m[2] * dz
        ok = (nd < 0) & (md > 0)
        r2 = dx * dx + dy * dy + dz * dz
        mu = np.broadcast_to(geo["cos_obs"][t, use], ok.shape)
        val = np.zeros(ok.shape)
        if all_pairs:
            r = np.sqrt(r2)
            cos_inc = md / r
            cos_g = (o[0] * dx + o[1] * dy + o[2] * dz) / r
            f = hapke(cos_inc, mu, cos_g)
            val[ok] = ((-nd / r) * cos_inc * f / r2)[ok]
        else:
            dx, dy, dz, nd, md, r2 = dx[ok], dy[ok], dz[ok], nd[ok], md[ok], r2[ok]
            oo = [np.broadcast_to(c, ok.shape)[ok] for c in o]
            r = np.sqrt(r2)
            cos_inc = md / r
            cos_g = (oo[0] * dx + oo[1] * dy + oo[2] * dz) / r
            val[ok] = (-nd / r) * cos_inc * hapke(cos_inc, mu[ok], cos_g) / r2
        fine_row = np.zeros(fine.n_pix)
        norm = es.solar_flux(s) / np.pi / use.sum()
        fine_row[lit] = norm * cos_sun[lit] * area[lit] * val.sum(axis=1)
        out[row] = coarsen(fine_row, parent, grid.n_pix)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--times", type=int, default=19000)
    ap.add_argument("--baseline-times", type=int, default=600)
    ap.add_argument("--supersample", type=int, default=1)
    args = ap.parse_args()

    load = os.getloadavg()
    days = observable_times(args.times)
    sun, moon, obs, erot, mrot = synthetic(days)
    grid = LatLonGrid(75, 30)
    lat, lon = es.lunar_points("bbso10")
    inputs = (sun, moon, obs, erot, mrot, grid, lat, lon)

    t0 = time.perf_counter()  # compile (or load numba's cache) on a few rows
    es.earthshine_matrix(*(a[:8] for a in inputs[:5]), *inputs[5:])
    t_warm = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    A, kept, n_points = es.earthshine_matrix(*inputs, supersample=args.supersample)
    t_fast, c_fast = time.perf_counter() - t0, time.process_time() - c0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    pick = np.unique(np.linspace(0, len(kept) - 1, args.baseline_times).astype(int))
    base = {}
    for all_pairs in (True, False):
        t0, c0 = time.perf_counter(), time.process_time()
        ref = baseline_rows(*inputs, kept[pick], args.supersample, all_pairs)
        scale = len(kept) / len(pick)
        base[all_pairs] = ((time.perf_counter() - t0) * scale,
                           (time.process_time() - c0) * scale, ref)
    rel_norm = np.abs(A[pick] - ref).max() / np.abs(ref).max()
    nz = ref > 1e-12 * ref.max()
    rel_elem = np.max(np.abs(A[pick][nz] - ref[nz]) / ref[nz])
    zeros_agree = np.array_equal(A[pick] == 0, ref == 0)
    pairs_agree = np.abs(base[True][2] - ref).max() / np.abs(ref).max()

    print(f"times: {len(days)} observable, {len(kept)} rows kept "
          f"(mean {n_points.mean():.2f} usable points), grid {grid.n_pix} pixels, "
          f"{len(lat)} points, supersample {args.supersample}")
    print(f"warm-up (compile or cache load): {t_warm:.2f} s")
    print(f"earthshine_matrix: {t_fast:.2f} s wall, {c_fast:.2f} s CPU "
          f"({numba.get_num_threads()} threads); load average before: {load[0]:.1f}")
    for all_pairs, label in ((True, "all pairs"), (False, "visible pairs only")):
        tb, cb = base[all_pairs][:2]
        print(f"numpy baseline, BRDF on {label}: {tb:.1f} s wall, {cb:.1f} s CPU (timed on "
              f"{len(pick)} rows, scaled to {len(kept)}); speed-up {tb / t_fast:.1f}x wall, "
              f"{cb / c_fast:.1f}x CPU")
    print(f"max |A - A_ref| / max A_ref: {rel_norm:.2e}; max element-wise relative "
          f"difference (elements > 1e-12 max): {rel_elem:.2e}; same zero pattern: {zeros_agree}; "
          f"the two baselines: {pairs_agree:.1e}")
    print(f"A: {A.nbytes / 2**20:.0f} MiB; peak resident memory of the run: {peak_mb:.0f} MiB")


if __name__ == "__main__":
    main()
