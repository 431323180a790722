"""Earthshine on a single-pixel Moon: the transfer matrix of the paper's Sec. 4.1.

Sunlight reflected by the Earth (a Lambertian map of unknown albedo ``x``, one value
per grid pixel) lights the night side of the Moon; a telescope records the mean
radiance of a few fixed lunar sample points.  The recorded radiance is linear in the
albedo, ``y_t = sum_j A[t, j] x_j``, with (DESIGN.md, "Geometry and physics")::

    A[t, j] = mean_p  (F_sun / pi) cos_sun cos_emit dA_j / r^2  cos_inc  f_moon(cos_inc, cos_obs, g)

over the usable points ``p`` at time ``t`` (on the earthshine side and visible to the
observer), where for Earth pixel ``j`` and lunar point ``p``:

``cos_sun``   pixel normal . direction to the Sun (the Sun is distant: one direction
              for the whole Earth, from the geocentre);
``cos_emit``  pixel normal . direction pixel -> point;
``cos_inc``   point normal . direction point -> pixel; ``cos_inc <= 0`` means the pixel
              is below the point's local horizon: this occlusion is what codes the
              lighting ("earthrise" near the limb);
``r``         pixel-point distance, ``dA_j = solid_angle_j * R_earth^2``;
``g``         phase angle at the point between the directions to the pixel and to the
              observer (under ~2 degrees: the opposition surge of the Hapke BRDF varies
              quickly there, so ``f_moon`` is evaluated per (t, j, p));
``F_sun``     ``1361 W m^-2 * (1 AU / |sun|)^2``, the Earth-Sun distance.

Every term is kept only where it is positive (pixel lit, facing the point, above the
point's horizon), so ``A >= 0``.  ``A`` is a radiance per unit albedo, W m^-2 sr^-1.
Positions are geocentric, GCRS axes, km, all at the same instant: the light-time of the
path Earth -> Moon -> observer (2.6 s, 0.011 deg of Earth rotation, about 1 km at the
equator against 500 km pixels) is ignored.

Lunar points sit on a sphere (no topography, uniform Hapke parameters); their
body-fixed frame is the Moon's (x toward the mean Earth direction, z north, east
longitude positive), mapped to GCRS by ``moon_rot``.

The hot loop (about 19,000 times x 2,250 pixels x 10 points for a year at 3-minute
cadence, 51 million BRDF evaluations) is a numba kernel, parallel over times and
vectorized (SIMD) over pixels.  The per-(time, point) geometry is computed once with
numpy, and the Hapke terms that depend on the observer's direction alone are computed
once per (time, point), outside the pixel loop.
"""

import math

import numba
import numpy as np

from moonshine.brdf import (
    _TINY,
    HAPKE_MOON,
    _eta,
    h_inverse_pair_simd,
    hapke,
    hapke_core,
    rough_cosines,
    rough_hapke,
    simd_atan,
    simd_exp,
)
from moonshine.constants import (
    AU_KM,
    EARTH_RADIUS_KM,
    MOON_RADIUS_KM,
    SOLAR_FLUX_1AU,
    SUN_RADIUS_KM,
)
from moonshine.grids import normalized, unit_vectors

# Ten fixed lunar sample points (selenographic latitude, east longitude; degrees), five
# highland points near each limb.  The paper takes "a set of 10 points with fixed lunar
# coordinates" from the Big Bear Solar Observatory earthshine project (Qiu et al. 2003,
# JGR 108, 4709; Goode et al. 2001), which measures highland patches near the Grimaldi
# (western) and Crisium (eastern) limbs.  The exact published coordinates were not
# available to us: these are ASSUMED positions of that kind, on highlands and off the
# maria (Grimaldi itself is at 5.2 S, 68.6 W; Mare Crisium spans about 10-25 N, 50-70 E).
BBSO10_LAT_DEG = np.array([-20.0, -10.0, 0.0, 10.0, 20.0, -15.0, -5.0, 5.0, 30.0, 35.0])
BBSO10_LON_DEG = np.array([-70.0, -73.0, -75.0, -73.0, -70.0, 62.0, 65.0, 68.0, 62.0, 68.0])

_NAMED_POINTS = {"bbso10": (BBSO10_LAT_DEG, BBSO10_LON_DEG)}


