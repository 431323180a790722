"""Rim reflectance imaging: one photo of the Moon's dark limb (the paper's Sec. 3.1, Fig. 3).

At a single instant the observer sees the lunar disk; its dark part is lit only by
earthshine.  Near the limb a lunar point's local horizon cuts through the Earth's disk
("earthrise"), so neighbouring points along a radial line see different slices of the
Earth: their radiances constrain 1D slices of the Earth's albedo map.  Each sample point
is one row of ``A`` (radiance per unit Earth albedo, W m^-2 sr^-1)::

    A[p, j] = mean_s  (F_sun / pi) cos_sun_j cos_emit dA_j / r^2  <cos_inc>_j  f_moon

over the ``subsamples x subsamples`` sub-samples ``s`` of point ``p``'s resolution element
(a sub-sample whose sky direction misses the Moon sees dark sky and adds 0), with the
terms of :mod:`moonshine.transport.earthshine` (Hapke BRDF for the Moon, Lambert for the
Earth) evaluated per (sub-sample, Earth pixel).

Sampling (:func:`rim_samples`)
    Sky directions are topocentric: they start at the observer and are intersected with
    the lunar sphere, so the 0.95 degree parallax of the Moon (the observer is not at the
    geocentre) is in the geometry.  The *dark limb* is the half of the limb opposite the
    Sun's direction projected on the sky; position angles ``phi`` are measured on the sky
    from the anti-Sun direction.  Lines are evenly spaced (at the centres of ``lines``
    equal sub-arcs) over ``|phi| <= 90 deg - cusp_margin_deg`` (default 10 deg, which
    keeps the lines away from the cusps, where the terminator meets the limb and the
    glare of the sunlit crescent is strongest), further narrowed if needed so that no
    sub-sample of any line is sunlit (found by bisection on ``phi``).  Hence the lines
    contain no sunlit sub-sample; :func:`rim_matrix` refuses samples that do.  On each
    line, point ``k = 0 .. points-1`` is centred ``k * resolution`` inside the limb
    (point 0 straddles the limb: about half its element is off the disk); its element is
    a square of side ``resolution`` aligned with the radial line.

Earthrise (sub-pixel horizon)
    The horizon of a lunar point is a plane; over an Earth pixel its height
    ``h(X) = m . (X - P)`` is linear in the pixel's tangent coordinates, so across a
    pixel of half-widths ``(a, b)`` (east, north, km) ``h = h_c + (m.e) x + (m.n) y``.
    The pixel's visible fraction ``P(h > 0)`` and the pixel mean of ``max(h, 0)`` (the
    factor ``cos_inc``, which vanishes at the horizon) follow in closed form from the
    trapezoidal distribution of the sum of two uniform variables (:func:`horizon_ramp`):
    an analytic partial-visibility fraction, exact for a flat rectangular pixel.  The
    BRDF takes the mean ``cos_inc`` over the visible part.  The Sun's terminator and the
    Earth's limb as seen from the point are decided at pixel centres, as in the
    single-pixel model (``supersample`` refines both).  Pixels fully above the horizon
    get exactly the single-pixel earthshine terms, so rows far inside the limb equal
    :func:`moonshine.transport.earthshine.earthshine_matrix` at the same lunar point.

Positions are geocentric GCRS km at one instant (light-time between Earth and Moon, 1.3 s,
ignored as in the single-pixel model); the Moon is a sphere of uniform Hapke parameters
(no topography, the paper's "Discussion").
"""

import math

import numba
import numpy as np
from numba.extending import register_jitable

from moonshine.constants import SUN_RADIUS_KM
from moonshine.grids import normalized
from moonshine.transport.earthshine import (
    EARTH_RADIUS_KM,
    MOON_RADIUS_KM,
    _hapke_args,
    _hapke_emission_terms,
    _hapke_given_emission,
    solar_flux,
    sun_above_horizon,
)

ARCSEC_RAD = math.pi / 648000.0
DEFAULT_CUSP_MARGIN_DEG = 10.0


# --- the horizon ramp -----------------------------------------------------------------


