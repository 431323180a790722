"""Reconstruction quality: PSNR, Pearson r and SSIM of maps against a truth.

Maps are ``(n_pix,)`` or ``(n_bands, n_pix)`` in grid pixel order, with values on
the albedo scale (peak 1).  PSNR pools the bands' squared errors; r and SSIM are means
of the bands'.  ``mask`` (n_pix,) selects the pixels scored, usually
those the observations see (:func:`coverage_mask`); all bands share it.
"""

from functools import lru_cache

import numpy as np
from scipy.ndimage import gaussian_filter

DEFAULT_COVERAGE_THRESHOLD = 1e-3
#: That rule in words (``metrics.json``'s ``coverage_threshold``).
COVERAGE_RULE = "coverage > 1e-3 of its maximum"  # DEFAULT_COVERAGE_THRESHOLD (a test ties them)


def coverage_mask(coverage, threshold=DEFAULT_COVERAGE_THRESHOLD):
    """Pixels whose coverage (column sum of ``A``) exceeds ``threshold * max(coverage)``."""
    coverage = np.asarray(coverage, float)
    return coverage > threshold * coverage.max()


def longitude_mask(grid, lon_min_deg, lon_max_deg):
    """Pixels with centre longitude in ``[lon_min, lon_max)`` degrees east (wraps if min > max)."""
    lon = (np.degrees(grid.lon_rad) + 180.0) % 360.0 - 180.0
    lo = (lon_min_deg + 180.0) % 360.0 - 180.0
    hi = (lon_max_deg + 180.0) % 360.0 - 180.0
    if lon_max_deg - lon_min_deg >= 360.0:
        return np.ones(grid.n_pix, bool)
    if lo < hi:
        return (lon >= lo) & (lon < hi)
    return (lon >= lo) | (lon < hi)


def _select(x_hat, x_true, mask):
    a, b = np.atleast_2d(np.asarray(x_hat, float)), np.atleast_2d(np.asarray(x_true, float))
    if mask is None:
        return a.ravel(), b.ravel()
    mask = np.asarray(mask, bool)
    return a[:, mask].ravel(), b[:, mask].ravel()


def psnr_db(x_hat, x_true, mask=None, peak=1.0):
    """``10 log10(peak**2 / MSE)`` over masked pixels of all bands, dB."""
    a, b = _select(x_hat, x_true, mask)
    if a.size == 0:
        return float("nan")
    mse = np.mean((a - b) ** 2)
    return float("inf") if mse == 0 else float(10.0 * np.log10(peak**2 / mse))


def pearson_r(x_hat, x_true, mask=None):
    """Pearson correlation over masked pixels; of several bands, the mean of the bands'.

    Pooling the bands' values would reward their different mean levels: a map holding
    only each band's mean scores r = 0.95 pooled over Mars's 13 bands, whose own
    correlations are 0.5-0.6.
    """
    x_hat, x_true = np.atleast_2d(np.asarray(x_hat, float)), np.atleast_2d(
        np.asarray(x_true, float))
    if len(x_hat) > 1:
        return float(np.mean([pearson_r(a, b, mask) for a, b in zip(x_hat, x_true,
                                                                     strict=True)]))
    a, b = _select(x_hat, x_true, mask)
    if a.size < 2:
        return float("nan")
    a, b = a - a.mean(), b - b.mean()
    den = np.sqrt(np.sum(a * a) * np.sum(b * b))
    return float(np.sum(a * b) / den) if den > 0 else float("nan")


def ssim_map(img1, img2, sigma=1.5, data_range=1.0, k1=0.01, k2=0.03):
    """Local SSIM of two images ``(..., n_lat, n_lon)`` (Wang et al. 2004, Eq. 13).

    Local statistics use an isotropic Gaussian window of std ``sigma`` pixels
    (Wang et al.: 1.5, an 11 x 11 window), wrapping in longitude (the last axis)
    and mirrored at the poles.  ``C1 = (k1 L)**2``, ``C2 = (k2 L)**2`` with
    ``L = data_range``.
    """
    x = np.asarray(img1, float)
    y = np.asarray(img2, float)
    lead = x.ndim - 2
    sig = (0.0,) * lead + (sigma, sigma)
    mode = ["nearest"] * lead + ["reflect", "wrap"]
    f = lambda a: gaussian_filter(a, sig, mode=mode, truncate=3.5)  # radius 5 at sigma 1.5
    mx, my = f(x), f(y)
    vx = f(x * x) - mx * mx
    vy = f(y * y) - my * my
    cxy = f(x * y) - mx * my
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    return ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))