def lunar_points(spec):
    """Lunar sample points ``(lat_deg, lon_deg)``, east longitude, two ``(P,)`` arrays.

    ``spec`` is a name (``"bbso10"``), a list of ``{"lat_deg": .., "lon_deg": ..}``
    mappings, or a list of ``(lat_deg, lon_deg)`` pairs.
    """
    if isinstance(spec, str):
        try:
            lat, lon = _NAMED_POINTS[spec]
        except KeyError:
            known = sorted(_NAMED_POINTS)
            raise ValueError(f"unknown lunar point set {spec!r}; known: {known}") from None
        return lat.copy(), lon.copy()
    pairs = [(p["lat_deg"], p["lon_deg"]) if isinstance(p, dict) else tuple(p) for p in spec]
    if not pairs:
        raise ValueError("no lunar sample points given")
    lat, lon = np.array(pairs, dtype=float).T
    if np.any(np.abs(lat) > 90):
        raise ValueError("lunar point latitude outside [-90, 90] degrees")
    return lat, lon


def solar_flux(distance_km):
    """Solar irradiance, W m^-2, at ``distance_km`` from the Sun (inverse square from 1 AU)."""
    return SOLAR_FLUX_1AU * (AU_KM / np.asarray(distance_km, dtype=float)) ** 2


def sun_above_horizon(position_km, normal, sun_km):
    """Whether some of the Sun's disk is above the horizon of points (``position_km``,
    unit ``normal``; arrays ``(..., 3)`` broadcasting with ``sun_km``); False for NaN.

    The upper limb is up while ``d sin(altitude) = normal . (sun - position) > -R_sun``:
    even a sliver of the disk at grazing incidence outshines earthshine (about 1e-4 of
    sunlight), so such a point is not an earthshine point.
    """
    return np.einsum("...i,...i->...", normal, sun_km - position_km) > -SUN_RADIUS_KM


def lunar_point_geometry(sun_km, moon_km, observer_km, moon_rot, lat_deg, lon_deg,
                         moon_radius_km=MOON_RADIUS_KM):
    """Position, normal and lighting flags of lunar surface points at each time.

    Inputs are geocentric GCRS vectors in km, ``(N, 3)``, and ``moon_rot`` ``(N, 3, 3)``
    (Moon body-fixed -> GCRS); the points are given by selenographic latitude and east
    longitude in degrees, ``(P,)``.  Returns a dict of ``(N, P, ...)`` arrays:
    ``position_km``, ``normal`` (unit), ``to_observer`` (unit vector point -> observer),
    ``cos_obs`` (normal . to_observer), ``sunlit`` (some of the Sun's disk is above the
    local horizon), ``visible`` (the observer is above it) and ``usable`` (visible and not
    sunlit: the point shows pure earthshine).
    """
    u = unit_vectors(np.radians(lat_deg), np.radians(lon_deg))  # (P, 3) body-fixed
    normal = np.einsum("tij,pj->tpi", np.asarray(moon_rot, dtype=float), u)
    position = np.asarray(moon_km, dtype=float)[:, None, :] + moon_radius_km * normal
    to_obs = normalized(np.asarray(observer_km, dtype=float)[:, None, :] - position)
    cos_obs = np.einsum("tpi,tpi->tp", normal, to_obs)
    sunlit = sun_above_horizon(position, normal, np.asarray(sun_km, float)[:, None, :])
    visible = cos_obs > 0
    return {"position_km": position, "normal": normal, "to_observer": to_obs,
            "cos_obs": cos_obs, "sunlit": sunlit, "visible": visible,
            "usable": visible & ~sunlit}


def _hapke_args(hapke_params):
    """``(w, b0, h, xi, tan_theta_bar)`` from overrides of :data:`moonshine.brdf.HAPKE_MOON`."""
    params = dict(hapke_params or {})
    unknown = set(params) - set(HAPKE_MOON)
    if unknown:
        raise ValueError(f"unknown Hapke parameters {sorted(unknown)}")
    p = {**HAPKE_MOON, **params}
    return (float(p["w"]), float(p["b0"]), float(p["h"]), float(p["xi"]),
            math.tan(math.radians(p["theta_bar_deg"])))


def sunlit_radiance(sun_km, moon_km, observer_km, moon_rot, lat_deg, lon_deg, hapke_params=None):
    """Radiance, W m^-2 sr^-1, of sunlit lunar points as the observer sees them, ``(N, P)``.

    ``L = F_sun cos_i f_hapke(cos_i, cos_e, g)`` with ``F_sun`` at the point's distance
    from the Sun; zero where a point is not sunlit or not visible.  The bright-side
    reference against which earthshine is compared (earthshine/moonshine ratio).
    """
    _hapke_args(hapke_params)  # validate the names
    geo = lunar_point_geometry(sun_km, moon_km, observer_km, moon_rot, lat_deg, lon_deg)
    to_sun = np.asarray(sun_km, float)[:, None, :] - geo["position_km"]
    flux = solar_flux(np.linalg.norm(to_sun, axis=-1))
    to_sun = normalized(to_sun)
    cos_i = np.einsum("tpi,tpi->tp", geo["normal"], to_sun)
    cos_g = np.einsum("tpi,tpi->tp", to_sun, geo["to_observer"])
    ok = (cos_i > 0) & geo["visible"]  # the Sun's centre up (a setting limb's light is 0 here)
    f = hapke(np.where(ok, cos_i, 1.0), np.where(ok, geo["cos_obs"], 1.0), cos_g,
              **(hapke_params or {}))
    return np.where(ok, flux * cos_i * f, 0.0)


