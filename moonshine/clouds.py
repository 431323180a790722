"""Daily cloud fields on the sphere: the time-varying part of the Earth (paper Sec. 4.1).

The paper draws daily cloud cover from the ISCCP archive, which cannot be downloaded
here; this module simulates fields with the statistics the paper relies on
(VALIDATION.md, "Clouds"): a global mean cover of 0.64 (the paper; ISCCP gives 0.63 for
the C series and 0.66-0.68 for D), more cloud in the ITCZ and the storm tracks than over
the subtropical deserts, continent-sized systems that live about 3 days, and a cloud
albedo of 0.4-0.6 (default 0.6).

Model
-----
1. A latent Gaussian field ``z(x, t)`` on the unit sphere, zero mean, unit variance, with
   the squared-exponential correlation ``exp(-d^2 / (2 L^2))`` in chord distance
   ``d = 2 R sin(gamma / 2)`` (``L = length_km``, default 1000 km; a valid covariance on
   the sphere because it is the restriction of one in 3-D).  Its angular power spectrum
   is exact: ``exp(kappa cos gamma) = sum_l (2l + 1) i_l(kappa) P_l(cos gamma)``
   (modified spherical Bessel functions, DLMF 10.60.7), so with ``kappa = (R / L)^2``
   the harmonic coefficients have variance ``C_l = 4 pi exp(-kappa) i_l(kappa)``,
   truncated where the neglected variance is below 1e-9 and renormalized to unit
   variance.  The field is synthesized by real spherical harmonics at the pixel centres
   (a Legendre sum per ring of equal latitude, then a Fourier sum per pixel), so the
   same seed gives the same clouds on any grid.
2. AR(1) in time, one step per day: ``a_t = rho a_{t-1} + sqrt(1 - rho^2) e_t`` for the
   coefficients, hence for the field, with ``rho = exp(-1 / lifetime_days)``; the
   first day is drawn from the stationary law.
3. Fractional cover ``c = Phi((z + mu(lat)) / s)``: the fraction of the pixel above the
   cloud threshold when an unresolved, independent small-scale Gaussian component of
   standard deviation ``s`` (``softness``, default 1.5, relative to the resolved field)
   is added: the limit of thresholding an infinitely supersampled field.  Then
   ``E[c] = Phi(mu / sqrt(1 + s^2))`` in closed form, and ``mu(lat)`` is set so that
   ``E[c]`` is the zonal climatology :func:`zonal_cover`.

Calibration of ``s``: the amount of cloud variation is what limits the reconstruction,
so it is tied to a measurement of the very signal moonshine simulates.  Goode et al.
(2001, GRL 28, 1671) find "large (~5%) daily variations" of the Earth's reflectance in
BBSO earthshine, from weather.  On the earth-clouds year (Boston, 75 x 30) the night
means of the cloud term, :func:`nightly_variation`, vary by 8.0% at ``s = 0.5``,
6.2% at 1.0, 4.9% at 1.5 and 4.3% at 1.75; the default ``s = 1.5`` (per-pixel daily
cover std 0.20) matches the measured 5%.  The test suite checks it on a month.

Everything is seeded through ``numpy.random.default_rng(seed)`` and reproducible bit for
bit on one machine; the first ``n`` days do not depend on how many days are drawn.
"""

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.optimize import brentq
from scipy.special import ive, ndtr, ndtri, sph_legendre_p_all

from .constants import EARTH_RADIUS_KM
from .grids import great_circle_rad

MEAN_COVER = 0.64  # the paper (from ISCCP); ISCCP C 0.63, D 0.66-0.68
CLOUD_ALBEDO = 0.6  # typical clouds 0.4-0.6, optically thick 0.7-0.8
LIFETIME_DAYS = 3.0  # continent-sized cloud systems (the paper, Sec. 4.1)
LENGTH_KM = 1000.0
SOFTNESS = 1.5  # calibrated to BBSO's ~5% nightly earthshine variation (docstring)