@register_jitable
def _ramp(h, a, b):
    """``(P(h + S > 0), E[max(h + S, 0)])`` for ``S = U1 + U2``, ``U1 ~ U(-a, a)``,
    ``U2 ~ U(-b, b)`` independent (``a, b >= 0``).

    The density of ``S`` is a trapezoid on ``[-(a+b), a+b]`` (flat, ``1/(2a)``, on
    ``|s| < a - b`` for ``a >= b``).  With ``u = |h|``, the tail ``q = P(S > u)`` and
    ``G = E[max(S - u, 0)]`` are piecewise polynomials; by the symmetry of ``S``,
    ``P(h + S > 0) = 1 - q`` and ``E[max(h + S, 0)] = h + G`` for ``h > 0``.
    """
    if a < b:
        a, b = b, a
    u = abs(h)
    if a <= 1e-300:  # no spread: a step at h = 0
        return (1.0, h) if h > 0.0 else (0.0, 0.0)
    if u >= a + b:
        q, g = 0.0, 0.0
    elif u >= a - b:  # in the ramp of the trapezoid
        length = a + b - u
        q = length * length / (8.0 * a * b)
        g = length * length * length / (24.0 * a * b)
    else:  # on its flat top
        c = a - b - u
        q = (a - u) / (2.0 * a)
        g = c * c / (4.0 * a) + b * c / (2.0 * a) + b * b / (3.0 * a)
    if h > 0.0:
        return 1.0 - q, h + g
    return q, g


@numba.vectorize(["float64(float64, float64, float64)"], cache=True)
def _ramp_fraction(h, a, b):
    return _ramp(h, a, b)[0]


@numba.vectorize(["float64(float64, float64, float64)"], cache=True)
def _ramp_mean(h, a, b):
    return _ramp(h, a, b)[1]


def horizon_ramp(h, a, b):
    """Visible fraction and mean positive height of a pixel cut by a horizon plane.

    ``h`` is the height of the pixel centre above the plane and ``a``, ``b`` the extents
    of the height over the pixel (``|m.e| * half_width_east``, ``|m.n| * half_width_north``),
    all in the same unit (km).  Returns ``(P(h > 0), E[max(h, 0)])`` over the pixel,
    arrays broadcast from the inputs.
    """
    h, a, b = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (h, a, b)))
    return _ramp_fraction(h, a, b), _ramp_mean(h, a, b)


# --- Earth pixels ---------------------------------------------------------------------


def earth_pixels(grid, earth_rot, supersample=1, earth_radius_km=EARTH_RADIUS_KM):
    """Integration pixels of the Earth at one instant, GCRS axes.

    Returns a dict: ``position_km``, ``normal``, ``east``, ``north`` ``(K, 3)``,
    ``half_east_km``, ``half_north_km``, ``area_km2`` and ``parent`` (output column)
    ``(K,)``.  Lat-lon pixels have half-widths ``R cos(lat) dlon/2`` and ``R dlat/2``;
    HEALPix pixels are treated as squares of their area (an approximation: they are
    diamonds).
    """
    fine, parent = (grid, np.arange(grid.n_pix)) if int(supersample) == 1 \
        else grid.supersampled(int(supersample))
    lat, lon = np.asarray(fine.lat_rad, float), np.asarray(fine.lon_rad, float)
    area = np.asarray(fine.solid_angle, float) * earth_radius_km**2
    if fine.kind == "latlon":
        half_e = earth_radius_km * np.cos(lat) * np.pi / fine.n_lon
        half_n = np.full(len(lat), earth_radius_km * np.pi / (2 * fine.n_lat))
    else:
        half_e = half_n = 0.5 * np.sqrt(area)
    east_bf = np.stack([-np.sin(lon), np.cos(lon), 0 * lon], -1)
    north_bf = np.stack([-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)], -1)
    R = np.asarray(earth_rot, float).reshape(3, 3)
    normal = np.asarray(fine.normals, float) @ R.T
    c = np.ascontiguousarray
    return {"position_km": c(earth_radius_km * normal), "normal": c(normal),
            "east": c(east_bf @ R.T), "north": c(north_bf @ R.T),
            "half_east_km": c(half_e), "half_north_km": c(half_n), "area_km2": c(area),
            "parent": c(np.asarray(parent, np.int64))}


# --- sampling the dark limb -----------------------------------------------------------