# --- the compiled kernel -----------------------------------------------------------------
# Hapke's roughness correction (moonshine.brdf.roughness_core) evaluates, for the emission
# direction, terms that depend on cos_e alone (sin e, eta(e) and its two exponentials).
# For earthshine cos_e is the observer's direction: fixed per (time, point), so they are
# computed once per (time, point) and the per-(time, pixel, point) work keeps only what
# depends on the incidence.
#
# Evaluated as written, that remaining work costs ~100 ns per (pixel, point) pair in
# numba: arccos, three exp, two log and a pow through libm, one value at a time, and 25
# divisions.  Here (1) the pixels that may contribute (sunlit, on the Moon's side) are
# gathered per time, (2) one branch-free loop over them per lunar point computes the
# exact direction cosines and masks the pairs that fail the visibility tests, and (3)
# the BRDF runs over them in branch-free loops, with the vectorizable exp/log/atan of
# moonshine.brdf and its divisions merged into a few fractions: LLVM compiles the loops
# to SIMD code, ~15 ns per pair in all.  The formula is brdf.hapke_core's, rearranged
# (the tests compare the two at 1e-13), and the direction cosines are the baseline's
# arithmetic, bit for bit.  NOTE numba's cache does not see changes in moonshine/brdf.py:
# after editing brdf.py, delete moonshine/transport/__pycache__.


@numba.njit(cache=True)
def _hapke_emission_terms(mu, tan_t, chi):
    """``(sin_e, eta(e), E1(e), E2(e))`` of Hapke (1984) for ``mu = cos e``."""
    sin1 = np.sqrt(np.maximum(1.0 - mu * mu, 0.0))
    eta1, e1_1, e2_1 = _eta(mu, sin1, tan_t, chi)
    return sin1, eta1, e1_1, e2_1


#: Times per work block of :func:`_earthshine_kernel`.
_BLOCK = 4

#: Floor of ``1 + cos psi``, ``tan(theta_bar) sin i`` and ``1 + cos g`` in the
#: denominators of :func:`_roughness_fraction` and :func:`_scattering_fraction` (in place of
#: brdf's ``+ _TINY``), so that a product of two cannot underflow.  It acts only on exact
#: zeros (the quantities are 0 or above 1e-16), where the results are the same:
#: ``tan(psi/2) = 1e45`` gives ``psi = pi`` and ``exp(-2e45) = 0`` as ``1e150`` does.
_FLOOR = 1e-90


