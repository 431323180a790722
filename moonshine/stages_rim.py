"""Stages of the ``rim`` kind: single-shot rim reflectance imaging (paper Sec. 3.1, Fig. 3).

``transfer`` builds one row per sample point on the dark limb at the (single) observable
instant (:mod:`moonshine.transport.rim`); ``observe`` and ``reconstruct`` are the generic
stages plus, with ``noise.realizations`` > 1, independent noise draws of every level and
their reconstructions; ``report`` runs the generic report, replaces each run's metrics by
their mean over the realizations (with the spread and the per-realization values) and
adds the Fig. 3 panel.  One noisy photo is one draw of a random variable: at 40 dB its
quality scatters by a few tenths of a dB from draw to draw, so the comparisons of Fig. 3
(resolutions, noise levels) are made on the means.  :func:`rim_panel` draws the
two-resolution panel (Fig. 3d-i) from finished results folders::

    python -m moonshine.stages_rim results/earth-rim-0.4 results/earth-rim-0.07 fig3_di.png
"""

import json
import sys
import time
from pathlib import Path

import numpy as np

from . import stages as S
from .pipeline import extends, folder_field, stage
from .stages import _create_A, publish, report_stage, score

#: Sampling rule, recorded with the transfer stage (see moonshine.transport.rim).
SAMPLING_RULE = (
    "lines evenly spaced (centres of equal sub-arcs) over position angles within "
    "90 deg - {margin:g} deg of the anti-Sun direction on the sky, narrowed so that no "
    "sub-sample is sunlit; point k centred k * resolution inside the topocentric limb; "
    "square resolution element, {s} x {s} sub-samples, off-disk ones count as 0; horizon "
    "cut of each Earth pixel by the analytic ramp (linear height over a rectangular pixel)")


@stage("transfer", "3", upstream=("ephemeris", "observability"),
       sections=("grid", "target", "scene.brdf"), kinds=("rim",))
def rim_transfer_stage(ctx, out):
    """Rows of A for every sample point of every observable instant (normally one)."""
    from .transport import rim

    exp = ctx.exp
    eph, obs = ctx.inputs["ephemeris"], ctx.inputs["observability"]
    grid = exp.grid.build()
    spec = exp.target.sample_points
    idx = np.flatnonzero(obs["mask"][:])
    S.observability.require_observable(obs.attrs, len(idx), exp)
    n_per = spec.lines * spec.points
    A = _create_A(out, n_per * len(idx), grid.n_pix, np.float64)
    per_row = {k: [] for k in ("line", "depth", "depth_arcsec", "sky_arcsec", "lat_deg",
                               "lon_deg", "visible_fraction", "on_disk_fraction")}
    per_line = {"phi_deg": [], "pa_deg": []}
    geometry, build_s, max_sun = [], 0.0, -1.0
    bar = ctx.progress("transfer", len(idx) * n_per, unit="rows")
    for n, t in enumerate(idx):
        sun, moon, observer = (eph[k][t] for k in ("sun_km", "moon_km", "observer_km"))
        erot, mrot = eph["earth_rot"][t], eph["moon_rot"][t]
        t0 = time.perf_counter()
        s = rim.rim_samples(sun, moon, observer, spec.lines, spec.points,
                            spec.resolution_arcsec, spec.subsamples, moon_rot=mrot)
        A[n * n_per:(n + 1) * n_per] = rim.rim_matrix(
            s, sun, erot, grid, hapke_params=exp.target.brdf.params or None,
            supersample=exp.grid.supersample)
        build_s += time.perf_counter() - t0
        s["visible_fraction"] = rim.point_visibility(s, erot, grid, exp.grid.supersample)
        s["on_disk_fraction"] = s["on_disk"].mean(axis=1)
        for k, v in per_row.items():
            v.append(s[k])
        for k, v in per_line.items():
            v.append(s[k])
        if n == 0:
            out["sub_sky_arcsec"] = s["sub_sky_arcsec"].astype(np.float32)
        max_sun = max(max_sun, float(np.nanmax(s["sun_sine"])))
        geometry.append({"radius_arcsec": s["frame"]["radius_rad"] / rim.ARCSEC_RAD,
                         "distance_km": s["frame"]["distance_km"],
                         "bright_limb_pa_deg": s["frame"]["bright_limb_pa_deg"],
                         "arc_deg": list(s["arc_deg"])})
        bar.update(n_per)
    bar.close()
    for k, v in per_row.items():
        out[k] = np.concatenate(v) if v else np.zeros((0, 2) if k == "sky_arcsec" else 0)
    for k, v in per_line.items():
        out[k] = np.array(v).reshape(len(idx), spec.lines)
    time_index = np.repeat(idx, n_per)
    out["time_index"] = time_index
    out["bin"] = obs["bin"][:][time_index]
    coverage = np.asarray(A[:]).sum(axis=0) if A.shape[0] else np.zeros(grid.n_pix)
    out["coverage"] = coverage
    seen = int(np.sum(coverage > 0))
    out.attrs["n_rows"] = len(time_index)
    out.attrs["n_dropped"] = 0
    out.attrs["n_pixels_seen"] = seen
    out.attrs["matrix_seconds"] = build_s
    out.attrs["max_sun_altitude_deg"] = float(np.degrees(np.arcsin(max_sun)))
    out.attrs["geometry"] = json.dumps(geometry)
    out.attrs["sampling_rule"] = SAMPLING_RULE.format(margin=rim.DEFAULT_CUSP_MARGIN_DEG,
                                                      s=spec.subsamples)
    out.attrs["unit"] = "W m^-2 sr^-1 per unit Earth albedo (mean radiance of a resolution element)"
    out.attrs["summary"] = (f"A {A.shape[0]} x {A.shape[1]} ({spec.lines} lines x {spec.points} "
                            f"points at {spec.resolution_arcsec:g}\", {spec.subsamples}x"
                            f"{spec.subsamples} sub-samples) in {build_s:.1f} s, {seen} pixels "
                            "seen")