#: Shape of the zonal mean cloud amount, (latitude deg, cover): ASSUMED round numbers in
#: the pattern of the ISCCP zonal means (Rossow & Schiffer 1999, BAMS 80, 2261): the
#: Southern Ocean storm track near 60 S is the cloudiest belt, the ITCZ peaks near 5 N,
#: the subtropical highs and deserts near 20-30 degrees are the clearest, the northern
#: storm tracks near 50-60 N are cloudy again.  Only the shape is used: the global mean
#: is set by ``mean_cover``.
ZONAL_ANCHORS = np.array([
    (-90.0, 0.55), (-75.0, 0.65), (-60.0, 0.82), (-50.0, 0.78), (-40.0, 0.70),
    (-30.0, 0.58), (-20.0, 0.55), (-10.0, 0.60), (5.0, 0.70), (15.0, 0.58),
    (25.0, 0.48), (35.0, 0.58), (45.0, 0.68), (55.0, 0.74), (70.0, 0.70), (90.0, 0.62),
])
_ZONAL_SHAPE = PchipInterpolator(ZONAL_ANCHORS[:, 0], ZONAL_ANCHORS[:, 1])


def zonal_cover(lat_rad, mean_cover=MEAN_COVER, weights=None):
    """Climatological mean cloud cover at latitudes ``lat_rad``, global mean ``mean_cover``.

    The anchor profile ``ZONAL_ANCHORS`` is shifted in probit space,
    ``Phi(Phi^-1(f) + delta)``, with ``delta`` chosen so that the mean weighted by
    ``weights`` (default ``cos(lat)``, i.e. area for an even sampling of latitude; pass
    the grid's solid angles) is exactly ``mean_cover``.
    """
    lat_rad = np.asarray(lat_rad, dtype=np.float64)
    if not 0.0 < mean_cover < 1.0:
        raise ValueError(f"mean_cover must be in (0, 1), got {mean_cover}")
    w = np.cos(lat_rad) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    q = ndtri(_ZONAL_SHAPE(np.degrees(lat_rad)))
    delta = brentq(lambda d: np.sum(w * ndtr(q + d)) - mean_cover, -10.0, 10.0, xtol=1e-14)
    return ndtr(q + delta)


def expected_cover(grid, mean_cover=MEAN_COVER):
    """Expected (climatological) cover per pixel ``(n_pix,)``, area mean ``mean_cover``."""
    return zonal_cover(grid.lat_rad, mean_cover, weights=grid.solid_angle)


def latent_spectrum(length_km=LENGTH_KM, radius_km=EARTH_RADIUS_KM, tol=1e-9):
    """Harmonic variances ``C_l`` (l = 0..lmax) of the unit-variance latent field.

    ``C_l = 4 pi exp(-kappa) i_l(kappa)``, ``kappa = (R / L)^2``; ``exp(-kappa) i_l`` is
    ``sqrt(pi / (2 kappa)) * ive(l + 1/2, kappa)`` (no overflow).  Truncated at the
    first ``lmax`` leaving variance below ``tol`` and renormalized so that
    ``sum (2l + 1) C_l / (4 pi) = 1``.
    """
    kappa = (radius_km / length_km) ** 2
    lmax_cap = 2000
    ell = np.arange(lmax_cap + 1)
    var = (2 * ell + 1) * np.sqrt(np.pi / (2 * kappa)) * ive(ell + 0.5, kappa)
    left = 1.0 - np.cumsum(var)
    hit = np.nonzero(left < tol)[0]
    if len(hit) == 0:
        raise ValueError(f"length_km={length_km} is too short for a spectral synthesis "
                         f"below degree {lmax_cap}")
    lmax = int(hit[0])
    var = var[: lmax + 1] / var[: lmax + 1].sum()
    return 4.0 * np.pi * var / (2 * ell[: lmax + 1] + 1)


def latent_covariance(cos_gamma, length_km=LENGTH_KM, radius_km=EARTH_RADIUS_KM):
    """Correlation of the latent field at angular separation ``arccos(cos_gamma)``:
    ``exp(-d^2 / (2 L^2))`` with the chord ``d^2 = 2 R^2 (1 - cos_gamma)`` (km^2), ``L =
    length_km`` and ``R = radius_km`` (the module docstring, item 1)."""
    chord_km2 = 2.0 * radius_km**2 * (1.0 - np.asarray(cos_gamma))
    return np.exp(-chord_km2 / (2.0 * length_km**2))