@numba.njit(cache=True, error_model="numpy", inline="always")
def _incidence_terms(mu0, cos_g, mu, sin1):
    """``(sin i, cos psi)`` for ``mu0 = cos i``, with the arithmetic of
    ``brdf.roughness_core``: the azimuth ``psi = arccos(cos_psi)`` is ill-conditioned near
    0 (a 1e-16 change of ``cos_psi`` moves it by 1e-8), so two codes agree to 1e-10 only
    if they feed it the same bits.  Compile callers without fastmath."""
    sin0 = np.sqrt(max(1.0 - mu0 * mu0, 0.0))
    cos_psi = (cos_g - mu0 * mu) / (sin0 * sin1 + _TINY)
    return sin0, min(max(cos_psi, -1.0), 1.0)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _roughness_fraction(mu0, sin0, cos_psi, mu, sin1, eta1, e1_1, e2_1, tan_t, chi):
    """Hapke's (1984) roughness for ``mu0 = cos i``: ``(m0, m1, s_n, s_d)``, the effective
    cosines ``mu0_e``, ``mu_e`` and the shadowing ``S = mu0 chi m1 s_n / (eta1 s_d)``
    (as ``brdf.roughness_core``), branch-free, with three divisions and a square root.

    * ``psi = 2 atan(tan(psi/2))``: ``tan(psi/2)`` is needed anyway for Hapke's
      ``f(psi) = exp(-2 tan(psi/2))``.
    * The cases i <= e (eqs. 46, 47, 50) and i >= e (eqs. 49, 50', 51) are one formula
      with the roles of the two directions swapped, so the direction with the smaller
      angle (``_s``) and the larger (``_l``) are selected and the formula is evaluated
      once (``brdf.roughness_core`` blends the cases with a 0/1 weight; at ``i = e`` it
      averages them: they agree there to rounding).
    * ``1/(1 + cos psi)`` and ``1/(tan(theta_bar) sin i)`` share one division, and
      ``eta(i) = eta0_n / (2 - E1(i))`` (eq. 48) and ``S`` are kept as fractions.
    """
    a = max(1.0 + cos_psi, _FLOOR)
    b = max(tan_t * sin0, _FLOOR)
    inv = 1.0 / (a * b)
    tan_half = np.sqrt((1.0 - cos_psi) * (b * inv))  # tan(psi/2)
    sin2_half = 0.5 * (1.0 - cos_psi)
    f = simd_exp(-2.0 * tan_half)
    # brdf._eta for the incidence: eta0 = eta0_n / delta0
    cot = mu0 * (a * inv)  # cot(theta_bar) cot(i)
    e1_0 = simd_exp(-2.0 / np.pi * cot)
    e2_0 = simd_exp(-1.0 / np.pi * cot * cot)
    delta0 = 2.0 - e1_0
    eta0_n = chi * (mu0 * delta0 + sin0 * tan_t * e2_0)
    i_le_e = mu0 >= mu
    mu_s = mu0 if i_le_e else mu
    sin_s = sin0 if i_le_e else sin1
    e1_s = e1_0 if i_le_e else e1_1
    e2_s = e2_0 if i_le_e else e2_1
    eta_s_n = eta0_n if i_le_e else eta1  # eta of the smaller angle, as a fraction
    eta_s_d = delta0 if i_le_e else 1.0
    mu_l = mu if i_le_e else mu0
    sin_l = sin1 if i_le_e else sin0
    e1_l = e1_1 if i_le_e else e1_0
    e2_l = e2_1 if i_le_e else e2_0
    inv_d = 1.0 / (2.0 - e1_l - simd_atan(tan_half) * (2.0 / np.pi) * e1_s)
    m_s = chi * (mu_s + sin_s * tan_t * (cos_psi * e2_l + sin2_half * e2_s) * inv_d)
    m_l = chi * (mu_l + sin_l * tan_t * (e2_l - sin2_half * e2_s) * inv_d)
    # S / mu0 = m1 chi eta_s / (eta1 eta0 den) with den = eta_s (1 - f) + f chi mu_s
    den = eta_s_n * (1.0 - f) + f * chi * mu_s * eta_s_d
    return (m_s if i_le_e else m_l, m_l if i_le_e else m_s, eta_s_n * delta0, eta0_n * den)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _scattering_fraction(m0, m1, cos_g, w, b0, h, xi):
    """``(n, d)``: ``n / d = (1 + B(g)) p(g) + H(m0) H(m1) - 1`` (``brdf.shoe``,
    ``brdf.hg_phase``, ``brdf.h_function``), branch-free, with three divisions and two
    square roots."""
    g = 1.0 + np.sqrt((1.0 - cos_g) / max(1.0 + cos_g, _FLOOR)) * (1.0 / h)  # 1 + tan(g/2)/h
    y = 1.0 + 2.0 * xi * cos_g + xi * xi
    sp_n = (g + b0) * (1.0 - xi * xi)  # (1 + B) p = sp_n / sp_d
    sp_d = g * y * np.sqrt(y)
    d0, d1 = h_inverse_pair_simd(m0, m1, w)  # 1/H
    dd = d0 * d1
    return sp_n * dd + sp_d * (1.0 - dd), sp_d * dd


@numba.njit(cache=True, error_model="numpy", inline="always")
def _hapke_fraction(mu0, sin0, cos_g, cos_psi, mu, sin1, eta1, e1_1, e2_1, w, b0, h, xi,
                    tan_t, chi):
    """``(num, den)`` with ``num / den = moonshine.brdf.hapke_core(mu0, mu, cos_g, w, b0, h,
    xi, tan_t)`` (1/sr), given the terms of :func:`_incidence_terms` and
    :func:`_hapke_emission_terms`, for ``mu0, mu > 0``.  Branch-free (vectorizable);
    ``f = w/(4 pi) mu0_e/(mu0_e + mu_e) [(1 + B) p + H H - 1] S / mu0`` (Hapke 1981,
    1984, 1986) as one fraction: 9 divisions and square roots, against 23 divisions,
    2 square roots and a pow as written (the divider is the scarce unit of SIMD code).
    Unlike :func:`_incidence_terms`, this part is well conditioned: it may be compiled
    with ``fastmath={"contract"}`` (fused multiply-adds).
    """
    m0, m1, s_n, s_d = _roughness_fraction(mu0, sin0, cos_psi, mu, sin1, eta1, e1_1, e2_1,
                                           tan_t, chi)
    ms_n, ms_d = _scattering_fraction(m0, m1, cos_g, w, b0, h, xi)
    return _brdf_fraction(m0, m1, s_n, s_d, ms_n, ms_d, eta1, w, chi)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _brdf_fraction(m0, m1, s_n, s_d, ms_n, ms_d, eta1, w, chi):
    """``(num, den)`` of ``w/(4 pi) m0/(m0 + m1) (ms_n/ms_d) (S/mu0)``, see
    :func:`_roughness_fraction` and :func:`_scattering_fraction`."""
    return ((w / (4.0 * np.pi) * chi) * m0 * m1 * s_n * ms_n,
            (m0 + m1) * eta1 * s_d * ms_d)