# --- observe, reconstruct: independent realizations --------------------------------

#: Metrics whose spread over realizations is reported.
SPREAD_KEYS = ("psnr_db", "pearson_r", "ssim")


@stage("observe", extends("observe", "2"), upstream=("transfer", "scene"), sections=("noise",),
       kinds=("rim",))
def rim_observe_stage(ctx, out):
    """The generic observations (realization 0) and, for ``j = 1 .. realizations - 1``,
    ``y_realizations[j - 1]`` drawn at every level ``k`` from ``default_rng([seed, k, j])``."""
    S.observe_stage(ctx, out)
    exp = ctx.exp
    n_real = exp.noise.realizations
    out.attrs["realizations"] = n_real
    if n_real == 1:
        return
    y_clean = out["y_clean"][:]
    out["y_realizations"] = np.stack([  # (realizations - 1, levels, bands, observations)
        S.noisy_levels(y_clean, exp.noise.levels, exp.noise.seed, stream=j)[0]
        for j in range(1, n_real)])
    out.attrs["summary"] = out.attrs["summary"] + f", {n_real} realizations"


@stage("reconstruct", extends("reconstruct", "2"), upstream=("transfer", "observe"),
       sections=("reconstruction", "grid"), kinds=("rim",))
def rim_reconstruct_stage(ctx, out):
    """The generic reconstruction, then one per level of every further realization
    (``x_hat_realizations``, realizations - 1 x levels x bands x pixels), one pass over A."""
    S.reconstruct_stage(ctx, out)
    ob = ctx.inputs["observe"]
    if "y_realizations" not in ob:
        return
    exp = ctx.exp
    y_r = ob["y_realizations"][:]
    n_more, n_levels = y_r.shape[:2]
    sigma = np.tile(ob["sigma_levels"][:], (n_more, 1))
    bar = ctx.progress("realizations",
                       n_more * n_levels * S.solve_steps(exp.reconstruction, y_r.shape[2]),
                       unit="steps")
    x_hat, _, diags = S._solve_levels(ctx.inputs["transfer"]["A"],
                                      y_r.reshape((n_more * n_levels,) + y_r.shape[2:]), sigma,
                                      exp.grid.build(), exp.reconstruction, bar, ctx.executor)
    bar.close()
    out["x_hat_realizations"] = x_hat.reshape((n_more, n_levels) + x_hat.shape[1:])
    out.attrs["realization_strengths"] = json.dumps(S._json_safe(
        [[d["strength"] for d in diags[j * n_levels:(j + 1) * n_levels]]
         for j in range(n_more)]))


