"""Figures of maps, light curves and visibility (matplotlib, Agg backend, PNG).

Every map panel is plate carree with axes in degrees (east longitude from -180,
north up) and a colour bar; titles carry the metric they illustrate.
"""

from datetime import datetime

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .metrics import COVERAGE_RULE  # noqa: E402

DPI = 130


def _image(grid, values):
    return np.asarray(grid.to_image(np.asarray(values, float)))


def degree_axes(ax, title):
    """Title, degree ticks and labels of a plate-carree map axis."""
    ax.set_title(title, fontsize=9)
    ax.set_xticks(np.arange(-180, 181, 60))
    ax.set_yticks(np.arange(-90, 91, 30))
    ax.set_xlabel("longitude (deg E)", fontsize=8)
    ax.set_ylabel("latitude (deg)", fontsize=8)
    ax.tick_params(labelsize=7)


def map_panel(ax, grid, values, title, cmap="gray", vmin=None, vmax=None, label=None,
              mask=None):
    """Draw one map on ``ax`` with a colour bar; ``mask`` (n_pix bool) greys out pixels."""
    img = _image(grid, values)
    if mask is not None:
        img = np.ma.masked_where(~_image(grid, mask).astype(bool), img)
    cm = plt.get_cmap(cmap).with_extremes(bad="#d9c9a8")
    im = ax.imshow(img, extent=grid.extent_deg, origin="upper", cmap=cm, vmin=vmin, vmax=vmax,
                   interpolation="nearest", aspect="auto")
    degree_axes(ax, title)
    cb = ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.02, extend=_extend(img, vmin, vmax))
    cb.ax.tick_params(labelsize=7)
    if label:
        cb.set_label(label, fontsize=8)
    return im


def _extend(img, vmin, vmax):
    """Colour-bar arrows on the sides where values are clipped by ``vmin`` / ``vmax``."""
    v = np.ma.compressed(np.ma.masked_invalid(img))
    low = vmin is not None and v.size > 0 and v.min() < vmin
    high = vmax is not None and v.size > 0 and v.max() > vmax
    return "both" if low and high else "min" if low else "max" if high else "neither"


def clipped_note(x, vmin, vmax):
    """`` (values a to b, clipped)`` when ``x`` leaves ``[vmin, vmax]``, else ``""``."""
    lo, hi = float(np.nanmin(x)), float(np.nanmax(x))
    return f" (values {lo:.3g} to {hi:.3g}, clipped)" if lo < vmin or hi > vmax else ""


def save(fig, path):
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def metric_text(m):
    return f"PSNR {m['psnr_db']:.1f} dB, r = {m['pearson_r']:.3f}, SSIM {m['ssim']:.3f}"


def maps_figure(path, grid, x_true, x_hat, x_std, coverage, metrics, band="gray", scored=None,
                note="", vmin=0.0):
    """Truth, reconstruction, |error|, posterior std and coverage of one band, one panel.

    ``scored``: the pixels scored (:data:`moonshine.metrics.COVERAGE_RULE`), or None;
    ``note``: what the maps are (e.g. one realization of several), for the title;
    ``vmin``: the albedo at black.
    """
    vmax = float(np.nanpercentile(x_true, 99.5)) or 1.0
    fig, axes = plt.subplots(2, 3, figsize=(15, 6.4), constrained_layout=True)
    map_panel(axes[0, 0], grid, x_true, f"truth ({band})", vmin=vmin, vmax=vmax, label="albedo")
    map_panel(axes[0, 1], grid, x_hat, f"reconstruction ({band}): {metric_text(metrics)}",
              vmin=vmin, vmax=vmax, label="albedo")
    err = np.abs(x_hat - x_true)
    mean_err = np.mean(err[scored] if scored is not None else err)
    where = "the scored pixels" if scored is not None else "all pixels"
    map_panel(axes[0, 2], grid, err, f"absolute error (mean {mean_err:.3f} over {where})",
              cmap="magma", vmin=0, vmax=float(np.percentile(err, 99)) or None, label="albedo")
    if x_std is not None:
        map_panel(axes[1, 0], grid, x_std, "posterior std", cmap="viridis",
                  vmin=0, vmax=float(np.percentile(x_std, 99)) or None, label="albedo")
    else:
        axes[1, 0].axis("off")
    cov = coverage / coverage.max() if coverage.max() > 0 else coverage
    n_seen = int(np.count_nonzero(coverage > 0))
    map_panel(axes[1, 1], grid, cov, f"coverage: {n_seen} of {grid.n_pix} pixels seen "
              "(tan: never)", cmap="inferno", vmin=0, vmax=1, mask=coverage > 0,
              label="relative contribution")
    if scored is not None:
        map_panel(axes[1, 2], grid, x_hat, f"reconstruction over the {int(scored.sum())} "
                  f"pixels scored ({COVERAGE_RULE})", vmin=vmin, vmax=vmax,
                  mask=scored, label="albedo")
    else:
        axes[1, 2].axis("off")
    if note:
        fig.suptitle(note, fontsize=10)
    return save(fig, path)