@lru_cache(maxsize=8)
def _healpix_image(grid):
    """``(n_lon, n_lat, factor, pix)``: the lat-lon image SSIM runs on for a HEALPix grid,
    at ``factor`` times ``4 nside x 2 nside`` (about the grid's own resolution, so that the
    windows span cells, not the inside of one), the least power of 2 at which its cell
    centres fall in every pixel (at 1, its 2 nside rows miss half the 4 nside - 1 rings),
    and the pixel of each image cell, raveled."""
    factor = 1
    while True:
        n_lon, n_lat = 4 * grid.nside * factor, 2 * grid.nside * factor
        pix = grid.to_image(np.arange(grid.n_pix), n_lon, n_lat).ravel()
        if len(np.unique(pix)) == grid.n_pix:
            return n_lon, n_lat, factor, pix
        factor *= 2


def ssim(x_hat, x_true, grid, mask=None, sigma=1.5, **kw):
    """Mean SSIM of the maps over the pixels of ``mask`` (all if None), averaged over
    bands (:func:`ssim_map`; ``sigma`` in cells of a lat-lon grid).

    Windows run over the whole map; ``mask`` only selects which local values are
    averaged.  A lat-lon map is its own image.  A HEALPix map is sampled on the image of
    :func:`_healpix_image` (windows of ``sigma`` times its factor, the same angle), and
    the local SSIM averaged within each pixel first, so each (equal-area) pixel counts
    once.
    """
    a, b = (np.atleast_2d(np.asarray(v, float)) for v in (x_hat, x_true))
    sel = np.ones(grid.n_pix, bool) if mask is None else np.asarray(mask, bool)
    if not sel.any():
        return float("nan")
    if grid.kind != "healpix":
        s = ssim_map(grid.to_image(a), grid.to_image(b), sigma=sigma, **kw)
        return float(s[:, grid.to_image(sel)].mean())
    n_lon, n_lat, factor, pix = _healpix_image(grid)
    s = ssim_map(grid.to_image(a, n_lon, n_lat), grid.to_image(b, n_lon, n_lat),
                 sigma=sigma * factor, **kw)
    count = np.bincount(pix, minlength=grid.n_pix)
    per_pixel = np.stack([np.bincount(pix, band.ravel(), grid.n_pix) for band in s]) / count
    return float(per_pixel[:, sel].mean())


def map_metrics(x_hat, x_true, grid, mask=None):
    """``{'psnr_db', 'pearson_r', 'ssim'}`` of ``x_hat`` against ``x_true`` over ``mask``."""
    return {
        "psnr_db": psnr_db(x_hat, x_true, mask),
        "pearson_r": pearson_r(x_hat, x_true, mask),
        "ssim": ssim(x_hat, x_true, grid, mask),
    }


def std_calibration(x_hat, x_std, x_true, mask=None):
    """How well the posterior std ``x_std`` describes the actual error of ``x_hat``.

    ``z = (x_hat - x_true) / x_std`` over the pixels of ``mask`` (all bands) with a
    positive finite std.  For a calibrated Gaussian posterior (the truth a draw of the
    prior, the noise as modelled) ``|z| <= 1`` for 68.3% of pixels, ``|z| <= 2`` for
    95.4%, and the root mean square of ``z`` is 1.  Smaller fractions (rms above 1) mean
    the std claims too little: a prior's bias, e.g. structure it smooths away, is not in
    it.  Pixel errors are correlated, so these describe; they are not a test.  Returns
    ``{"within_1_std", "within_2_std", "rms_z", "n"}``: ``n`` values (pixels x bands)
    with a usable std; None for none.
    """
    a, t = _select(x_hat, x_true, mask)
    # one std map may serve every band
    std = _select(np.broadcast_to(np.atleast_2d(x_std), np.atleast_2d(x_hat).shape), x_true,
                  mask)[0]
    ok = np.isfinite(std) & (std > 0)
    if not ok.any():
        return {"within_1_std": None, "within_2_std": None, "rms_z": None, "n": 0}
    z = np.abs(a[ok] - t[ok]) / std[ok]
    return {"within_1_std": float(np.mean(z <= 1)), "within_2_std": float(np.mean(z <= 2)),
            "rms_z": float(np.sqrt(np.mean(z**2))), "n": int(ok.sum())}