def _combine_realizations(ctx, metrics):
    """Each run's metrics become their mean over the realizations (in place)."""
    from .metrics import realization_entry, summarize_realizations

    rc = ctx.inputs["reconstruct"]
    if "x_hat_realizations" not in rc:
        return
    exp = ctx.exp
    grid = exp.grid.build()
    x_true = ctx.inputs["scene"]["x_true"][:]
    coverage = ctx.inputs["transfer"]["coverage"][:]
    x_r = rc["x_hat_realizations"][:]
    strengths = json.loads(rc.attrs["realization_strengths"])
    levels = exp.noise.levels
    runs = metrics.get("runs") or [{**{k: metrics[k] for k in ("psnr_db", "pearson_r", "ssim",
                                                                "regions", "hemispheres",
                                                                "all_pixels", "strength")},
                                    "noise_psnr_db": levels[0]}]
    combined = []
    for k, run in enumerate(runs):
        per = [run] + [{"noise_psnr_db": run["noise_psnr_db"],
                        **score(x_r[j, k], x_true, grid, coverage)[0],
                        "strength": strengths[j][k]} for j in range(len(x_r))]
        combined.append(realization_entry(per, SPREAD_KEYS))
    for key in ("psnr_db", "pearson_r", "ssim", "regions", "hemispheres", "all_pixels",
                "strength"):
        metrics[key] = combined[0][key]
    if "bands" in metrics:  # the headline's, so that its r is their mean again
        from .metrics import coverage_mask, map_metrics

        seen = coverage_mask(coverage)
        metrics["bands"] = summarize_realizations(
            [metrics["bands"]] + [{b: map_metrics(x_r[j, 0, i], x_true[i], grid, seen)
                                   for i, b in enumerate(exp.scene.bands)}
                                  for j in range(len(x_r))], ())[0]
    metrics["realizations"] = len(x_r) + 1
    metrics["spread"] = combined[0]["spread"]
    metrics["realization_rule"] = ("repeat j >= 1 draws the noise of level k from "
                                   "default_rng([noise.seed, k, j]); metrics (bands too) are "
                                   "means over the repeats, spread: sample std, standard error "
                                   "of the mean, extremes; maps, figures and std_calibration "
                                   "are of repeat 0")
    if "runs" in metrics:
        metrics["runs"] = combined
    metrics["headline_run"] = S.run_label(combined[0])


# --- report -------------------------------------------------------------------------

#: Generic figures that assume a time series; a single shot has none.
_TIME_SERIES_FIGURES = ("light_curve.png", "visible_regions.png")


@stage("report", extends("report", "2"), upstream=("ephemeris", "observability", "transfer",
                                                   "scene", "observe", "reconstruct"),
       sections=("output",), kinds=("rim",))
def rim_report_stage(ctx, out):
    """The generic report (metrics, maps, reconstruction.h5) plus the Fig. 3 panels."""
    t_start = time.perf_counter()

    def build(tmp):
        metrics = S.staged_report(report_stage, ctx, out, tmp, "generic",
                                  skip=_TIME_SERIES_FIGURES)
        _combine_realizations(ctx, metrics)
        tr = ctx.inputs["transfer"]
        metrics["rim"] = {**ctx.exp.target.sample_points.model_dump(),
                          "n_rows": int(tr.attrs["n_rows"]),
                          "matrix_seconds": float(tr.attrs["matrix_seconds"]),
                          "max_sun_altitude_deg": float(tr.attrs["max_sun_altitude_deg"]),
                          "geometry": json.loads(tr.attrs["geometry"]),
                          "sampling_rule": tr.attrs["sampling_rule"]}
        if ctx.exp.output.figures and tr.attrs["n_rows"]:
            fig3_figure(tmp / "figures" / "fig3.png", ctx, metrics)
            profiles_figure(tmp / "figures" / "rim_profiles.png", ctx)
        metrics["seconds"]["report"] = time.perf_counter() - t_start
        return metrics

    publish(ctx.results_dir, build, ctx.exp.name, field=folder_field(ctx.exp))


# --- figures ------------------------------------------------------------------------