def sky_frame(sun_km, moon_km, observer_km):
    """The observer's view of the Moon at one instant.

    Returns a dict of GCRS unit vectors: ``center`` (observer -> Moon centre),
    ``dark`` (on the sky, from the disk centre away from the Sun: the middle of the dark
    limb), ``across`` (``center x dark``), ``north`` and ``east`` (celestial, on the sky);
    and ``distance_km`` (observer - Moon centre), ``radius_rad`` (apparent angular radius
    ``asin(R / distance)``), ``bright_limb_pa_deg`` (position angle of the bright limb's
    midpoint, east of north).
    """
    sun, moon, obs = (np.asarray(v, float).reshape(3) for v in (sun_km, moon_km, observer_km))
    w = moon - obs
    dist = np.linalg.norm(w)
    d0 = w / dist
    s = sun - moon
    s_sky = s - (s @ d0) * d0
    if np.linalg.norm(s_sky) < 1e-9 * np.linalg.norm(s):
        raise ValueError("the Sun is along the line of sight: no dark limb is defined")
    dark = -normalized(s_sky)
    north = normalized(np.array([0.0, 0.0, 1.0]) - d0[2] * d0)
    east = np.cross(north, d0)
    pa = math.degrees(math.atan2(-dark @ east, -dark @ north)) % 360.0
    return {"center": d0, "dark": dark, "across": np.cross(d0, dark), "north": north,
            "east": east, "distance_km": dist, "radius_rad": math.asin(MOON_RADIUS_KM / dist),
            "bright_limb_pa_deg": pa}


def intersect_moon(directions, observer_km, moon_km, moon_radius_km=MOON_RADIUS_KM):
    """First intersection of rays from the observer with the lunar sphere.

    ``directions`` ``(..., 3)`` unit vectors.  Returns ``(on_disk, position_km, normal,
    cos_obs)``; off the disk positions and normals are NaN and ``cos_obs`` 0.
    ``cos_obs = normal . (-direction) = sqrt(R^2 - p^2) / R`` with ``p`` the ray's
    distance from the centre, computed from a cross product to keep precision at the limb.
    """
    u = np.asarray(directions, float)
    obs = np.asarray(observer_km, float).reshape(3)
    w = np.asarray(moon_km, float).reshape(3) - obs
    p = np.linalg.norm(np.cross(u, w), axis=-1)
    disc = (moon_radius_km - p) * (moon_radius_km + p)
    on = disc > 0.0
    root = np.sqrt(np.where(on, disc, 0.0))
    s = u @ w - root
    rel = s[..., None] * u - w  # point - centre
    normal = np.where(on[..., None], rel / moon_radius_km, np.nan)
    normal = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
    position = np.where(on[..., None], obs + s[..., None] * u, np.nan)
    return on, position, normal, np.where(on, root / moon_radius_km, 0.0)


def _line_directions(frame, phi, depth_rad, offsets_rad):
    """Sky directions ``(n_phi, n_depth, n_sub, 3)`` of the sub-samples of radial lines.

    Point centres sit at angle ``radius - depth`` from the disk centre along position
    angle ``phi`` (from the anti-Sun direction); sub-samples are offset by
    ``offsets_rad`` ``(n_sub, 2)`` (radial outward, tangential) in the tangent plane.
    """
    phi = np.atleast_1d(phi)[:, None, None, None]
    theta = (frame["radius_rad"] - np.asarray(depth_rad))[None, :, None, None]
    d0, e1, e2 = frame["center"], frame["dark"], frame["across"]
    radial = np.cos(phi) * e1 + np.sin(phi) * e2  # on the sky, outward
    center = np.cos(theta) * d0 + np.sin(theta) * radial
    e_r = -np.sin(theta) * d0 + np.cos(theta) * radial
    e_t = -np.sin(phi) * e1 + np.cos(phi) * e2
    dr = np.tan(offsets_rad[:, 0])[None, None, :, None]
    dt = np.tan(offsets_rad[:, 1])[None, None, :, None]
    return normalized(center + dr * e_r + dt * e_t)


def _sun_sine(position, normal, sun_km):
    """Sine of the Sun's altitude above each point's horizon."""
    return np.einsum("...i,...i->...", normal, normalized(np.asarray(sun_km, float) - position))