class _Synthesis:
    """Real spherical-harmonic synthesis at the pixel centres of a grid.

    Coefficient layout per day: ``cos[l, m]`` for ``0 <= m <= l`` and ``sin[l, m]`` for
    ``1 <= m <= l`` (zero elsewhere), real orthonormal harmonics
    ``sqrt(2) N_lm P_lm(cos theta) cos(m phi)`` and ``... sin(m phi)`` (``m = 0``: no
    ``sqrt 2``).
    """

    def __init__(self, lat_rad, lon_rad, lmax):
        self.lmax = lmax
        lat_u, self.ring = np.unique(np.asarray(lat_rad), return_inverse=True)
        # (l, m, ring): orthonormal associated Legendre (scipy's sph_legendre_p_all).
        p = sph_legendre_p_all(lmax, lmax, np.pi / 2 - lat_u)[0][:, : lmax + 1]
        scale = np.full(lmax + 1, np.sqrt(2.0))
        scale[0] = 1.0
        self.legendre = p * scale[None, :, None]
        m = np.arange(lmax + 1)
        self.lon = np.asarray(lon_rad)
        self.rings = [np.nonzero(self.ring == r)[0] for r in range(len(lat_u))]
        self.cos_m = [np.cos(np.outer(self.lon[idx], m)) for idx in self.rings]
        self.sin_m = [np.sin(np.outer(self.lon[idx], m)) for idx in self.rings]
        lm = np.arange(lmax + 1)
        self.mask_cos = lm[None, :] <= lm[:, None]
        self.mask_sin = self.mask_cos & (lm[None, :] >= 1)

    def __call__(self, a_cos, a_sin):
        """Field ``(n_days, n_pix)`` from coefficients ``(n_days, L+1, L+1)`` each."""
        g_cos = np.einsum("lmr,dlm->rdm", self.legendre, a_cos, optimize=True)
        g_sin = np.einsum("lmr,dlm->rdm", self.legendre, a_sin, optimize=True)
        out = np.empty((a_cos.shape[0], len(self.lon)))
        for r, idx in enumerate(self.rings):
            out[:, idx] = g_cos[r] @ self.cos_m[r].T + g_sin[r] @ self.sin_m[r].T
        return out


def latent_field(grid, n_days, lifetime_days=LIFETIME_DAYS, length_km=LENGTH_KM, seed=7,
                 radius_km=EARTH_RADIUS_KM, chunk_days=64):
    """Unit-variance latent field ``(n_days, n_pix)``, AR(1) day to day.

    Spatial correlation ``exp(-d^2 / (2 L^2))`` (chord distance ``d``, ``L = length_km``),
    lag-1-day correlation ``exp(-1 / lifetime_days)``.  ``seed`` is anything
    ``numpy.random.default_rng`` accepts.
    """
    n_days = int(n_days)
    if n_days < 1:
        raise ValueError(f"n_days must be >= 1, got {n_days}")
    if lifetime_days <= 0:
        raise ValueError(f"lifetime_days must be > 0, got {lifetime_days}")
    c_l = latent_spectrum(length_km, radius_km)
    lmax = len(c_l) - 1
    synth = _Synthesis(grid.lat_rad, grid.lon_rad, lmax)
    sd = np.sqrt(c_l)[:, None]
    sd_cos, sd_sin = sd * synth.mask_cos, sd * synth.mask_sin
    rho = np.exp(-1.0 / lifetime_days)
    innov = np.sqrt(1.0 - rho**2)
    rng = np.random.default_rng(seed)
    shape = (2, lmax + 1, lmax + 1)
    out = np.empty((n_days, grid.n_pix))
    state = None
    for start in range(0, n_days, chunk_days):
        stop = min(start + chunk_days, n_days)
        # Draws in day order, so a prefix of days is the same however many are drawn.
        eps = rng.standard_normal((stop - start,) + shape)
        coef = np.empty_like(eps)
        for k in range(stop - start):
            state = eps[k] if state is None else rho * state + innov * eps[k]
            coef[k] = state
        out[start:stop] = synth(coef[:, 0] * sd_cos, coef[:, 1] * sd_sin)
    return out


def cover_from_latent(z, mean_cover_pixel, softness=SOFTNESS):
    """Fractional cover ``Phi((z + mu) / s)`` with ``mu`` giving ``E[c] = mean_cover_pixel``.

    ``mu = sqrt(1 + s^2) Phi^-1(mean)`` because ``E[Phi((z + mu) / s)] =
    Phi(mu / sqrt(1 + s^2))`` for ``z ~ N(0, 1)``.
    """
    if softness <= 0:
        raise ValueError(f"softness must be > 0, got {softness}")
    mu = np.sqrt(1.0 + softness**2) * ndtri(np.asarray(mean_cover_pixel))
    return ndtr((np.asarray(z) + mu) / softness)