def _rgb(grid, x, bands, scale, keep=None):
    """``(n_lat, n_lon, 3)`` image of bands r, g, b of ``x`` (bands, n_pix), or gray;
    pixels outside ``keep`` (n_pix bool) are dimmed to a quarter."""
    order = [bands.index(c) for c in "rgb"] if set(bands) >= {"r", "g", "b"} else [0, 0, 0]
    img = np.clip(np.moveaxis(np.asarray(grid.to_image(x[order])), 0, -1) / scale, 0, 1)
    if keep is not None:
        img = np.where(np.asarray(grid.to_image(keep))[..., None], img, 0.25 * img)
    return img


def _map_axes(ax, grid, img, title):
    from . import plots

    ax.imshow(img, extent=grid.extent_deg, origin="upper", aspect="auto",
              interpolation="nearest")
    plots.degree_axes(ax, title)


def _run_title(run, prefix=""):
    sp, k = run.get("spread", {}), run.get("realizations", 1)
    pm = {q: f" +- {sp[q]['std']:.2f}" if q in sp else "" for q in ("psnr_db", "pearson_r")}
    return (f"{prefix}{run['noise_psnr_db']:g} dB noise: PSNR {run['psnr_db']:.1f}"
            f"{pm['psnr_db']} dB, r = {run['pearson_r']:.3f}{pm['pearson_r']}"
            + (f"\n(mean +- std of {k} noise draws; map of draw 0)" if k > 1 else ""))


def disk_panel(ax, eph, tr, t, zoom=True):
    """Fig. 3a: the lunar disk as seen (sunlit part, sky north up, east left) and the points."""
    from .transport import rim

    img = rim.disk_image(eph["sun_km"][t], eph["moon_km"][t], eph["observer_km"][t], n=501)
    rad = img["radiance"]
    peak = np.nanmax(rad) or 1.0
    show = np.where(img["on_disk"], 0.12 + 0.88 * np.sqrt(np.nan_to_num(rad) / peak), 0.0)
    x, y = img["east_arcsec"], img["north_arcsec"]
    ext = (x[0], x[-1], y[0], y[-1])
    ax.imshow(show, extent=ext, origin="lower", cmap="gray", vmin=0, vmax=1)
    sky = tr["sky_arcsec"][:]
    ax.plot(sky[:, 0], sky[:, 1], ".", color="lime", ms=1.0)
    ax.set_xlim(x[-1], x[0])  # east to the left, as on the sky
    ax.set_ylim(y[0], y[-1])
    ax.set_xlabel("east (arcsec)", fontsize=8)
    ax.set_ylabel("north (arcsec)", fontsize=8)
    ax.tick_params(labelsize=7)
    geo = json.loads(tr.attrs["geometry"])[0]
    ax.set_title(f"(a) {len(sky)} points on {tr['phi_deg'].shape[1]} lines, dark limb "
                 f"(bright limb PA {geo['bright_limb_pa_deg']:.0f} deg)", fontsize=9)
    if zoom:
        _limb_inset(ax, tr, geo["radius_arcsec"])


