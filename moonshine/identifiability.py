"""What the data can resolve: the resolution matrix of the Gaussian posterior.

For ``y = A x + n``, ``n ~ N(0, C)``, and the Gaussian prior ``x ~ N(0, (lam Q')^-1)``,
the posterior mean is ``x_hat = Sigma A^T C^-1 y`` with
``Sigma = (A^T C^-1 A + lam Q')^-1``.  Without noise, ``x_hat = R x`` with the
resolution (model resolution, "averaging kernel") matrix (Backus & Gilbert 1968;
Menke 2012, "Geophysical Data Analysis", Sec. 4.5; Rodgers 2000, Sec. 3.1.1)::

    R = Sigma A^T C^-1 A = (AtA + alpha Q')^-1 AtA = I - alpha M^-1 Q',
    M = AtA + alpha Q',   AtA = A^T C0^-1 A,   alpha = lam sigma^2

(:mod:`moonshine.inference.gaussian` for ``C = sigma^2 C0`` and the dimensionless
``strength``).  Its diagonal is 1 where a pixel is fully resolved and 0 where the data
say nothing about it (the prior decides).  Its column ``j`` is the point-spread of
pixel ``j``: the map the reconstruction makes of a unit albedo spot at ``j``.  Its
trace is the number of degrees of freedom the data fix.  For the sparse prior the
matrix describes the Gaussian posterior the sparse solution starts from.

``R`` does not depend on the noise scale or on the data values, only on ``A``, the
noise shape ``C0`` and the strength: it is a property of the experiment.
"""

import numpy as np
import scipy.linalg as sl

from .grids import great_circle_rad

#: Largest grid for the dense resolution matrix (an ``n^3`` solve and ``8 n^2`` bytes:
#: 2250 pixels take about 1 s, 10,000 about a minute and 800 MB).
MAX_PIXELS = 10_000

#: Default pixels for point-spreads, (lat_deg, lon_deg): the equator at three
#: longitudes and mid-latitudes north and south.
DEFAULT_POINTS_DEG = ((0.0, -120.0), (0.0, 0.0), (0.0, 120.0), (45.0, -60.0),
                      (-45.0, 60.0), (60.0, 150.0))


def nearest_pixels(grid, points_deg):
    """Indices of the pixels whose centres are nearest to ``(lat_deg, lon_deg)`` points."""
    from .grids import unit_vectors

    p = np.radians(np.asarray(points_deg, float).reshape(-1, 2))
    return np.argmax(unit_vectors(p[:, 0], p[:, 1]) @ grid.normals.T, axis=1)


def resolution(ne, Q, strength, grid=None, pixels=None, ridge=None):
    """Resolution matrix summary of the Gaussian posterior.

    ``ne``: :class:`moonshine.inference.NormalEquations` (only ``AtA`` is used, and
    ``Aty`` when ``strength='auto'``); ``Q``: prior precision shape
    (:func:`moonshine.inference.gaussian_precision`); ``strength``: dimensionless, as in
    :func:`moonshine.inference.gaussian_posterior`, or ``'auto'`` (evidence).
    ``pixels``: pixel indices for the point-spreads (default: the pixels nearest to
    :data:`DEFAULT_POINTS_DEG` when ``grid`` is given, else none).

    Returns a dict: ``diag`` (n_pix,), ``psf`` (k, n_pix) (columns of R), ``pixels``
    (k,), ``dof`` (trace of R), ``strength``, ``alpha``; with ``grid`` also
    ``spread_deg`` (k,): the RMS angular distance from each pixel of its point-spread,
    weighted by the squared point-spread and pixel area (0 for a perfect spike), and
    ``peak_offset_deg`` (k,): how far the point-spread's maximum lies from the pixel.
    """
    from .inference.gaussian import (
        DEFAULT_RIDGE,
        choose_strength,
        prior_precision,
        strength_scale,
    )

    ridge = DEFAULT_RIDGE if ridge is None else ridge
    if ne.n_pix > MAX_PIXELS:
        raise ValueError(f"resolution: {ne.n_pix} pixels exceed the dense limit of "
                         f"{MAX_PIXELS} (identifiability.MAX_PIXELS)")
    if isinstance(strength, str):
        if strength != "auto":
            raise ValueError(f"strength must be 'auto' or a number, got {strength!r}")
        strength = choose_strength(ne, Q, ridge)[0]
    strength = float(strength)
    alpha = strength * strength_scale(ne, Q)
    Qp, _ = prior_precision(Q, ridge)
    return {**resolution_of(ne.AtA, alpha * Qp, grid, pixels), "strength": strength,
            "alpha": float(alpha)}


def resolution_of(AtA, P, grid=None, pixels=None):
    """``R = (AtA + P)^-1 AtA`` for a prior precision ``P``, summarized as
    :func:`resolution` does (without its strength)."""
    cho = sl.cho_factor(AtA + P, lower=True, check_finite=False)
    R = sl.cho_solve(cho, AtA, check_finite=False)
    if pixels is None:
        pixels = nearest_pixels(grid, DEFAULT_POINTS_DEG) if grid is not None else []
    pixels = np.asarray(pixels, np.int64)
    out = {"diag": np.diag(R).copy(), "psf": R[:, pixels].T.copy(), "pixels": pixels,
           "dof": float(np.trace(R))}
    if grid is not None:
        out.update(_spreads(grid, out["psf"], pixels))
    return out


def _spreads(grid, psf, pixels):
    dist = np.degrees(great_circle_rad(grid.normals[pixels], grid.normals))  # (k, n_pix)
    w = psf**2 * grid.solid_angle[None, :]
    spread = np.sqrt(np.sum(w * dist**2, axis=1) / np.maximum(np.sum(w, axis=1), 1e-300))
    peak = dist[np.arange(len(pixels)), np.argmax(psf, axis=1)]
    return {"spread_deg": spread, "peak_offset_deg": peak}