def cloud_cover(grid, n_days, mean_cover=MEAN_COVER, lifetime_days=LIFETIME_DAYS,
                length_km=LENGTH_KM, seed=7, softness=SOFTNESS, radius_km=EARTH_RADIUS_KM):
    """Daily fractional cloud cover ``(n_days, n_pix)`` in [0, 1] (module docstring)."""
    z = latent_field(grid, n_days, lifetime_days, length_km, seed, radius_km)
    return cover_from_latent(z, expected_cover(grid, mean_cover), softness)


def cloudy_map(x_surface, cover, albedo=CLOUD_ALBEDO):
    """Albedo seen through clouds: ``(1 - c) x_surface + c * albedo``.

    ``x_surface`` ``(n_bands, n_pix)``; ``cover`` ``(n_pix,)`` gives ``(n_bands, n_pix)``,
    ``(n_days, n_pix)`` gives ``(n_days, n_bands, n_pix)``.  Clouds are gray: one albedo
    in every band.
    """
    x = np.asarray(x_surface, dtype=np.float64)
    c = np.asarray(cover, dtype=np.float64)
    if c.ndim == 2:
        c = c[:, None, :]
    return (1.0 - c) * x + c * albedo


def mean_cloud_map(x_surface, grid, mean_cover=MEAN_COVER, albedo=CLOUD_ALBEDO):
    """The map under mean cloud cover, ``(n_bands, n_pix)``.

    The expectation of :func:`cloudy_map` over realizations: it is linear in the cover,
    so it is the map under the climatological cover :func:`expected_cover`.
    """
    return cloudy_map(x_surface, expected_cover(grid, mean_cover), albedo)


def surface_from_mean_map(x_mean, grid, mean_cover=MEAN_COVER, albedo=CLOUD_ALBEDO):
    """The surface albedo whose map under mean cloud cover is ``x_mean``, clipped to [0, 1].

    The inverse of :func:`mean_cloud_map`: ``(x_mean - c a) / (1 - c)`` with ``c`` the
    climatological cover :func:`expected_cover`.
    """
    c = expected_cover(grid, mean_cover)
    return np.clip((np.asarray(x_mean, dtype=np.float64) - c * albedo) / (1.0 - c), 0.0, 1.0)


@dataclass(frozen=True)
class DeviationCovariance:
    """Covariance ``Sigma_t`` of per-night map deviations ``t_i = x_i - x_mean``.

    Stationary fit per band: ``Sigma_t[j, k] ~ sigma^2 exp(-gamma_jk / length)``
    (great-circle distance ``gamma``).  ``sigma`` ``(n_bands,)`` is the area-weighted RMS
    deviation (albedo units); ``length_km``/``length_deg`` ``(n_bands,)`` the fitted
    e-folding length; ``pixel_sigma`` ``(n_bands, n_pix)`` the per-pixel RMS deviation;
    ``factor`` ``(n_bands, n_pix, n_days)`` the empirical low-rank factor,
    ``Sigma_t ~ factor @ factor.T`` per band.  For
    :func:`moonshine.inference.marginal.marginal_normal_equations` (one ``Sigma_t`` for
    all bands) pass ``sigma_t=dense(grid)`` or ``factor=factor[band]``.
    """

    sigma: np.ndarray
    length_km: np.ndarray
    length_deg: np.ndarray
    pixel_sigma: np.ndarray
    factor: np.ndarray
    radius_km: float

    def dense(self, grid, band=0):
        """The fitted exponential ``Sigma_t`` ``(n_pix, n_pix)`` of one band."""
        from moonshine.inference.marginal import exponential_covariance

        return exponential_covariance(grid, self.sigma[band], self.length_deg[band])