def _limb_inset(ax, tr, radius_arcsec, n_show=12):
    """Zoom on the limb end of the middle line: points (green), sub-samples (yellow)."""
    import matplotlib.patches as mpatches

    line = tr["line"][:]
    mid = int(np.median(line))
    on_line = np.flatnonzero(line == mid)
    sel = on_line[:n_show]
    c = tr["sky_arcsec"][:][sel]
    sub = tr["sub_sky_arcsec"][:][sel].reshape(-1, 2)
    res = float(tr["depth_arcsec"][sel[1]]) if len(sel) > 1 else 1.0
    centre = c[len(c) // 3]
    span = 0.5 * res * max(len(c), 4)
    ins = ax.inset_axes([0.02, 0.02, 0.4, 0.4])
    ins.set_facecolor("0.25")  # the dark disk
    # Off the disk: beyond the limb circle (radius ~ the angular radius on the gnomonic
    # plane), drawn as a finely sampled arc (a Bezier circle is off by ~0.25" at 900").
    pa = np.arctan2(centre[0], centre[1])
    t = pa + np.linspace(-1, 1, 201) * 4 * span / radius_arcsec
    arc = np.stack([np.sin(t), np.cos(t)], -1)
    ring = np.concatenate([radius_arcsec * arc, (radius_arcsec + 10 * span) * arc[::-1]])
    ins.add_patch(mpatches.Polygon(ring, closed=True, color="black", zorder=0))
    ins.plot(sub[:, 0], sub[:, 1], ".", color="yellow", ms=1.2)
    ins.plot(c[:, 0], c[:, 1], "o", mfc="none", mec="lime", ms=4)
    ins.set_xlim(centre[0] + span, centre[0] - span)
    ins.set_ylim(centre[1] - span, centre[1] + span)
    ins.set_aspect("equal")
    ins.set_xticks([])
    ins.set_yticks([])
    ins.set_title(f"line {mid}: the first {len(c)} of {len(on_line)}\npoints, {res:g}\" apart",
                  fontsize=7, color="w", pad=2,
                  bbox={"facecolor": "black", "alpha": 0.75, "pad": 1.5, "edgecolor": "none"})
    for side in ins.spines.values():
        side.set_color("lime")


def fig3_figure(path, ctx, metrics):
    """Fig. 3a-f of one resolution: disk and points, visible Earth, contributions,
    reconstructions at each noise level."""
    import matplotlib.pyplot as plt

    from . import plots

    exp = ctx.exp
    grid = exp.grid.build()
    eph, tr, sc, rc = (ctx.inputs[n] for n in ("ephemeris", "transfer", "scene", "reconstruct"))
    bands = exp.scene.bands
    x_true, x_levels = sc["x_true"][:], rc["x_hat_levels"][:]
    coverage = tr["coverage"][:]
    runs = metrics.get("runs") or [{**metrics, "noise_psnr_db": exp.noise.levels[0]}]
    n_rec = len(runs)
    scale = float(np.percentile(x_true, 99.5)) or 1.0
    fig, axes = plt.subplots(2, max(3, n_rec), figsize=(5.2 * max(3, n_rec), 7.6),
                             constrained_layout=True, squeeze=False)
    disk_panel(axes[0, 0], eph, tr, int(tr["time_index"][0]))
    seen = coverage > 0
    scored = score(x_levels[0], x_true, grid, coverage)[1]
    _map_axes(axes[0, 1], grid, _rgb(grid, x_true, bands, scale, seen),
              f"(b) visible to both Sun and Moon: {int(seen.sum())} of {grid.n_pix} pixels")
    plots.map_panel(axes[0, 2], grid, coverage / max(coverage.max(), 1e-300),
                    "(c) contribution per unit albedo (column sums of A); tan: unseen",
                    cmap="inferno",
                    vmin=0, vmax=1, mask=seen, label="relative")
    for ax in axes[0, 3:]:
        ax.axis("off")
    res = exp.target.sample_points.resolution_arcsec
    for k, run in enumerate(runs):
        _map_axes(axes[1, k], grid, _rgb(grid, x_levels[k], bands, scale, scored),
                  _run_title(run, f"({chr(ord('d') + k)}) {res:g}\", "))
    axes[1, 0].text(0.01, 0.02, "dimmed: not scored", transform=axes[1, 0].transAxes,
                    color="w", fontsize=7)
    for ax in axes[1, n_rec:]:
        ax.axis("off")
    fig.suptitle(f"{exp.name}: single shot from {exp.observer.label} at "
                 f"{eph['utc'][int(tr['time_index'][0])].decode()}", fontsize=10)
    fig.savefig(path, dpi=plots.DPI)
    plt.close(fig)
    return path


def profiles_figure(path, ctx, n_show=5):
    """Observed and predicted radiance along a few lines, and the Earth's visible fraction."""
    import matplotlib.pyplot as plt

    from . import plots

    tr, ob, rc = (ctx.inputs[n] for n in ("transfer", "observe", "reconstruct"))
    A = tr["A"][:]
    line, depth_as = tr["line"][:], tr["depth_arcsec"][:]
    vis = tr["visible_fraction"][:]
    y, sigma = ob["y"][0], ob["sigma"][0]
    pred = A @ rc["x_hat"][0]
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(12, 4.2), constrained_layout=True)
    picks = np.unique(np.linspace(0, line.max(), n_show).round().astype(int))
    for ln in picks:
        sel = line == ln
        p = a0.plot(depth_as[sel], y[sel], ".", ms=3, label=f"line {ln}")
        a0.plot(depth_as[sel], pred[sel], "-", lw=0.8, color=p[0].get_color())
        a1.plot(depth_as[sel], vis[sel], ".-", ms=3, lw=0.8, color=p[0].get_color())
    lin = max(depth_as[1] if len(depth_as) > 1 else 1.0, 1e-3)
    # Ticks at 0 and the decades past the linear part only: symlog's own put 0, 0.01 and
    # 0.1 on top of each other.
    ticks = [0.0] + [10.0**k for k in range(-2, 4) if lin < 10.0**k <= 1.01 * depth_as.max()]
    for ax in (a0, a1):
        ax.set_xscale("symlog", linthresh=lin)
        ax.set_xticks(ticks, [f"{v:g}" for v in ticks])
        ax.minorticks_off()
    a0.set_xlabel("distance inside the limb (arcsec)", fontsize=8)
    a1.set_xlabel("distance inside the limb (arcsec)", fontsize=8)
    a0.set_ylabel("radiance, first band (W m$^{-2}$ sr$^{-1}$)", fontsize=8)
    a1.set_ylabel("Earth's disk fraction above the horizon", fontsize=8)
    level = ob.attrs["psnr_db"][0]
    a0.set_title(f"observed (dots; {level:g} dB, draw 0: sigma {sigma:.2g} W m$^{{-2}}$ "
                 "sr$^{-1}$) and predicted A x_hat (lines)", fontsize=9)
    a1.set_title("earthrise: visible fraction along the lines", fontsize=9)
    a0.legend(fontsize=7)
    fig.savefig(path, dpi=plots.DPI)
    plt.close(fig)
    return path