@numba.njit(cache=True, error_model="numpy")
def _hapke_simd(mu0, cos_g, mu, sin1, eta1, e1_1, e2_1, w, b0, h, xi, tan_t, chi):
    """The kernel's SIMD form of ``moonshine.brdf.hapke_core`` (1/sr), one value: the
    fraction of :func:`_hapke_fraction` on the inputs of :func:`_incidence_terms`."""
    sin0, cos_psi = _incidence_terms(mu0, cos_g, mu, sin1)
    num, den = _hapke_fraction(mu0, sin0, cos_g, cos_psi, mu, sin1, eta1, e1_1, e2_1, w, b0,
                               h, xi, tan_t, chi)
    return num / den


# Scalar loops with branches (moonshine.transport.rim) are better served by libm and by
# evaluating only the applicable case of Hapke's shadowing:
@numba.njit(cache=True)
def _hapke_given_emission(mu0, cos_g, mu, sin1, eta1, e1_1, e2_1, w, b0, h, xi, tan_t, chi):
    """``moonshine.brdf.hapke_core(mu0, mu, cos_g, w, b0, h, xi, tan_t)`` (1/sr), with the
    emission terms precomputed by :func:`_hapke_emission_terms`; ``mu0, mu > 0``.  For
    scalar loops; brdf.py blends the cases i <= e and i >= e with a 0/1 weight, here the
    applicable case alone is evaluated (same arithmetic, so the same result)."""
    if mu0 == mu:
        return hapke_core(mu0, mu, cos_g, w, b0, h, xi, tan_t)  # brdf's blended case
    sin0 = np.sqrt(np.maximum(1.0 - mu0 * mu0, 0.0))
    cos_psi = (cos_g - mu0 * mu) / (sin0 * sin1 + _TINY)
    cos_psi = np.minimum(np.maximum(cos_psi, -1.0), 1.0)
    psi = np.arccos(cos_psi)
    eta0, e1_0, e2_0 = _eta(mu0, sin0, tan_t, chi)
    if mu0 > mu:  # i < e
        m0, m1, den = rough_cosines(mu0, sin0, eta0, e1_0, e2_0, mu, sin1, e1_1, e2_1,
                                    cos_psi, psi, tan_t, chi)
    else:
        m1, m0, den = rough_cosines(mu, sin1, eta1, e1_1, e2_1, mu0, sin0, e1_0, e2_0,
                                    cos_psi, psi, tan_t, chi)
    return rough_hapke(m0, m1, m1 / eta1 / eta0 * chi * (1.0 / den), cos_g, w, b0, h, xi)


