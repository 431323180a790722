"""Scaling of transfer and solve with pixels and observations, local vs Dask (`make bench-scale`).

    .venv/bin/python bench/bench_scale.py [--quick] [--no-decade] [--json out.json]

Table: pixels (2,250 / 16,200 / 64,800: grids 75x30, 180x90, 360x180) x observations
(1 month / 1 year / decade at 3-minute steps from Boston: 1,600 / 19,000 / 190,635
usable rows; the decade count is that of configs/earth-decade-1deg.yaml) -> seconds and
peak memory of the transfer (rows of ``A`` streamed into a chunked HDF5 file, as the
transfer stage does) and of the solve (Gaussian prior, fixed strength, mean and std:
the normal-equation path while ``8 n_pix^2`` fits 4 GB, else the matrix-free path), on
the ``local`` executor (this process; numba uses both cores) and on ``dask:local``
(2 worker processes x 1 thread).  Geometry: the synthetic Sun/Moon/Boston geometry of
bench_earthshine.py; truth: the Earth map.

Cells are measured where they fit a few seconds on 2 shared cores; the others are
EXTRAPOLATED (marked ``~``) with the cost model, whose constants are fitted on the
largest measured cell of each term and checked against the other measured cells:

    transfer      t = c_T * rows * pixels            (lunar points per row ~ constant)
    normal eqs    t = c_G * rows * pixels^2  +  c_C * pixels^3 (Cholesky + inverse diag)
    matrix-free   t = (k + products) * c_P * rows * pixels  +  c_F(pixels)
                  (one Nystrom pass with k = 400 vectors counts as k products of flops;
                  c_F: QR/SVD of the n x k factor, sparse LU, selected inversion)

Memory: peak traced numpy memory on the client (tracemalloc) per step, and the peak
resident memory of each Dask worker per grid (fresh cluster per grid), against the
size of ``A``: the bounds of DESIGN.md ("Scale") are that no step holds more than one
row task of ``A`` per worker plus the normal matrix (normal path) or a few
n_pix-vectors and the n_pix x k Nystrom factor (matrix-free path).

Last, configs/earth-decade-1deg.yaml itself: its ephemeris and observability (1.75
million instants), then throughput on dask:local: transfer rows per second on its
first row tasks, and seconds per CG product from stored rows (HDF5) and from rows
recomputed on the workers, with the full-run estimate for N workers.
"""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads OpenBLAS

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import h5py  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_earthshine import observable_times, synthetic  # noqa: E402
from common import Peak  # noqa: E402

from moonshine.datasets import planetary_map  # noqa: E402
from moonshine.executor import (  # noqa: E402
    GEOMETRY_KEYS,
    EarthshineKernel,
    default_task_rows,
    get_executor,
    transfer_rows,
    worker_memory_mb,
)
from moonshine.grids import LatLonGrid  # noqa: E402
from moonshine.inference import gaussian_posterior, gaussian_precision  # noqa: E402
from moonshine.inference import operators as op  # noqa: E402
from moonshine.transport import earthshine as es  # noqa: E402

MB = 2.0**20
GRIDS = {2250: (75, 30), 16200: (180, 90), 64800: (360, 180)}
SPANS = {"1 month": 1_600, "1 year": 19_000, "decade": 190_635}
STRENGTH = 0.01
RANK = op.DEFAULT_RANK

#: (pixels, span) -> rows actually computed (None: not measured).  The 1-degree grid is
#: measured on 400 rows (a week) and scaled to the month.
MEASURE = {(2250, "1 month"): 1_600, (2250, "1 year"): 19_000, (16200, "1 month"): 1_600,
           (64800, "1 month"): 400}
QUICK = {(2250, "1 month"): 1_600, (16200, "1 month"): 400, (64800, "1 month"): 200}
#: The normal path is measured up to this grid (16,200 pixels: a 2 GB matrix and a
#: Cholesky of minutes on one core; it is modelled there).
NORMAL_MEASURED_MAX = 2250