def rim_panel(results_dirs, path):
    """Fig. 3d-i: reconstructions of several rim results (rows) at each noise level (columns).

    ``results_dirs``: folders written by the rim report (``reconstruction.h5`` with
    ``x_hat_levels``, ``metrics.json`` with ``runs``).  The truth is the first column.
    """
    import h5py
    import matplotlib.pyplot as plt

    from . import plots
    from .config import Experiment

    rows = []
    for d in map(Path, results_dirs):
        with h5py.File(d / "reconstruction.h5", "r") as f:
            exp = Experiment.model_validate(json.loads(f.attrs["config"]))
            x_true = f["x_true"][:]
            levels = f["x_hat_levels"][:] if "x_hat_levels" in f else f["x_hat"][:][None]
            coverage = f["coverage"][:]
            psnrs = list(np.atleast_1d(f.attrs["psnr_db"]))
        grid = exp.grid.build()
        met = json.loads((d / "metrics.json").read_text())
        runs = met.get("runs") or [{**met, "noise_psnr_db": psnrs[0]}]
        rows.append((exp, grid, x_true, levels, coverage, runs))
    n_col = 1 + max(len(r[3]) for r in rows)
    fig, axes = plt.subplots(len(rows), n_col, figsize=(4.6 * n_col, 2.9 * len(rows)),
                             constrained_layout=True, squeeze=False)
    letter = ord("d")
    for i, (exp, grid, x_true, levels, coverage, runs) in enumerate(rows):
        bands = exp.scene.bands
        scale = float(np.percentile(x_true, 99.5)) or 1.0
        res = exp.target.sample_points.resolution_arcsec
        seen = score(levels[0], x_true, grid, coverage)[1]
        _map_axes(axes[i, 0], grid, _rgb(grid, x_true, bands, scale, seen),
                  f"truth ({res:g}\" run; dimmed: not scored)")
        for k, run in enumerate(runs):
            _map_axes(axes[i, k + 1], grid, _rgb(grid, levels[k], bands, scale, seen),
                      _run_title(run, f"({chr(letter)}) {res:g}\", "))
            letter += 1
        for ax in axes[i, len(runs) + 1:]:
            ax.axis("off")
    fig.savefig(path, dpi=plots.DPI)
    plt.close(fig)
    return path


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit("usage: python -m moonshine.stages_rim RESULTS_DIR [RESULTS_DIR ...] OUT.png")
    print(rim_panel(sys.argv[1:-1], sys.argv[-1]))