def _dark_limit(frame, sign, depth, offsets, sun_km, moon_km, observer_km, iters=40):
    """Largest ``|phi|`` (radians, <= pi/2) on side ``sign`` up to which lines are all dark."""

    def dark(phi):
        u = _line_directions(frame, sign * phi, depth, offsets)
        on, pos, nrm, _ = intersect_moon(u, observer_km, moon_km)
        return not np.any(on & sun_above_horizon(pos, nrm, np.asarray(sun_km, float)))

    if not dark(0.0):
        raise ValueError("the middle of the dark limb is sunlit: the Moon is too full for rim "
                         "imaging at this depth")
    lo, hi = 0.0, 0.5 * math.pi
    if dark(hi):
        return hi
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if dark(mid) else (lo, mid)
    return lo


def rim_samples(sun_km, moon_km, observer_km, lines=45, points=55, resolution_arcsec=0.4,
                subsamples=4, cusp_margin_deg=DEFAULT_CUSP_MARGIN_DEG, moon_rot=None):
    """Sample points on radial lines over the dark limb, and their sub-samples.

    Inputs: one instant, geocentric GCRS km vectors ``(3,)``; ``moon_rot`` ``(3, 3)``
    (optional, Moon body-fixed -> GCRS) adds selenographic coordinates.  See the module
    docstring for the rule.  Returns a dict; ``n = lines * points`` rows in line-major
    order (point 0 of each line on the limb), ``S = subsamples**2``:

    ``line``, ``depth`` (n,) int; ``depth_arcsec`` (n,) distance inside the limb;
    ``phi_deg`` (lines,) position angles from the anti-Sun direction and ``pa_deg``
    (lines,) east of north; ``sky_arcsec`` (n, 2) and ``sub_sky_arcsec`` (n, S, 2)
    gnomonic (east, north) offsets from the disk centre; ``direction`` (n, S, 3) and
    ``center_direction`` (n, 3) unit vectors from the observer;
    ``on_disk`` (n, S); ``position_km``, ``normal`` (n, S, 3); ``cos_obs`` (n, S);
    ``sun_sine`` (n, S) sine of the Sun's altitude (below minus the sine of its radius:
    dark, the whole disk below the horizon); ``lat_deg``,
    ``lon_deg`` (n,) selenographic coordinates of the point centres (NaN off the disk;
    with ``moon_rot``); ``frame`` (:func:`sky_frame`) and ``arc_deg`` (the spanned
    ``phi`` interval).
    """
    lines, points, subsamples = int(lines), int(points), int(subsamples)
    frame = sky_frame(sun_km, moon_km, observer_km)
    res = float(resolution_arcsec) * ARCSEC_RAD
    depth = np.arange(points) * res
    grid = ((np.arange(subsamples) + 0.5) / subsamples - 0.5) * res
    offsets = np.stack(np.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
    if points * res >= frame["radius_rad"]:  # lines would cross the disk's centre
        raise ValueError(
            f"target.sample_points: {points} points x {float(resolution_arcsec):g}\" reach "
            f"{points * float(resolution_arcsec):.0f}\" inside the limb, past the Moon's "
            f"centre (its apparent radius is {frame['radius_rad'] / ARCSEC_RAD:.0f}\" then); "
            "use fewer points or a finer resolution_arcsec")
    cap = math.radians(90.0 - float(cusp_margin_deg))
    hi = min(cap, _dark_limit(frame, +1.0, depth, offsets, sun_km, moon_km, observer_km))
    lo = -min(cap, _dark_limit(frame, -1.0, depth, offsets, sun_km, moon_km, observer_km))
    if hi - lo <= 0:
        raise ValueError("no dark limb left after the cusp margin")
    phi = lo + (np.arange(lines) + 0.5) * (hi - lo) / lines
    u = _line_directions(frame, phi, depth, offsets).reshape(lines * points, -1, 3)
    on, pos, nrm, cos_obs = intersect_moon(u, observer_km, moon_km)
    centers = _line_directions(frame, phi, depth, np.zeros((1, 2))).reshape(-1, 3)
    c_on, _, c_nrm, _ = intersect_moon(centers, observer_km, moon_km)

    def sky(v):
        return np.stack([v @ frame["east"], v @ frame["north"]], -1) / (
            v @ frame["center"])[..., None] / ARCSEC_RAD

    radial = np.cos(phi)[:, None] * frame["dark"] + np.sin(phi)[:, None] * frame["across"]
    radial_pa = np.degrees(np.arctan2(radial @ frame["east"], radial @ frame["north"]))
    out = {"line": np.repeat(np.arange(lines), points), "depth": np.tile(np.arange(points), lines),
           "depth_arcsec": np.tile(depth / ARCSEC_RAD, lines), "phi_deg": np.degrees(phi),
           "pa_deg": radial_pa % 360.0, "sky_arcsec": sky(centers), "sub_sky_arcsec": sky(u),
           "direction": u, "center_direction": centers, "on_disk": on, "position_km": pos,
           "normal": nrm, "cos_obs": cos_obs,
           "sun_sine": np.where(on, _sun_sine(pos, nrm, sun_km), np.nan),
           "frame": frame, "arc_deg": (math.degrees(lo), math.degrees(hi)),
           "resolution_arcsec": float(resolution_arcsec), "subsamples": subsamples}
    if moon_rot is not None:
        bf = np.where(c_on[:, None], c_nrm, np.nan) @ np.asarray(moon_rot, float).reshape(3, 3)
        out["lat_deg"] = np.degrees(np.arcsin(np.clip(bf[:, 2], -1, 1)))
        out["lon_deg"] = np.degrees(np.arctan2(bf[:, 1], bf[:, 0]))
    return out


# --- kernels --------------------------------------------------------------------------


@numba.njit(parallel=True, cache=True)
def _rim_kernel(q, m, o, mu, on, X, N, E, Nn, half_e, half_n, area, cos_sun, parent, scale,
                w, b0, h, xi, tan_t, out):
    """Accumulate rows of A into ``out`` (zeroed, ``(n_rows, n_pix)``), one thread per row.

    Per (row, sub-sample): ``q`` position, ``m`` normal, ``o`` unit vector to the
    observer ``(n, S, 3)``, ``mu = m . o`` and ``on`` (on the disk) ``(n, S)``.  Earth
    pixels (only the sunlit ones are passed): ``X`` position, ``N`` normal, ``E``/``Nn``
    east/north unit vectors ``(K, 3)``, ``half_e``/``half_n`` half-widths (km),
    ``area`` (km^2), ``cos_sun`` and ``parent`` ``(K,)``.  ``scale = F_sun / pi / S``.
    """
    n_rows, n_sub = q.shape[0], q.shape[1]
    n_fine = X.shape[0]
    chi = 1.0 / np.sqrt(1.0 + np.pi * tan_t * tan_t)
    for row in numba.prange(n_rows):
        for s in range(n_sub):
            if not on[row, s]:
                continue  # dark sky
            mu_p = mu[row, s]
            sin1, eta1, e1_1, e2_1 = _hapke_emission_terms(mu_p, tan_t, chi)
            qx, qy, qz = q[row, s, 0], q[row, s, 1], q[row, s, 2]
            mx, my, mz = m[row, s, 0], m[row, s, 1], m[row, s, 2]
            ox, oy, oz = o[row, s, 0], o[row, s, 1], o[row, s, 2]
            for k in range(n_fine):
                dx, dy, dz = X[k, 0] - qx, X[k, 1] - qy, X[k, 2] - qz
                nd = N[k, 0] * dx + N[k, 1] * dy + N[k, 2] * dz  # = -r cos_emit
                if nd >= 0.0:
                    continue  # pixel faces away from the point
                hc = mx * dx + my * dy + mz * dz  # height above the point's horizon
                ra = abs(mx * E[k, 0] + my * E[k, 1] + mz * E[k, 2]) * half_e[k]
                rb = abs(mx * Nn[k, 0] + my * Nn[k, 1] + mz * Nn[k, 2]) * half_n[k]
                if hc <= -(ra + rb):
                    continue  # pixel wholly below the horizon
                if hc >= ra + rb:
                    frac, hpos = 1.0, hc
                else:
                    frac, hpos = _ramp(hc, ra, rb)
                    if frac <= 1e-12 or hpos <= 0.0:
                        continue
                r2 = dx * dx + dy * dy + dz * dz
                r = np.sqrt(r2)
                cos_inc = min(hpos / (frac * r), 1.0)  # mean over the visible part
                cos_g = min((ox * dx + oy * dy + oz * dz) / r, 1.0)
                f = _hapke_given_emission(cos_inc, cos_g, mu_p, sin1, eta1, e1_1, e2_1,
                                          w, b0, h, xi, tan_t, chi)
                out[row, parent[k]] += (scale * cos_sun[k] * area[k] * (-nd / r)
                                        * (hpos / r) * f / r2)


@numba.njit(parallel=True, cache=True)
def _visibility_kernel(q, m, X, N, E, Nn, half_e, half_n, area, frac_out, disk_out):
    """Per point ``(P, 3)``: fraction of each Earth pixel above its horizon (``frac_out``
    ``(P, K)``, or ``(0, 0)`` not to store it) and the solid-angle fraction of the Earth's
    disk above it (``disk_out`` ``(P,)``, NaN for a point that sees no Earth pixel)."""
    n_p, n_fine = q.shape[0], X.shape[0]
    store = frac_out.shape[0] > 0
    for p in numba.prange(n_p):
        num, den = 0.0, 0.0
        for k in range(n_fine):
            dx, dy, dz = X[k, 0] - q[p, 0], X[k, 1] - q[p, 1], X[k, 2] - q[p, 2]
            nd = N[k, 0] * dx + N[k, 1] * dy + N[k, 2] * dz
            if nd >= 0.0:
                continue
            hc = m[p, 0] * dx + m[p, 1] * dy + m[p, 2] * dz
            ra = abs(m[p, 0] * E[k, 0] + m[p, 1] * E[k, 1] + m[p, 2] * E[k, 2]) * half_e[k]
            rb = abs(m[p, 0] * Nn[k, 0] + m[p, 1] * Nn[k, 1] + m[p, 2] * Nn[k, 2]) * half_n[k]
            frac = _ramp(hc, ra, rb)[0]
            r2 = dx * dx + dy * dy + dz * dz
            wgt = area[k] * (-nd) / (r2 * np.sqrt(r2))  # solid angle seen from the point
            num += frac * wgt
            den += wgt
            if store:
                frac_out[p, k] = frac
        disk_out[p] = num / den if den > 0.0 else np.nan


def earth_visibility(position_km, normal, earth_rot, grid, supersample=1, per_pixel=True):
    """How much of the Earth is above the local horizon of lunar points.

    ``position_km``, ``normal`` ``(P, 3)`` GCRS (geocentric km, unit); ``earth_rot``
    ``(3, 3)`` ITRS -> GCRS.  Returns ``(fraction, disk_fraction)``: ``fraction``
    ``(P, n_pix)`` the area fraction of each grid pixel facing the point that is above its
    horizon (0 for pixels facing away; ``None`` unless ``per_pixel``), and
    ``disk_fraction`` ``(P,)`` the solid-angle fraction of the Earth's disk, as seen from
    the point, above its horizon (1 = the whole Earth is up).
    """
    from moonshine.grids import coarsen

    q = np.ascontiguousarray(np.asarray(position_km, float).reshape(-1, 3))
    m = np.ascontiguousarray(np.asarray(normal, float).reshape(-1, 3))
    px = earth_pixels(grid, earth_rot, supersample)
    k = len(px["area_km2"])
    frac = np.zeros((len(q), k) if per_pixel else (0, 0))
    disk = np.empty(len(q))
    _visibility_kernel(q, m, px["position_km"], px["normal"], px["east"], px["north"],
                       px["half_east_km"], px["half_north_km"], px["area_km2"], frac, disk)
    if not per_pixel:
        return None, disk
    if int(supersample) > 1:
        frac = coarsen(frac * px["area_km2"], px["parent"], grid.n_pix) / coarsen(
            px["area_km2"], px["parent"], grid.n_pix)
    return frac, disk


def rim_matrix(samples, sun_km, earth_rot, grid, hapke_params=None, supersample=1):
    """Rim transfer matrix at one instant: one row per sample point (paper Sec. 3.1).

    Parameters
    ----------
    samples : :func:`rim_samples` output at this instant (its ``on_disk``,
        ``position_km``, ``normal``, ``direction``, ``cos_obs`` and ``sun_sine``).
    sun_km : (3,) geocentric Sun position, GCRS axes, km.
    earth_rot : (3, 3) ITRS -> GCRS rotation.
    grid : a :mod:`moonshine.grids` grid of the Earth.
    hapke_params : overrides of the lunar Hapke parameters.
    supersample : integrate each Earth pixel on a finer grid (terminator, Earth's limb).

    Returns
    -------
    A : (n_rows, n_pix) radiance per unit Earth albedo, W m^-2 sr^-1: the mean over each
        point's sub-samples (off-disk sub-samples count as 0).
    """
    on = np.ascontiguousarray(samples["on_disk"])
    sun = np.asarray(sun_km, float).reshape(3)
    d = np.linalg.norm(sun - samples["position_km"], axis=-1)
    if np.any(on & (np.nan_to_num(samples["sun_sine"], nan=-1.0) > -SUN_RADIUS_KM / d)):
        raise ValueError("some sub-samples are sunlit: their radiance is not earthshine "
                         "(use rim_samples, which keeps the lines on the dark limb)")
    px = earth_pixels(grid, earth_rot, supersample)
    sun_hat = sun / np.linalg.norm(sun)
    cos_sun = px["normal"] @ sun_hat
    lit = np.flatnonzero(cos_sun > 0.0)  # the night side adds nothing
    c = np.ascontiguousarray
    sel = {k: c(v[lit]) for k, v in px.items()}
    n_sub = on.shape[1]
    # F_sun at the Earth (distance from the geocentre), as in the single-pixel model.
    scale = float(solar_flux(np.linalg.norm(sun))) / np.pi / n_sub
    q = c(np.where(on[..., None], samples["position_km"], 0.0))  # off-disk: skipped
    m = c(np.where(on[..., None], samples["normal"], 0.0))
    o = c(-np.asarray(samples["direction"], float))
    A = np.zeros((on.shape[0], grid.n_pix))
    _rim_kernel(q, m, o, c(samples["cos_obs"]), on, sel["position_km"], sel["normal"],
                sel["east"], sel["north"], sel["half_east_km"], sel["half_north_km"],
                sel["area_km2"], c(cos_sun[lit]), sel["parent"], scale,
                *_hapke_args(hapke_params), A)
    return A


def point_visibility(samples, earth_rot, grid, supersample=1):
    """Mean over each point's on-disk sub-samples of the Earth's disk fraction above the
    horizon (:func:`earth_visibility`), ``(n_rows,)``; NaN for a point wholly off the disk."""
    on = samples["on_disk"]
    q = samples["position_km"][on]
    m = samples["normal"][on]
    _, disk = earth_visibility(q, m, earth_rot, grid, supersample, per_pixel=False)
    full = np.zeros(on.shape)
    full[on] = disk
    n = on.sum(axis=1)
    with np.errstate(invalid="ignore"):
        return np.where(n > 0, full.sum(axis=1) / np.maximum(n, 1), np.nan)


def disk_image(sun_km, moon_km, observer_km, n=401, half_width=1.05, hapke_params=None):
    """The lunar disk as the observer sees it, sunlit part only (for figures).

    Returns a dict: ``east_arcsec``, ``north_arcsec`` ``(n,)`` gnomonic sky offsets of the
    image columns and rows from the disk centre (north increases with the row index);
    ``radiance`` ``(n, n)`` sunlit radiance ``F cos_i f_hapke`` (W m^-2 sr^-1, 0 on the
    dark side, NaN off the disk); ``on_disk`` ``(n, n)``.
    """
    from moonshine.brdf import hapke

    frame = sky_frame(sun_km, moon_km, observer_km)
    half = half_width * math.tan(frame["radius_rad"])
    x = np.linspace(-half, half, n)
    ex, ny = np.meshgrid(x, x)
    u = normalized(frame["center"] + ex[..., None] * frame["east"] + ny[..., None] * frame["north"])
    on, pos, nrm, cos_obs = intersect_moon(u, observer_km, moon_km)
    to_sun = np.asarray(sun_km, float).reshape(3) - np.where(on[..., None], pos, 0.0)
    flux = solar_flux(np.linalg.norm(to_sun, axis=-1))
    to_sun = normalized(to_sun)
    cos_i = np.where(on, np.einsum("...i,...i->...", np.nan_to_num(nrm), to_sun), 0.0)
    cos_g = np.einsum("...i,...i->...", to_sun, -u)
    f = hapke(np.where(on, cos_i, 0.0), cos_obs, cos_g, **(hapke_params or {}))
    rad = np.where(on, flux * np.maximum(cos_i, 0.0) * f, np.nan)
    return {"east_arcsec": x / ARCSEC_RAD, "north_arcsec": x / ARCSEC_RAD, "radiance": rad,
            "on_disk": on}