def pool_std_calibrations(calibrations):
    """:func:`std_calibration` of the values of several maps together (e.g. repeats of
    one experiment), from each map's: fractions weighted by ``n``, ``rms_z`` pooled."""
    used = [c for c in calibrations if c["n"]]
    n = sum(c["n"] for c in used)
    if not n:
        return {"within_1_std": None, "within_2_std": None, "rms_z": None, "n": 0}
    out = {k: float(sum(c[k] * c["n"] for c in used) / n)
           for k in ("within_1_std", "within_2_std")}
    out["rms_z"] = float(np.sqrt(sum(c["rms_z"] ** 2 * c["n"] for c in used) / n))
    return {**out, "n": int(n)}


def hemisphere_metrics(x_hat, x_true, grid, mask=None):
    """:func:`map_metrics` on the western (-180..0 E) and eastern (0..180 E) hemispheres."""
    base = np.ones(grid.n_pix, bool) if mask is None else np.asarray(mask, bool)
    return {
        name: map_metrics(x_hat, x_true, grid, base & longitude_mask(grid, lo, hi))
        for name, (lo, hi) in {"west": (-180.0, 0.0), "east": (0.0, 180.0)}.items()
    }


def summarize_realizations(results, spread_keys=("psnr_db", "pearson_r", "ssim")):
    """Mean of metric dicts over independent realizations of an experiment, and a spread.

    One simulated experiment is one draw of a random variable (its noise, its random
    subset of times); its expected quality is estimated by the mean over independent
    repeats, with the standard error of that mean.  ``results``: one dict per
    realization, all with the nesting of the first.  Numbers (and lists of numbers of one
    length) are averaged, nested dicts recursively; other values are taken from the
    first.  Returns ``(mean, spread)``: ``spread`` maps each key of ``spread_keys``
    present at the top level to ``{"std", "sem", "min", "max", "n"}``: the sample
    standard deviation (``ddof=1``; 0 for one realization), the standard error of the
    mean ``std / sqrt(n)``, and the extremes.
    """
    results = list(results)
    if not results:
        raise ValueError("no realizations to summarize")

    def numeric(v):
        return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)

    def mean_of(values):
        first = values[0]
        if isinstance(first, dict):
            return {k: mean_of([v[k] for v in values]) if all(isinstance(v, dict) and k in v
                                                               for v in values) else first[k]
                    for k in first}
        if numeric(first) and all(numeric(v) for v in values):
            if all(isinstance(v, (int, np.integer)) for v in values) and len(set(values)) == 1:
                return int(first)  # counts shared by all realizations stay integers
            return float(np.mean(np.asarray(values, float)))
        if (isinstance(first, (list, tuple)) and first and all(numeric(x) for x in first)
                and all(isinstance(v, (list, tuple)) and len(v) == len(first) for v in values)):
            return np.mean(np.asarray(values, float), axis=0).tolist()
        return first

    spread = {}
    for key in spread_keys:
        if key in results[0] and all(numeric(r.get(key)) for r in results):
            v = np.array([r[key] for r in results], float)
            std = float(np.std(v, ddof=1)) if len(v) > 1 else 0.0
            spread[key] = {"std": std, "sem": float(std / np.sqrt(len(v))), "min": float(v.min()),
                           "max": float(v.max()), "n": len(v)}
    return mean_of(results), spread


def realization_entry(results, spread_keys, keep=("strength",)):
    """One run's entry over its independent realizations ``results``: the means and
    ``spread`` of :func:`summarize_realizations`, ``realizations`` (their number) and
    ``per_realization``, each repeat's index with its ``spread_keys`` and ``keep``."""
    mean, spread = summarize_realizations(results, spread_keys)
    return {**mean, "realizations": len(results), "spread": spread,
            "per_realization": [{"realization": j, **{q: r[q] for q in spread_keys + keep
                                                      if q in r}}
                                for j, r in enumerate(results)]}