def single_map(path, grid, values, title, cmap="gray", vmin=None, vmax=None, label=None,
               mask=None):
    fig, ax = plt.subplots(figsize=(7.5, 3.6), constrained_layout=True)
    map_panel(ax, grid, values, title, cmap=cmap, vmin=vmin, vmax=vmax, label=label, mask=mask)
    return save(fig, path)


def rgb_figure(path, grid, x_true, x_hat, metrics, note=""):
    """Truth and reconstruction as RGB composites (bands r, g, b), same stretch; ``note``
    as in :func:`maps_figure`."""
    scale = float(np.percentile(x_true, 99.5)) or 1.0
    fig, axes = plt.subplots(1, 2, figsize=(14, 3.8), constrained_layout=True)
    for ax, x, title in ((axes[0], x_true, "truth (RGB)"),
                         (axes[1], x_hat, f"reconstruction (RGB): {metric_text(metrics)}")):
        title += clipped_note(x / scale, 0.0, 1.0).replace("values", "relative values")
        img = np.clip(np.moveaxis(_image(grid, x), 0, -1) / scale, 0, 1)
        ax.imshow(img, extent=grid.extent_deg, origin="upper", aspect="auto",
                  interpolation="nearest")
        degree_axes(ax, title)
    if note:
        fig.suptitle(note, fontsize=10)
    return save(fig, path)


def _dates(utc):
    return [datetime.strptime(s.decode() if isinstance(s, bytes) else s, "%Y-%m-%dT%H:%M:%SZ")
            for s in utc]


def light_curve_figure(path, utc, y, y_pred, sigma, unit="W m$^{-2}$ sr$^{-1}$",
                       quantity="radiance", title="", sigma_name="sigma"):
    """Observed and predicted single-pixel brightness against time, and the residual.

    ``quantity``: what ``y`` is (radiance for a pixel of the Moon, flux for a planet);
    ``title``: what the curve is, before its counts; ``sigma_name``: what ``sigma`` is.
    """
    t = _dates(utc)
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(11, 5.2), sharex=True, height_ratios=[3, 1.3],
                                 constrained_layout=True)
    ms = 4 if len(t) < 2000 else 1
    # The prediction as wider discs under the data: an orange rim around each observed
    # point (or each night's streak) shows both, where either on top of the other alone
    # hides it, and a line would join nights and observatories the prediction does not.
    # The discs are over twice as wide, so the rim shows around dots of about a pixel
    # (a year of 3-minute points) too.
    dot = ms * 0.6  # the data's dots (pt)
    pred, = a0.plot(t, y_pred, "o", ms=2 * dot + 1, mew=0, color="tab:orange", zorder=2,
                    label="predicted A x_hat")
    obs, = a0.plot(t, y, "o", ms=dot, mew=0, color="k", zorder=3, label="observed y")
    a0.set_ylabel(f"{quantity} ({unit})", fontsize=8)
    a0.legend(handles=[obs, pred], fontsize=8, markerscale=3 / dot)
    res = (np.asarray(y) - np.asarray(y_pred)) / sigma
    a1.plot(t, res, ".", ms=ms, color="tab:blue")
    a1.axhline(0, color="k", lw=0.5)
    a1.set_ylabel(f"residual / {sigma_name.split(' (')[0]}", fontsize=8)  # the title qualifies
    rms = np.sqrt(np.mean(res**2))
    a0.set_title(f"{title or 'light curve'}: {len(t)} observations, residual rms {rms:.2f} "
                 f"{sigma_name}", fontsize=9)
    fig.autofmt_xdate()
    return save(fig, path)