def resolution_from_transfer(A, grid, strength, weights=None, pixels=None, chunk_rows=4096):
    """:func:`resolution` for a transfer matrix ``A`` (array or HDF5 dataset) on ``grid``.

    ``weights`` (n_rows,): optional per-row ``1 / sigma`` (rows of unequal noise); white
    noise of one level needs none.  ``strength`` must be a number here (the one the
    reconstruction used, e.g. its ``gaussian_strength``): there are no data.
    """
    from .inference.gaussian import accumulate
    from .inference.priors import gaussian_precision

    if grid.n_pix > MAX_PIXELS:
        raise ValueError(f"resolution: {grid.n_pix} pixels exceed the dense limit of "
                         f"{MAX_PIXELS} (identifiability.MAX_PIXELS)")
    n = A.shape[0]

    def chunks():
        for lo in range(0, n, chunk_rows):
            s = slice(lo, min(lo + chunk_rows, n))
            a = np.asarray(A[s], float)
            yield s, a if weights is None else a * np.asarray(weights)[s, None]

    ne = accumulate(chunks(), np.zeros((1, n)))
    D, w = grid.differences()
    return resolution(ne, gaussian_precision(D, w), float(strength), grid=grid, pixels=pixels)


def seen(res):
    """Whether each point-spread pixel is seen (k,): a pixel no observation sees has a
    zero column of ``AtA``, hence an exactly zero column of R, whose spread and peak
    offset mean nothing."""
    return np.any(np.asarray(res["psf"]) != 0, axis=1)


def summary(res, grid=None):
    """JSON-able summary for ``metrics.json``: mean diagonal, dof, resolved pixel count
    (diagonal > 0.5) and, per point-spread pixel, its position, diagonal, spread and
    whether it is ``seen`` (spread and peak offset None where it is not)."""
    d = res["diag"]
    out = {"mean_diag": float(np.mean(d)), "dof": res["dof"],
           "n_resolved_half": int(np.sum(d > 0.5))}
    if "strength" in res:
        out["strength"] = res["strength"]
    if grid is not None and len(res["pixels"]):
        lat, lon = np.degrees(grid.lat_rad), np.degrees(grid.lon_rad)

        def deg(name, i, ok):
            return float(res[name][i]) if ok else None

        out["points"] = [{"lat_deg": float(lat[p]), "lon_deg": float(lon[p]),
                          "diag": float(d[p]), "spread_deg": deg("spread_deg", i, ok),
                          "peak_offset_deg": deg("peak_offset_deg", i, ok), "seen": bool(ok)}
                         for i, (p, ok) in enumerate(zip(res["pixels"], seen(res),
                                                         strict=True))]
    return out


def resolution_figure(path, grid, res, title=""):
    """Two maps: the diagonal of R (1 = fully resolved) and the point-spreads of the
    chosen pixels (each scaled to its own peak, the largest drawn where they overlap),
    with the pixels marked and each point-spread's half-maximum contour."""
    import matplotlib.pyplot as plt

    from . import plots

    lat, lon = np.degrees(grid.lat_rad), np.degrees(grid.lon_rad)
    fig, axes = plt.subplots(1, 2, figsize=(15, 3.8), constrained_layout=True)
    top = float(np.max(res["diag"]))
    plots.map_panel(axes[0], grid, res["diag"], f"{title}resolution: diagonal of R "
                    f"(1 = resolved; max {top:.2f}); trace {res['dof']:.1f} of {grid.n_pix}",
                    cmap="viridis", vmin=0, vmax=max(top, 1e-3), label="R_jj")
    psf = res["psf"]
    peak = np.max(np.abs(psf), axis=1, keepdims=True)
    norm = psf / np.where(peak > 0, peak, 1.0)
    shown = norm[np.argmax(norm, axis=0), np.arange(grid.n_pix)] if len(psf) else \
        np.zeros(grid.n_pix)
    ok = seen(res)
    unseen = f"; {np.sum(~ok)} never seen" if not ok.all() else ""
    plots.map_panel(axes[1], grid, shown, "point-spreads of the marked pixels (columns of "
                    f"R, each / its peak; blue: negative lobes){unseen}", cmap="RdBu_r",
                    vmin=-1, vmax=1, label="relative")
    colours = plt.get_cmap("tab10")
    for i, p in enumerate(res["pixels"]):
        axes[1].plot(lon[p], lat[p], "x", color=colours(i % 10), ms=8, mew=2)
        axes[0].plot(lon[p], lat[p], "x", color=colours(i % 10), ms=6, mew=1.5)
        if not ok[i]:  # a zero point-spread: say so rather than leave the map blank
            east = lon[p] > 90  # the label on the side away from the map's edge
            axes[1].annotate("never seen", (lon[p], lat[p]), xytext=(-6 if east else 6, 6),
                             textcoords="offset points", ha="right" if east else "left",
                             color=colours(i % 10), fontsize=8, fontweight="bold")
        elif grid.kind == "latlon":
            # Three copies side by side, so that a contour across +-180 deg closes.
            img = np.tile(grid.to_image(norm[i]), 3)
            xs = np.linspace(-540, 540, 3 * grid.n_lon, endpoint=False) + 180.0 / grid.n_lon
            ys = np.linspace(90, -90, grid.n_lat, endpoint=False) - 90.0 / grid.n_lat
            axes[1].contour(xs, ys, img, levels=[0.5], colors=[colours(i % 10)],
                            linewidths=1)
    axes[1].set_xlim(-180, 180)
    return plots.save(fig, path)