def _fit_exponential_length(gamma, corr, weights, max_gamma):
    """Least-squares e-folding length (rad) of ``corr ~ exp(-gamma / length)``."""
    from scipy.optimize import minimize_scalar

    keep = (gamma > 0) & (gamma <= max_gamma)
    g, c, w = gamma[keep], corr[keep], weights[keep]
    cost = lambda log_len: np.sum(w * (c - np.exp(-g / np.exp(log_len))) ** 2)
    res = minimize_scalar(cost, bounds=(np.log(1e-3), np.log(np.pi)), method="bounded",
                          options={"xatol": 1e-6})
    return float(np.exp(res.x))


def deviation_covariance(grid, x_surface, n_days=365, mean_cover=MEAN_COVER,
                         lifetime_days=LIFETIME_DAYS, length_km=LENGTH_KM,
                         albedo=CLOUD_ALBEDO, seed=7, softness=SOFTNESS,
                         radius_km=EARTH_RADIUS_KM, max_pixels=1500, n_bins=40):
    """Estimate ``Sigma_t`` from an independent cloud realization (seed ``(seed, 1)``).

    Deviations ``t_i = cloudy_map(x_surface, c_i) - mean_cloud_map(x_surface)`` over
    ``n_days`` days; they scale with the contrast ``albedo - x_surface``, so an inversion
    passes a surface estimated from its data (``stages.pilot_surface``), not the truth.
    The exponential length is fitted (weighted least squares) to the empirical
    correlations between pixel pairs (at most ``max_pixels`` pixels, a seeded random
    subset), binned in great-circle distance up to 3x the latent length.
    """
    x_surface = np.atleast_2d(np.asarray(x_surface, dtype=np.float64))
    cover = cloud_cover(grid, n_days, mean_cover, lifetime_days, length_km, (seed, 1),
                        softness, radius_km)
    dc = cover - expected_cover(grid, mean_cover)  # (days, pix)
    area = grid.solid_angle / grid.solid_angle.sum()
    rng = np.random.default_rng((seed, 2))
    pick = np.arange(grid.n_pix)
    if grid.n_pix > max_pixels:
        pick = np.sort(rng.choice(grid.n_pix, max_pixels, replace=False))
    gamma = great_circle_rad(grid.normals[pick], grid.normals[pick])
    iu = np.triu_indices(len(pick), k=1)
    max_gamma = min(np.pi, 3.0 * length_km / radius_km)
    edges = np.linspace(0.0, max_gamma, n_bins + 1)
    which = np.digitize(gamma[iu], edges) - 1
    inside = (which >= 0) & (which < n_bins)
    sigma, length, pix_sigma, factors = [], [], [], []
    for xb in x_surface:
        t = dc * (albedo - xb)[None, :]  # deviation of (1 - c) x + c a from its mean
        var = np.mean(t**2, axis=0)
        pix_sigma.append(np.sqrt(var))
        sigma.append(np.sqrt(np.sum(area * var)))
        factors.append(t.T / np.sqrt(n_days))
        ts = t[:, pick]
        sd = np.sqrt(np.mean(ts**2, axis=0))
        corr = (ts.T @ ts) / n_days / np.outer(sd, sd).clip(1e-300)
        cvals = corr[iu][inside]
        bins = which[inside]
        counts = np.bincount(bins, minlength=n_bins).astype(float)
        mean_corr = np.bincount(bins, cvals, minlength=n_bins) / counts.clip(1)
        centres = 0.5 * (edges[:-1] + edges[1:])
        length.append(_fit_exponential_length(centres, mean_corr, counts, max_gamma))
    length = np.array(length)
    return DeviationCovariance(
        sigma=np.array(sigma), length_km=length * radius_km, length_deg=np.degrees(length),
        pixel_sigma=np.array(pix_sigma), factor=np.array(factors), radius_km=radius_km)


def nightly_variation(y_cloudy, y_mean, bins):
    """Standard deviation over bins of the bin-mean relative cloud term (dimensionless).

    ``y_cloudy`` and ``y_mean`` ``(n_obs,)`` the noise-free signal with the night's
    clouds and with mean clouds; ``bins`` ``(n_obs,)`` the night of each row.  This is
    the night-to-night change of the apparent reflectance that clouds cause, the
    quantity Goode et al. (2001) measure as about 5% in BBSO earthshine.
    """
    rel = (np.asarray(y_cloudy) - y_mean) / np.asarray(y_mean)
    _, inv, counts = np.unique(bins, return_inverse=True, return_counts=True)
    return float(np.std(np.bincount(inv, rel) / counts))