@numba.njit(cache=True, error_model="numpy", fastmath={"contract"})
def _accumulate_pairs(n, acc, weight_n, weight_d, mu0, sin0, cos_g, cos_psi, mu, sin1, eta1,
                      e1_1, e2_1, w, b0, h, xi, tan_t, chi, m0, m1, s_n, s_d):
    """``acc[j] += weight_n[j] / weight_d[j] * f_hapke`` for ``j < n`` where
    ``weight_n[j] > 0`` (one lunar point, arrays over pixels; ``m0``, ``m1``, ``s_n``,
    ``s_d`` are work rows).  Vectorized, with fused multiply-adds: the ill-conditioned
    inputs ``mu0``, ``cos_psi`` come from the caller.  Two loops rather than one: the
    single loop spills registers, and is 15% slower."""
    for j in range(n):
        m0[j], m1[j], s_n[j], s_d[j] = _roughness_fraction(
            mu0[j], sin0[j], cos_psi[j], mu, sin1, eta1, e1_1, e2_1, tan_t, chi)
    for j in range(n):
        ms_n, ms_d = _scattering_fraction(m0[j], m1[j], cos_g[j], w, b0, h, xi)
        num, den = _brdf_fraction(m0[j], m1[j], s_n[j], s_d[j], ms_n, ms_d, eta1, w, chi)
        acc[j] += (weight_n[j] * num) / (weight_d[j] * den) if weight_n[j] > 0.0 else 0.0


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _earthshine_kernel(rot, sun_hat, scale, moon, q, m, o, mu, order, n_use, normals, area,
                       parent, radius, moon_radius, w, b0, h, xi, tan_t, out):
    """Accumulate rows of A into ``out`` (zeroed, ``(T, n_pix)``), threads over times.

    ``rot`` (T,3,3) Earth rotations; ``sun_hat`` (T,3); ``scale`` (T,) = F_sun / pi;
    ``moon`` (T,3) the Moon's centre, km; per (time, point): ``q`` position, ``m``
    normal, ``o`` unit vector to the observer (T,P,3), ``mu`` = m . o (T,P);
    ``order[t, :n_use[t]]`` the usable points.  Fine-grid pixels: ``normals`` (3,K)
    body-fixed, ``area`` (K,) km^2, ``parent`` (K,) output column; ``radius`` and
    ``moon_radius`` in km.

    Per time, the pixels that are sunlit and may face the Moon are gathered (about a
    quarter of them).  Then, per usable point, branch-free loops over them evaluate the
    exact tests (facing the point, above its horizon: signs of unnormalized dot
    products) and the term of every pixel, keeping it only where the tests pass; LLVM
    vectorizes them (SIMD).  The few pairs evaluated in vain (pixels at the edge of
    the Moon-facing hemisphere, 0.8%) cost less than branches would.
    """
    n_t = rot.shape[0]
    n_fine = normals.shape[1]
    chi = 1.0 / np.sqrt(1.0 + np.pi * tan_t * tan_t)
    # A pixel faces point q iff n . (radius n - q) < 0, i.e. n . q > radius (|n| = 1);
    # n . q <= n . moon + moon_radius, so no point faces a pixel with
    # n . moon <= radius - moon_radius (1 km of margin covers the rounding).
    facing_min = radius - moon_radius - 1.0
    # Times in blocks of _BLOCK, with work rows allocated once per block (per time, the
    # allocations cost ~0.5 us each, some 10% of the run).
    for blk in numba.prange((n_t + _BLOCK - 1) // _BLOCK):
        work = np.empty((18, n_fine))
        iwork = np.empty((2, n_fine), np.int64)
        for t in range(blk * _BLOCK, min(n_t, (blk + 1) * _BLOCK)):
            _earthshine_time(t, rot, sun_hat, scale, moon, q, m, o, mu, order, n_use,
                             normals, area, parent, radius, facing_min, w, b0, h, xi,
                             tan_t, chi, out, work, iwork)


@numba.njit(cache=True, error_model="numpy")
def _earthshine_time(t, rot, sun_hat, scale, moon, q, m, o, mu, order, n_use, normals, area,
                     parent, radius, facing_min, w, b0, h, xi, tan_t, chi, out, work, iwork):
    """Row ``t`` of :func:`_earthshine_kernel`, with work rows ``work`` (18, K) float and
    ``iwork`` (2, K) int."""
    nx, ny, nz, cos_sun = work[0], work[1], work[2], work[3]
    px, py, pz, acc = work[4], work[5], work[6], work[7]
    # per candidate: cos_inc, sin_inc, cos_g, cos_psi, and the geometric weight
    # cos_emit cos_inc / r^2 = (-n.d) cos_inc / r^3 as a fraction (0 where not seen)
    b_mu0, b_sin0, b_cg, b_cpsi, b_wn, b_wd = (work[8], work[9], work[10], work[11],
                                               work[12], work[13])
    scratch = work[14:]
    keep, k_cand = iwork[0], iwork[1]
    n_fine = normals.shape[1]
    n_p = n_use[t]
    if n_p == 0:
        return
    # Candidate pixels: flagged (SIMD), their indices gathered (branch-free: write
    # always, advance if kept), then their normals, positions (km) and cos_sun
    # recomputed (the same arithmetic, so the same bits).  Stores are what costs here.
    # (R, s and the Moon as scalars, so that LLVM need not reload them around stores.)
    r00, r01, r02 = rot[t, 0, 0], rot[t, 0, 1], rot[t, 0, 2]
    r10, r11, r12 = rot[t, 1, 0], rot[t, 1, 1], rot[t, 1, 2]
    r20, r21, r22 = rot[t, 2, 0], rot[t, 2, 1], rot[t, 2, 2]
    sx, sy, sz = sun_hat[t, 0], sun_hat[t, 1], sun_hat[t, 2]
    cx, cy, cz = moon[t, 0], moon[t, 1], moon[t, 2]
    for k in range(n_fine):
        a0, a1, a2 = normals[0, k], normals[1, k], normals[2, k]
        x = r00 * a0 + r01 * a1 + r02 * a2
        y = r10 * a0 + r11 * a1 + r12 * a2
        z = r20 * a0 + r21 * a1 + r22 * a2
        keep[k] = (x * sx + y * sy + z * sz > 0.0) & (x * cx + y * cy + z * cz > facing_min)
    n_c = 0
    for k in range(n_fine):
        k_cand[n_c] = k
        n_c += keep[k]
    for j in range(n_c):
        k = k_cand[j]
        a0, a1, a2 = normals[0, k], normals[1, k], normals[2, k]
        x = r00 * a0 + r01 * a1 + r02 * a2
        y = r10 * a0 + r11 * a1 + r12 * a2
        z = r20 * a0 + r21 * a1 + r22 * a2
        nx[j], ny[j], nz[j], cos_sun[j] = x, y, z, x * sx + y * sy + z * sz
        px[j], py[j], pz[j] = radius * x, radius * y, radius * z
        acc[j] = 0.0
    for i in range(n_p):
        p = order[t, i]
        qx, qy, qz = q[t, p, 0], q[t, p, 1], q[t, p, 2]
        mx, my, mz = m[t, p, 0], m[t, p, 1], m[t, p, 2]
        ox, oy, oz = o[t, p, 0], o[t, p, 1], o[t, p, 2]
        mu_p = mu[t, p]
        sin1, eta1, e1_1, e2_1 = _hapke_emission_terms(mu_p, tan_t, chi)
        for j in range(n_c):  # SIMD: the exact direction cosines, as the baseline
            dx, dy, dz = px[j] - qx, py[j] - qy, pz[j] - qz
            nd = nx[j] * dx + ny[j] * dy + nz[j] * dz  # = -r cos_emit
            md = mx * dx + my * dy + mz * dz  # = r cos_inc
            r2 = dx * dx + dy * dy + dz * dz
            r = np.sqrt(r2)
            cos_inc = md / r
            cos_g = min((ox * dx + oy * dy + oz * dz) / r, 1.0)  # brdf.hapke clips too
            b_mu0[j], b_cg[j] = cos_inc, cos_g
            b_sin0[j], b_cpsi[j] = _incidence_terms(cos_inc, cos_g, mu_p, sin1)
            # facing the point and above its horizon (else the BRDF is not used)
            b_wn[j] = -nd * cos_inc if (nd < 0.0) & (md > 0.0) else 0.0
            b_wd[j] = r * r2
        _accumulate_pairs(n_c, acc, b_wn, b_wd, b_mu0, b_sin0, b_cg, b_cpsi, mu_p, sin1,
                          eta1, e1_1, e2_1, w, b0, h, xi, tan_t, chi, scratch[0], scratch[1],
                          scratch[2], scratch[3])
    norm = scale[t] / n_p
    for j in range(n_c):
        k = k_cand[j]
        out[t, parent[k]] += norm * cos_sun[j] * area[k] * acc[j]


def _fine_pixels(grid, supersample, earth_radius_km):
    """Body-fixed normals, areas (km^2) and parent columns of the integration pixels."""
    if int(supersample) == 1:
        fine, parent = grid, np.arange(grid.n_pix)
    else:
        fine, parent = grid.supersampled(int(supersample))
    normals = np.ascontiguousarray(np.asarray(fine.normals, dtype=float).T)  # (3, K)
    area = np.asarray(fine.solid_angle, dtype=float) * earth_radius_km**2
    return normals, area, np.ascontiguousarray(parent, dtype=np.int64)


def _check_inputs(sun_km, moon_km, observer_km, earth_rot, moon_rot):
    arrays = [np.asarray(a, dtype=float) for a in (sun_km, moon_km, observer_km)]
    rots = [np.asarray(a, dtype=float) for a in (earth_rot, moon_rot)]
    n = arrays[0].shape[0]
    for a in arrays:
        if a.shape != (n, 3):
            raise ValueError(f"position arrays must be (N, 3), got {a.shape}")
    for a in rots:
        if a.shape != (n, 3, 3):
            raise ValueError(f"rotation arrays must be (N, 3, 3), got {a.shape}")
    return arrays + rots


class _Plan:
    """Per-time and per-point inputs of the kernel, computed once with numpy."""

    def __init__(self, sun_km, moon_km, observer_km, earth_rot, moon_rot, grid,
                 points_lat_deg, points_lon_deg, hapke_params, supersample):
        sun, moon, obs, erot, mrot = _check_inputs(sun_km, moon_km, observer_km, earth_rot,
                                                   moon_rot)
        lat = np.atleast_1d(np.asarray(points_lat_deg, float))
        lon = np.atleast_1d(np.asarray(points_lon_deg, float))
        geo = lunar_point_geometry(sun, moon, obs, mrot, lat, lon)
        usable = geo["usable"]
        self.n_pix = grid.n_pix
        self.kept = np.flatnonzero(usable.any(axis=1))
        self.fine = _fine_pixels(grid, supersample, EARTH_RADIUS_KM)
        self.hapke = _hapke_args(hapke_params)
        sun_dist = np.linalg.norm(sun, axis=1)
        self.erot = erot
        self.moon = moon
        self.scale = solar_flux(sun_dist) / np.pi
        self.sun_hat = sun / sun_dist[:, None]
        self.geo = geo
        # Usable points first in each row (stable, so they stay in input order).
        self.order = np.argsort(~usable, axis=1, kind="stable").astype(np.int64)
        self.n_use = usable.sum(axis=1).astype(np.int64)

    def rows(self, t, out):
        """Fill ``out`` (zeroed, ``(len(t), n_pix)`` float64) with the rows of times ``t``."""
        # Small scheduling chunks: the work per time varies with the number of usable
        # points (0-10 through a month), so the default equal halves balance poorly.
        # Two blocks of _BLOCK times each.
        old = numba.set_parallel_chunksize(2)
        try:
            self._kernel(t, out)
        finally:
            numba.set_parallel_chunksize(old)
        return out

    def _kernel(self, t, out):
        c = np.ascontiguousarray
        g = self.geo
        _earthshine_kernel(c(self.erot[t]), c(self.sun_hat[t]), self.scale[t], c(self.moon[t]),
                           c(g["position_km"][t]), c(g["normal"][t]), c(g["to_observer"][t]),
                           c(g["cos_obs"][t]), self.order[t], self.n_use[t], *self.fine,
                           EARTH_RADIUS_KM, MOON_RADIUS_KM, *self.hapke, out)


def usable_times(sun_km, moon_km, observer_km, moon_rot, points_lat_deg, points_lon_deg):
    """``(kept, n_points)``: input times with >= 1 usable lunar point, and their counts."""
    geo = lunar_point_geometry(sun_km, moon_km, observer_km, moon_rot,
                               np.atleast_1d(points_lat_deg), np.atleast_1d(points_lon_deg))
    n = geo["usable"].sum(axis=1)
    kept = np.flatnonzero(n)
    return kept, n[kept]


def earthshine_matrix(sun_km, moon_km, observer_km, earth_rot, moon_rot, grid,
                      points_lat_deg, points_lon_deg, hapke_params=None, supersample=1,
                      dtype=np.float64, chunk=1024, progress=None):
    """Earthshine transfer matrix of a single-pixel Moon (paper Sec. 4.1).

    Parameters
    ----------
    sun_km, moon_km, observer_km : (N, 3) geocentric positions, GCRS axes, km.
    earth_rot, moon_rot : (N, 3, 3) body-fixed -> GCRS rotations (``v_gcrs = R @ v``).
    grid : a :mod:`moonshine.grids` grid of the Earth (``n_pix`` columns).
    points_lat_deg, points_lon_deg : (P,) selenographic latitude and east longitude of
        the lunar sample points (see :func:`lunar_points`).
    hapke_params : overrides of the lunar Hapke parameters (``w, b0, h, xi,
        theta_bar_deg``).
    supersample : integrate each pixel on a ``supersample``-times finer grid (in both
        directions) so the terminator and the lunar horizon cut pixels correctly.
    dtype : dtype of ``A`` (the kernel computes in float64).
    chunk : times per kernel call; ``progress(n_done)`` is called after each chunk with
        the number of rows finished so far.

    Returns
    -------
    A : (n_kept, n_pix) radiance per unit Earth albedo, W m^-2 sr^-1: the mean over the
        usable points at each kept time.
    kept : (n_kept,) indices of the input times with at least one usable point.
    n_points : (n_kept,) number of usable points averaged in each row.
    """
    plan = _Plan(sun_km, moon_km, observer_km, earth_rot, moon_rot, grid, points_lat_deg,
                 points_lon_deg, hapke_params, supersample)
    A = np.zeros((len(plan.kept), plan.n_pix), dtype)
    chunk = max(1, int(chunk))
    for start in range(0, len(plan.kept), chunk):
        t = plan.kept[start:start + chunk]
        if np.dtype(dtype) == np.float64:
            plan.rows(t, A[start:start + chunk])
        else:
            A[start:start + chunk] = plan.rows(t, np.zeros((len(t), plan.n_pix)))
        if progress is not None:
            progress(start + len(t))
    return A, plan.kept, plan.n_use[plan.kept]