def write_transfer(ex, geo, kernel, path, n_pix):
    """Stream rows into ``path['A']`` as the transfer stage does; returns the Peak."""
    n = len(geo["sun_km"])
    chunk_rows = max(1, min(n, 2**21 // n_pix))
    with Peak() as pk, h5py.File(path, "w") as f:
        A = f.create_dataset("A", shape=(n, n_pix), dtype=np.float64, chunks=(chunk_rows, n_pix))
        row = 0
        for t, rows, _ in transfer_rows(ex, geo, kernel, kept=np.arange(n)):
            A[row:row + len(t)] = rows
            row += len(t)
    return pk


def simulate(ex, ds, x_true):
    y0 = op.forward(ex, ds, x_true)
    sigma = y0.max() / 1e3
    return y0 + sigma * np.random.default_rng(1).standard_normal(len(y0)), sigma


class Step(Peak):
    """A :class:`Peak` that also records the workers' peak RSS over the step (MiB)."""

    def __init__(self, ex):
        self.ex = ex

    def __enter__(self):
        worker_memory_mb(self.ex, reset=True)
        return super().__enter__()

    def __exit__(self, *exc):
        super().__exit__(*exc)
        self.worker_peak_mb = max(peak for _, peak in worker_memory_mb(self.ex))


def solve(ex, ds, Q, y, sigma, kind):
    """Timed Gaussian solve (fixed strength, mean + std) on path ``kind``.

    Records the time that scales with the rows (passes over ``A``) apart from the rest.
    """
    # At least 4 row tasks (both workers busy, as with many rows), else the default size.
    n_rows, n_pix = ds.shape
    per_task = min(op.PRODUCT_TASK_BYTES // (8 * n_pix), max(op.block_rows(n_pix), -(-n_rows // 4)))
    with Step(ex) as st:
        t0 = time.perf_counter()
        if kind == "normal":
            ne = op.normal_equations(ex, ds, y, sigma, rows_per_task=per_task)
            rows_s = time.perf_counter() - t0
            g = gaussian_posterior(ne, Q, STRENGTH)
            extra = {}
        else:
            sne = op.streamed_normal_equations(ex, ds, y, sigma, rows_per_task=per_task)
            prepass = time.perf_counter() - t0
            g = op.gaussian_posterior_cg(sne, Q, STRENGTH, rank=RANK)
            rows_s = prepass + sne.AtA.seconds
            extra = {"passes": sne.AtA.passes, "cg_iterations": g.cg_iterations[-1][0],
                     "kappa": g.kappa, "prepass_s": prepass, "products_s": sne.AtA.seconds}
    return {"s": st.seconds, "rows_s": rows_s, "fixed_s": st.seconds - rows_s,
            "client_peak_mb": st.peak_mb, "worker_peak_mb": st.worker_peak_mb, **extra}, g


def measure_grid(n_pix, spans, executors, log):
    """Measured transfer and solve cells of one grid on each executor (fresh cluster each)."""
    grid = LatLonGrid(*GRIDS[n_pix])
    lat, lon = es.lunar_points("bbso10")
    kernel = EarthshineKernel.create(grid, lat, lon)
    x_true = planetary_map("earth", grid)[0]
    Q = gaussian_precision(*grid.differences())
    n_max = max(SPANS[s] for s in spans)
    geo_all = dict(zip(GEOMETRY_KEYS, synthetic(observable_times(n_max)), strict=True))
    kept, _ = es.usable_times(geo_all["sun_km"], geo_all["moon_km"], geo_all["observer_km"],
                              geo_all["moon_rot"], lat, lon)
    out = []
    for spec in executors:
        with get_executor(spec) as ex, tempfile.TemporaryDirectory(dir="/tmp") as tmp:
            list(transfer_rows(ex, {k: v[kept[:4]] for k, v in geo_all.items()}, kernel,
                               kept=np.arange(4)))  # warm-up: numba cache load on every worker
            rss0 = max(r for r, _ in worker_memory_mb(ex))
            for span, n in spans.items():
                # Fewer rows than the span has: every k-th of them, so that the sample
                # covers the month's lunar phases (the work per row varies with phase).
                pick = kept[:SPANS[span]][::max(1, SPANS[span] // n)][:n]
                geo = {k: v[pick] for k, v in geo_all.items()}
                path = Path(tmp) / f"A_{n}.h5"
                with Step(ex) as tr:
                    write_transfer(ex, geo, kernel, path, n_pix)
                rec = {"pixels": n_pix, "span": span, "rows": n, "executor": ex.name,
                       "transfer_s": tr.seconds, "transfer_client_peak_mb": tr.peak_mb,
                       "transfer_worker_peak_mb": tr.worker_peak_mb,
                       "worker_rss_after_warmup_mb": rss0, "A_mb": 8.0 * n * n_pix / MB,
                       "task_mb": 8.0 * default_task_rows(n_pix) * n_pix / MB}
                with h5py.File(path, "r") as f:
                    y, sigma = simulate(ex, f["A"], x_true)
                    rec["matrix-free"], g = solve(ex, f["A"], Q, y, sigma, "matrix-free")
                    if n_pix <= NORMAL_MEASURED_MAX:
                        rec["normal"], exact = solve(ex, f["A"], Q, y, sigma, "normal")
                        rec["cg_vs_cholesky"] = {
                            "mean_rel_err": float(np.linalg.norm(g.mean - exact.mean)
                                                  / np.linalg.norm(exact.mean)),
                            "std_rel_err_median": float(np.median(g.std / exact.std - 1)),
                            "std_rel_err_max": float(np.max(g.std / exact.std - 1))}
                out.append(rec)
                log(rec)
                os.remove(path)
    return out


def disk_read_mb_s(path):
    """Sequential read rate of ``path`` bypassing the page cache (dd iflag=direct), MB/s."""
    try:
        r = subprocess.run(["dd", f"if={path}", "of=/dev/null", "bs=16M", "iflag=direct"],
                           capture_output=True, text=True, timeout=120)
        seconds = float(r.stderr.strip().splitlines()[-1].split(",")[-2].split()[0])
        return os.path.getsize(path) / 1e6 / seconds
    except (OSError, ValueError, IndexError, subprocess.SubprocessError):
        return None


def cholesky_seconds(n):
    """Cholesky + triangular inverse of an n x n SPD matrix (the normal path's solve)."""
    import scipy.linalg as sl

    M = np.random.default_rng(0).standard_normal((n, n))
    M = M @ M.T / n + np.eye(n)
    t0 = time.perf_counter()
    L = sl.cholesky(M, lower=True, overwrite_a=True)
    sl.lapack.dtrtri(L, lower=1)
    return time.perf_counter() - t0


class CostModel:
    """The cost model of the module docstring; constants from the local measurements."""

    def __init__(self, cells, chol):
        loc = [c for c in cells if c["executor"] == "local"]
        big = max(loc, key=lambda c: c["rows"] * c["pixels"])
        self.c_T = big["transfer_s"] / (big["rows"] * big["pixels"])
        nrm = max((c for c in loc if "normal" in c), key=lambda c: c["rows"])
        self.c_G = nrm["normal"]["rows_s"] / (nrm["rows"] * nrm["pixels"] ** 2)
        self.c_C = nrm["normal"]["fixed_s"] / nrm["pixels"] ** 3
        self.chol = chol
        mf = max(loc, key=lambda c: c["rows"] * c["pixels"])
        m = mf["matrix-free"]
        self.products = int(np.median([c["matrix-free"]["cg_iterations"] + 1 for c in loc]))
        self.c_P = m["rows_s"] / ((RANK + m["cg_iterations"] + 2) * mf["rows"] * mf["pixels"])
        self.fixed = {c["pixels"]: c["matrix-free"]["fixed_s"] for c in loc}
        self.ratio = {}
        for key in ("transfer", "solve"):
            r = [(d["transfer_s"] / c["transfer_s"]) if key == "transfer" else
                 (d["matrix-free"]["s"] / c["matrix-free"]["s"])
                 for c in loc for d in cells if d["executor"] != "local"
                 and (d["pixels"], d["rows"]) == (c["pixels"], c["rows"])]
            self.ratio[key] = float(np.median(r)) if r else 1.0

    def transfer(self, n_pix, rows):
        return self.c_T * rows * n_pix

    def normal(self, n_pix, rows):
        return self.c_G * rows * n_pix**2 + self.c_C * n_pix**3

    def matrix_free(self, n_pix, rows, products=None):
        p = self.products if products is None else products
        return (RANK + p + 1) * self.c_P * rows * n_pix + self.fixed.get(n_pix, 0.0)


def table(cells, model, decade_rows, executors):
    """One row per (pixels, span): measured, scaled in rows from a measurement of the same
    grid (the passes over A scale with the rows, the rest does not), or modelled."""
    names = ["local" if e == "local" else "dask:local:2" for e in executors]
    rows = []
    for n_pix in GRIDS:
        for span, n_rows in SPANS.items():
            n_rows = decade_rows if span == "decade" else n_rows
            kind = op.solver_path(n_pix)
            row = {"pixels": n_pix, "span": span, "rows": n_rows, "path": kind,
                   "A_gb": 8.0 * n_rows * n_pix / 1e9}
            grid_cells = {c["executor"]: c for c in cells if c["pixels"] == n_pix}
            for name in names:
                same = [c for c in cells if (c["pixels"], c["executor"]) == (n_pix, name)]
                c = min(same, key=lambda c: abs(np.log(n_rows / c["rows"])), default=None)
                if c is None:
                    row[name] = None
                    continue
                k = n_rows / c["rows"]
                t = c["transfer_s"] * k
                if kind in c:
                    s = c[kind]["fixed_s"] + c[kind]["rows_s"] * k
                else:  # the normal path beyond what is measured here: the cost model
                    f = 1.0 if name == "local" else model.ratio["solve"]
                    s = model.normal(n_pix, n_rows) * f
                row[name] = (t, s, k != 1 or kind not in c)
            loc = grid_cells.get("local")
            if kind == "normal" and loc is not None:
                same = [c for c in cells if (c["pixels"], c["executor"]) == (n_pix, "local")]
                c = min(same, key=lambda c: abs(np.log(n_rows / c["rows"])))
                k = n_rows / c["rows"]
                mf = c["matrix-free"]
                row["other"] = (mf["fixed_s"] + mf["rows_s"] * k, k != 1)
            else:
                row["other"] = None
            meas = [c for c in cells if (c["pixels"], c["span"], c["rows"]) ==
                    (n_pix, span, n_rows)]
            row["client_peak_mb"] = max((max(c["transfer_client_peak_mb"],
                                             *(c[p]["client_peak_mb"] for p in
                                               ("normal", "matrix-free") if p in c))
                                         for c in meas), default=None)
            row["worker_peak_mb"] = max((max(c["transfer_worker_peak_mb"],
                                             *(c[p]["worker_peak_mb"] for p in
                                               ("normal", "matrix-free") if p in c))
                                         for c in meas if c["executor"] != "local"),
                                        default=None)
            rows.append(row)
    return names, rows


def _num(v, extrapolated):
    mark = "~" if extrapolated else ""
    return f"{mark}{v:,.0f}" if v >= 10 else f"{mark}{v:.2f}"


def print_table(names, rows):
    head = ("| pixels | span | rows | A (GB) | path | "
            + " | ".join(f"transfer {n} (s) | solve {n} (s)" for n in names)
            + " | other path, local (s) | client peak (MiB) | worker peak (MiB) |")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for r in rows:
        cells = []
        for n in names:
            cells += ["-", "-"] if r[n] is None else [_num(r[n][0], r[n][2]),
                                                      _num(r[n][1], r[n][2])]
        other = ("n/a: normal matrix %.0f GB" % (8e-9 * r["pixels"] ** 2) if r["other"] is None
                 else "matrix-free " + _num(*r["other"]))
        cp = "-" if r["client_peak_mb"] is None else f"{r['client_peak_mb']:,.0f}"
        wp = "-" if r["worker_peak_mb"] is None else f"{r['worker_peak_mb']:,.0f}"
        print(f"| {r['pixels']:,} | {r['span']} | {r['rows']:,} | {r['A_gb']:.2f} | "
              f"{r['path']} | " + " | ".join(cells) + f" | {other} | {cp} | {wp} |")
    print("~ = extrapolated: passes over A scaled in rows from a measurement of the same grid "
          "(the rest of the solve kept), or the cost model where a path is not measured; "
          "others measured.  Peaks: measured cells only (client: traced numpy memory above "
          "the start of the step; workers: peak RSS of the process during the step).")


def decade_throughput(log, n_tasks=8):
    """configs/earth-decade-1deg.yaml: ephemeris, rows, dask:local throughput."""
    from moonshine import ephemeris, observability
    from moonshine.config import load, time_offsets

    exp = load(HERE.parent / "configs" / "earth-decade-1deg.yaml")
    with Peak() as pk_e:
        epoch, seconds = time_offsets(exp)
        t = ephemeris.timescale().utc(epoch.year, epoch.month, epoch.day, epoch.hour,
                                      epoch.minute, epoch.second + seconds)
        data = ephemeris.compute(t, exp.observer.coordinates(), target="moon")
        lim = exp.resolved_observability()
        reason = observability.classify(
            data["target_alt_deg"], data["sun_alt_deg"], data["illuminated_fraction"],
            lim.min_target_altitude_deg, lim.max_sun_altitude_deg, lim.max_illuminated_fraction)
        idx = np.flatnonzero(reason == 0)
        geo = {k: data[k][idx] for k in GEOMETRY_KEYS}
        del data
    grid = exp.grid.build()
    lat, lon = es.lunar_points("bbso10")
    kept, _ = es.usable_times(geo["sun_km"], geo["moon_km"], geo["observer_km"],
                              geo["moon_rot"], lat, lon)
    kernel = EarthshineKernel.create(grid, lat, lon)
    per_task = default_task_rows(grid.n_pix)
    rec = {"instants": len(seconds), "observable": len(idx), "rows": len(kept),
           "ephemeris_s": pk_e.seconds, "ephemeris_peak_mb": pk_e.peak_mb,
           "rows_per_task": per_task, "A_gb": 8.0 * len(kept) * grid.n_pix / 1e9}
    with get_executor("dask:local") as ex, tempfile.TemporaryDirectory(dir="/tmp") as tmp:
        n = per_task * n_tasks
        # Whole tasks spread over the decade (the work per row varies with the season).
        starts = np.linspace(0, len(kept) - per_task, n_tasks).astype(int)
        sample = np.concatenate([kept[s:s + per_task] for s in starts])
        list(transfer_rows(ex, geo, kernel, kept=sample[:2], rows_per_task=1))  # warm-up
        path = Path(tmp) / "A.h5"
        sub = {k: v[sample] for k, v in geo.items()}
        with Step(ex) as tr:
            write_transfer(ex, sub, kernel, path, grid.n_pix)
        rec.update(sample_rows=n, transfer_s=tr.seconds, transfer_rows_per_s=n / tr.seconds,
                   transfer_client_peak_mb=tr.peak_mb, transfer_worker_peak_mb=tr.worker_peak_mb)
        rng = np.random.default_rng(0)
        with h5py.File(path, "r") as f:
            sne = op.streamed_normal_equations(ex, f["A"], np.zeros(n), 1.0,
                                               rows_per_task=per_task)
            with Step(ex) as st:
                for _ in range(3):
                    sne.AtA @ rng.standard_normal(grid.n_pix)
            rec.update(product_stored_s_per_row=st.seconds / 3 / n,
                       product_client_peak_mb=st.peak_mb, product_worker_peak_mb=st.worker_peak_mb)
            with Step(ex) as st:
                sne.AtA @ rng.standard_normal((grid.n_pix, RANK))
            rec.update(nystrom_pass_stored_s_per_row=st.seconds / n,
                       nystrom_passes=-(-RANK // max(1, op.VECTOR_BYTES // (8 * grid.n_pix))),
                       nystrom_client_peak_mb=st.peak_mb, nystrom_worker_peak_mb=st.worker_peak_mb)
        src = op.KernelRows(sub, kernel)
        rne = op.streamed_normal_equations(ex, src, np.zeros(n), 1.0, rows_per_task=per_task)
        with Step(ex) as st:
            rne.AtA @ rng.standard_normal(grid.n_pix)
        rec.update(product_recomputed_s_per_row=st.seconds / n,
                   recomputed_worker_peak_mb=st.worker_peak_mb)
        rec["disk_read_mb_s"] = disk_read_mb_s(path)
        rec["worker_rss_end_mb"] = [r for r, _ in worker_memory_mb(ex)]
    log(rec)
    return rec


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rows (about 1 minute)")
    ap.add_argument("--no-decade", action="store_true", help="skip the decade config")
    ap.add_argument("--local-only", action="store_true", help="skip the Dask executor")
    ap.add_argument("--json", default=None, help="write every measurement here")
    args = ap.parse_args()
    tracemalloc.start()
    t_start = time.perf_counter()
    executors = ["local"] if args.local_only else ["local", "dask:local"]
    plan = QUICK if args.quick else MEASURE

    def log(rec):
        print("  measured:", json.dumps(rec, default=lambda v: round(v, 4)
                                        if isinstance(v, float) else str(v)), flush=True)

    print(f"load average {os.getloadavg()[0]:.1f}; OPENBLAS_NUM_THREADS="
          f"{os.environ['OPENBLAS_NUM_THREADS']}; Nystrom rank {RANK}", flush=True)
    cells = []
    for n_pix in GRIDS:
        spans = {s: n for (p, s), n in plan.items() if p == n_pix}
        cells += measure_grid(n_pix, spans, executors, log)
    chol = {n: cholesky_seconds(n) for n in (2250, 4050)}
    decade = None if args.no_decade else decade_throughput(log)
    model = CostModel(cells, chol)
    names, rows = table(cells, model, decade["rows"] if decade else SPANS["decade"], executors)

    print("\n## Scaling table (Gaussian prior, fixed strength, mean + std)\n")
    print_table(names, rows)
    print("\n## Cost model (one constant per term for all grids; local executor)\n")
    print(f"transfer     t = c_T rows pixels                    c_T = {model.c_T:.3e} s")
    print(f"normal       t = c_G rows pixels^2 + c_C pixels^3   c_G = {model.c_G:.3e} s, "
          f"c_C = {model.c_C:.3e} s (Cholesky + inverse alone: 2,250 -> 4,050 pixels "
          f"x{chol[4050] / chol[2250]:.1f}, n^3 predicts x{(4050 / 2250) ** 3:.1f})")
    print(f"matrix-free  t = (k + p + 1) c_P rows pixels + c_F   k = {RANK} Nystrom vectors, "
          f"p = {model.products} CG products (median), c_P = {model.c_P:.3e} s, c_F (client, "
          "not growing with rows) = " + ", ".join(f"{v:.1f} s ({k:,} px)"
                                                  for k, v in model.fixed.items()))
    print(f"dask:local:2 / local time (median of measured pairs): transfer "
          f"{model.ratio['transfer']:.2f}, matrix-free solve {model.ratio['solve']:.2f}")
    print("\nmodel check, measured / model (local):")
    for c in cells:
        if c["executor"] != "local":
            continue
        m = c["matrix-free"]
        parts = [f"transfer {c['transfer_s'] / model.transfer(c['pixels'], c['rows']):.2f}",
                 "matrix-free %.2f" % (m["s"] / model.matrix_free(c["pixels"], c["rows"],
                                                                  m["cg_iterations"] + 1))]
        if "normal" in c:
            parts.append(f"normal {c['normal']['s'] / model.normal(c['pixels'], c['rows']):.2f}")
        print(f"  {c['pixels']:>6,} px x {c['rows']:>6,} rows: " + ", ".join(parts))
    print("\nmatrix-free against Cholesky (same data):")
    for c in cells:
        if "cg_vs_cholesky" in c and c["executor"] == "local":
            v, m = c["cg_vs_cholesky"], c["matrix-free"]
            print(f"  {c['pixels']:,} px x {c['rows']:,} rows: mean rel. error "
                  f"{v['mean_rel_err']:.1e}; std rel. error median {v['std_rel_err_median']:.2%}"
                  f", max {v['std_rel_err_max']:.2%} (kappa {m['kappa']:.3f}, certified bound "
                  f"{1 - 1 / np.sqrt(m['kappa']):.1%}); {m['cg_iterations']} CG iterations")
    print("\n## Memory per step (MiB): client = traced numpy memory, workers = peak RSS\n")
    for c in cells:
        sol = "; ".join(f"{p} client {c[p]['client_peak_mb']:,.0f} workers "
                        f"{c[p]['worker_peak_mb']:,.0f}" for p in ("normal", "matrix-free")
                        if p in c)
        print(f"  {c['executor']:<13} {c['pixels']:>6,} px x {c['rows']:>6,} rows: A "
              f"{c['A_mb']:,.0f}, row task {c['task_mb']:.0f}, worker at rest "
              f"{c['worker_rss_after_warmup_mb']:,.0f} | transfer client "
              f"{c['transfer_client_peak_mb']:,.0f} workers {c['transfer_worker_peak_mb']:,.0f}"
              f" | {sol}")
    if decade:
        fixed = next((c["matrix-free"] for c in cells if c["pixels"] == 64800
                      and c["executor"] != "local"), None)
        print_decade(decade, fixed, model.products)
    print(f"\ntotal bench time {time.perf_counter() - t_start:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"cells": cells, "table": rows, "decade": decade,
                                               "model": vars(model)}, indent=1, default=str))


def print_decade(d, fixed, products):
    n_pix = GRIDS[64800][0] * GRIDS[64800][1]
    print("\n## configs/earth-decade-1deg.yaml on dask:local (2 workers x 1 thread)\n")
    print(f"  {d['instants']:,} instants -> {d['observable']:,} observable -> {d['rows']:,} "
          f"rows; ephemeris + observability {d['ephemeris_s']:.1f} s (client peak "
          f"{d['ephemeris_peak_mb']:,.0f} MiB); A would be {d['A_gb']:.0f} GB")
    print(f"  transfer: {d['transfer_rows_per_s']:.1f} rows/s on 2 workers "
          f"({d['sample_rows']} rows in whole tasks of {d['rows_per_task']} spread over the "
          f"decade); peaks: client {d['transfer_client_peak_mb']:,.0f}, workers "
          f"{d['transfer_worker_peak_mb']:,.0f} MiB")
    disk = d["disk_read_mb_s"]
    print(f"  CG product (1 vector): {d['product_stored_s_per_row'] * 1e3:.3f} ms/row from HDF5 "
          f"(page-cached), {d['product_recomputed_s_per_row'] * 1e3:.1f} ms/row recomputing the "
          f"rows on the workers; direct disk read {disk or float('nan'):.0f} MB/s; peaks: "
          f"client {d['product_client_peak_mb']:,.0f}, workers {d['product_worker_peak_mb']:,.0f}"
          f" MiB")
    print(f"  Nystrom pass ({RANK} vectors in {d['nystrom_passes']} passes): "
          f"{d['nystrom_pass_stored_s_per_row'] * 1e3:.2f} ms/row; peaks: client "
          f"{d['nystrom_client_peak_mb']:,.0f}, workers {d['nystrom_worker_peak_mb']:,.0f} MiB")
    c_f = fixed["fixed_s"] if fixed else float("nan")
    print(f"  client work of a solve that does not grow with the rows (QR/SVD of the Nystrom "
          f"factor, sparse LU, Woodbury, selected inversion): {c_f:.0f} s (64,800-pixel cell)")
    rows, row_mb = d["rows"], 8.0 * n_pix / 1e6
    print("\n  Full-run estimate for N workers (throughput measured with N = 2, split evenly; "
          "stored A read at the measured disk rate per worker; a Gaussian solve = one Nystrom "
          f"pass + {products + 1} products + the client work):")
    print("  | N | transfer (h) | CG product, stored A (s) | Nystrom pass (s) | Gaussian solve "
          "(h) | CG product, recomputed A (h) |")
    print("  |---|---|---|---|---|---|")
    for N in (2, 8, 32, 128, 512):
        t_tr = rows / d["transfer_rows_per_s"] * 2 / N
        io = rows * row_mb / disk / N if disk else 0.0
        t_p = max(rows * d["product_stored_s_per_row"] * 2 / N, io)
        t_ny = max(rows * d["nystrom_pass_stored_s_per_row"] * 2 / N, io * d["nystrom_passes"])
        t_rc = rows * d["product_recomputed_s_per_row"] * 2 / N
        t_solve = t_ny + (products + 1) * t_p + c_f
        print(f"  | {N} | {t_tr / 3600:.2f} | {t_p:,.1f} | {t_ny:,.0f} | {t_solve / 3600:.2f} | "
              f"{t_rc / 3600:.2f} |")


if __name__ == "__main__":
    main()