def visibility_figure(path, grid, x_true, rows, labels, title=""):
    """Fig. 4: the part of the Earth both sunlit and seen from the Moon at a few instants.

    ``rows`` (k, n_pix): each instant's weight of every pixel (e.g.
    :func:`moonshine.stages.sunlit_and_seen_from_moon`; a pixel contributes where it is
    positive), drawn over the truth map as a colour; ``title``: which instants these are.
    """
    k = len(rows)
    fig, axes = plt.subplots(1, k, figsize=(5.2 * k, 2.9), constrained_layout=True, squeeze=False)
    vmax = float(np.percentile(x_true, 99.5)) or 1.0
    for ax, row, label in zip(axes[0], rows, labels, strict=True):
        ax.imshow(_image(grid, x_true), extent=grid.extent_deg, origin="upper", cmap="gray",
                  vmin=0, vmax=vmax, aspect="auto", interpolation="nearest")
        w = np.ma.masked_where(_image(grid, row) <= 0,
                               _image(grid, row / max(float(row.max()), 1e-300)))
        im = ax.imshow(w, extent=grid.extent_deg, origin="upper", cmap="autumn", alpha=0.65,
                       vmin=0, vmax=1, aspect="auto", interpolation="nearest")
        degree_axes(ax, f"{label}: {np.mean(row > 0) * 100:.0f}% of pixels contribute")
        cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        cb.set_label("relative weight", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, path)


def clouds_figure(path, grid, cover_bins, x_mean, x_variants, runs, variants,
                  uniform_psnr_db=None):
    """Fig. 6: two nights' cloud cover, the mean-cloud truth and the three reconstructions;
    ``uniform_psnr_db``, the uniform fit to the cloudy data, is named in the suptitle."""
    fig, axes = plt.subplots(2, 3, figsize=(15, 6.4), constrained_layout=True)
    if uniform_psnr_db is not None:
        fig.suptitle(f"PSNR and r over the pixels scored; a uniform map fitted to the cloudy "
                     f"data scores {uniform_psnr_db:.1f} dB", fontsize=10)
    for ax, i, tag in ((axes[0, 0], 0, "a"), (axes[0, 1], len(cover_bins) // 2, "b")):
        map_panel(ax, grid, cover_bins[i], f"({tag}) cloud cover, night {i}", cmap="Blues_r",
                  vmin=0, vmax=1, label="cover")
    vmax = float(np.percentile(x_mean, 99.5)) or 1.0
    map_panel(axes[0, 2], grid, x_mean, "(c) truth under mean cloud cover", vmin=0, vmax=vmax,
              label="albedo")
    titles = {"baseline": "(d) baseline: observations of the mean-cloud map",
              "iid": "(e) clouds treated as i.i.d. noise",
              "marginalized": "(f) nightly clouds marginalized"}
    first = {r["variant"]: r for r in runs[::-1]}
    for ax, name in zip(axes[1], ("baseline", "iid", "marginalized"), strict=True):
        x = x_variants[variants.index(name)]
        m = first[name]
        map_panel(ax, grid, x, f"{titles[name]}\nPSNR {m['psnr_db']:.1f} dB, "
                  f"r = {m['pearson_r']:.3f}{clipped_note(x, 0, vmax)}", vmin=0, vmax=vmax,
                  label="albedo")
    return save(fig, path)
