"""Disk-integrated reflected light of a body with an albedo map (paper Sec. 4.2, Mars).

A telescope that does not resolve the disk measures the irradiance

    y(t) = sum_j A[t, j] x_j,
    A[t, j] = F_sun(d_sun) * R^2 / d_obs^2 * integral over pixel j of cos_i cos_e f dOmega,

with ``x_j`` the albedo of pixel j, ``f`` the BRDF (1/sr, :mod:`moonshine.brdf`), the
clamped cosines ``cos_i = max(0, s . n)``, ``cos_e = max(0, o . n)`` for the unit
directions ``s`` to the Sun and ``o`` to the observer, and ``dOmega`` the solid angle on
the unit sphere (a pixel's area is ``R^2 dOmega``).  Sun and observer are far compared
with the radius, so their directions are taken from the body centre for every pixel.

Sub-pixel integration.  The integrand has kinks along the terminator and the limb, and
sampling it at pixel centres makes errors of about 1e-3 of the full-phase flux on a
75 x 30 grid (falling only as the square of the pixel size).  For a Lambertian BRDF on
a latitude-longitude grid the default path integrates each pixel exactly or nearly so:

- a pixel entirely lit and visible (checked with the pixel's circumradius) gets the
  exact integral ``s^T M_j o / pi``, with ``M_j = integral of n n^T dOmega`` over the
  cell in closed form;
- a pixel entirely dark or entirely hidden gets exactly 0;
- a pixel cut by the terminator or the limb is integrated over the part of its cell
  that is lit and visible: in the cell's ``(lon, lat)`` coordinates the cell is a
  rectangle, the two cosines are expanded to second order about its centre, the
  rectangle is clipped by their (linearized) zero lines into a convex polygon, and the
  product of the expansions and the area element ``cos(lat)`` is integrated over the
  polygon's triangles with the edge-midpoint rule.

On a 75 x 30 grid the disk-integrated flux of a uniform sphere then matches Lambert's
phase law to about 1e-6 of the full-phase flux (pixel-centre sampling: 1e-3); wholly lit
and visible pixels are exact, cut pixels are within about 1e-5 of a full-sun pixel's
value.

Other BRDFs (and HEALPix grids) use the plain path: the integrand is evaluated at the
centres of a grid refined ``supersample`` times per axis and summed onto the pixels
(``supersample=4`` brings a 75 x 30 grid to about 6e-5).

The Lambert kernel is compiled by numba on first use and cached on disk (``cache=True``);
it runs in parallel over times.
"""

from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from numba import njit, prange

from moonshine.constants import AU_KM, SOLAR_FLUX_1AU
from moonshine.grids import LatLonGrid


def flux_scale(d_sun_km, d_obs_km, radius_km, solar_flux=SOLAR_FLUX_1AU):
    """``F_sun(d_sun) R^2 / d_obs^2`` in W/m^2: the factor in front of the pixel integrals."""
    d_sun = np.asarray(d_sun_km, dtype=float)
    d_obs = np.asarray(d_obs_km, dtype=float)
    return solar_flux * (AU_KM / d_sun) ** 2 * (radius_km / d_obs) ** 2


def planet_matrix(
    sun_dir_bf,
    obs_dir_bf,
    d_sun_km,
    d_obs_km,
    grid,
    radius_km,
    brdf,
    supersample=1,
    solar_flux=SOLAR_FLUX_1AU,
    dtype=np.float64,
    method="auto",
    out=None,
):
    """Transfer matrix ``A`` (N, n_pix) of a disk-integrated body, W/m^2 per unit albedo.

    ``sun_dir_bf``, ``obs_dir_bf``: (N, 3) unit vectors from the body centre to the Sun and
    to the observer, in the body-fixed frame of ``grid``.  ``d_sun_km``, ``d_obs_km``:
    distances of the body centre from the Sun and the observer, (N,) or scalars.
    ``brdf``: a callable ``f(cos_i, cos_e, cos_g)`` (1/sr); a Lambert BRDF from
    :func:`moonshine.brdf.get_brdf` (it carries ``model == "lambert"``) selects the
    sub-pixel integral described in the module docstring.  ``method``: ``"auto"``,
    ``"exact"`` (Lambert, lat-lon grids only) or ``"sample"`` (the plain path: pixel
    centres of ``grid`` refined ``supersample`` times).  ``supersample`` only affects
    ``"sample"``.  ``out``: optional preallocated (N, n_pix) array to fill (e.g. a row
    chunk of a larger matrix).  ``y = A @ x`` is the irradiance at the observer, W/m^2.
    """
    s = _unit_rows(sun_dir_bf)
    o = _unit_rows(obs_dir_bf)
    if s.shape != o.shape:
        raise ValueError(f"sun and observer directions differ in shape: {s.shape}, {o.shape}")
    scale = np.broadcast_to(flux_scale(d_sun_km, d_obs_km, radius_km, solar_flux), (len(s),))
    is_lambert = getattr(brdf, "model", None) == "lambert"
    if method == "auto":
        method = "exact" if is_lambert and isinstance(grid, LatLonGrid) else "sample"
    if method == "exact":
        if not (is_lambert and isinstance(grid, LatLonGrid)):
            raise ValueError("method 'exact' needs a Lambert BRDF and a LatLonGrid")
        out = _output(out, (len(s), grid.n_pix), dtype)
        _lambert_kernel(s, o, np.ascontiguousarray(scale, dtype=float), *_cell_tables(grid), out)
        return out
    if method == "sample":
        out = _output(out, (len(s), grid.n_pix), dtype)
        return _sampled(s, o, scale, grid, brdf, supersample, out)
    raise ValueError(f"method: {method!r} is not one of auto, exact, sample")


def _output(out, shape, dtype):
    if out is None:
        return np.empty(shape, dtype=dtype)
    if out.shape != shape or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous array of shape {shape}, got {out.shape}")
    return out


def _unit_rows(v):
    v = np.atleast_2d(np.asarray(v, dtype=float))
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"directions must be (N, 3), got {v.shape}")
    return np.ascontiguousarray(v / np.linalg.norm(v, axis=1, keepdims=True))


# --- plain path: pixel-centre sampling of a refined grid ------------------------------


def _sampled(s, o, scale, grid, brdf, supersample, out, block=4_000_000):
    """Pixel-centre sampling of ``grid`` refined ``supersample`` times, ``block`` samples
    at a time (memory stays at a few times ``8 * block`` bytes)."""
    factor = int(supersample)
    if factor < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    fine, parent = (grid, None) if factor == 1 else grid.supersampled(factor)
    normals, omega = fine.normals, fine.solid_angle
    if parent is not None:  # summing fine pixels onto their parents is a sparse product
        coarsen = sp.csr_matrix(
            (np.ones(len(parent)), (parent, np.arange(len(parent)))),
            shape=(grid.n_pix, len(parent)),
        )
    rows = max(1, block // len(omega))
    for a in range(0, len(s), rows):
        b = min(a + rows, len(s))
        cos_i = s[a:b] @ normals.T
        cos_e = o[a:b] @ normals.T
        cos_g = np.sum(s[a:b] * o[a:b], axis=1)[:, None]
        f = brdf(cos_i, cos_e, cos_g)
        val = np.where((cos_i > 0) & (cos_e > 0), cos_i * cos_e * f, 0.0) * omega
        if parent is not None:
            val = (coarsen @ val.T).T
        out[a:b] = val * scale[a:b, None]
    return out


# --- exact Lambert path ---------------------------------------------------------------


@lru_cache(maxsize=8)
def _cell_tables(grid):
    """Per-pixel geometry for the Lambert kernel (all float64, C-contiguous)."""
    lat_e, lon_e = grid.lat_edges_rad, grid.lon_edges_rad
    r, c = np.divmod(np.arange(grid.n_pix), grid.n_lon)
    p1, p0 = lat_e[r], lat_e[r + 1]  # north and south edges
    l0, l1 = lon_e[c], lon_e[c + 1]
    lam, phi = 0.5 * (l0 + l1), 0.5 * (p0 + p1)
    cl, sl, cp, sp_ = np.cos(lam), np.sin(lam), np.cos(phi), np.sin(phi)
    zero = np.zeros_like(lam)
    # Derivatives of n(lon, lat) = (cp cl, cp sl, sp) at the centre (n_pp = -n).
    geom = np.stack(
        [
            cp * cl, cp * sl, sp_,  # n
            -cp * sl, cp * cl, zero,  # n_l
            -sp_ * cl, -sp_ * sl, cp,  # n_p
            -cp * cl, -cp * sl, zero,  # n_ll
            sp_ * sl, -sp_ * cl, zero,  # n_lp
        ],
        axis=1,
    )
    # Exact second moments M = integral of n n^T cos(lat) dlat dlon over the cell.
    dl = l1 - l0
    cc = 0.5 * dl + 0.25 * (np.sin(2 * l1) - np.sin(2 * l0))
    ss = 0.5 * dl - 0.25 * (np.sin(2 * l1) - np.sin(2 * l0))
    sc = 0.5 * (np.sin(l1) ** 2 - np.sin(l0) ** 2)
    c1 = np.sin(l1) - np.sin(l0)
    s1 = np.cos(l0) - np.cos(l1)
    ccc = (np.sin(p1) - np.sin(p1) ** 3 / 3) - (np.sin(p0) - np.sin(p0) ** 3 / 3)
    ssc = (np.sin(p1) ** 3 - np.sin(p0) ** 3) / 3
    scc = -(np.cos(p1) ** 3 - np.cos(p0) ** 3) / 3
    moments = np.stack([cc * ccc, ss * ccc, dl * ssc, 2 * sc * ccc, 2 * c1 * scc, 2 * s1 * scc], 1)
    # Largest chord from the centre to the cell (reached at a corner): |s.n - s.n_c| <= it.
    centre = geom[:, :3]
    chord = np.zeros(grid.n_pix)
    for la in (l0, l1):
        for pa in (p0, p1):
            corner = np.stack([np.cos(pa) * np.cos(la), np.cos(pa) * np.sin(la), np.sin(pa)], 1)
            chord = np.maximum(chord, np.linalg.norm(corner - centre, axis=1))
    half = np.stack([0.5 * dl, 0.5 * (p1 - p0), cp, sp_, chord * (1 + 1e-9) + 1e-15], 1)
    return (np.ascontiguousarray(geom), np.ascontiguousarray(moments) / np.pi,
            np.ascontiguousarray(half))


# error_model="numpy": no zero-division checks (no divisor here can vanish), ~12% faster.
@njit(cache=True, error_model="numpy")
def _clip(px, py, n, a, b, c, qx, qy):
    """Sutherland-Hodgman: the part of polygon (px, py)[:n] where a + b x + c y >= 0."""
    m = 0
    for k in range(n):
        k2 = k + 1 if k + 1 < n else 0
        x1, y1, x2, y2 = px[k], py[k], px[k2], py[k2]
        d1 = a + b * x1 + c * y1
        d2 = a + b * x2 + c * y2
        if d1 >= 0.0:
            qx[m] = x1
            qy[m] = y1
            m += 1
            if d2 < 0.0:
                t = d1 / (d1 - d2)
                qx[m] = x1 + t * (x2 - x1)
                qy[m] = y1 + t * (y2 - y1)
                m += 1
        elif d2 >= 0.0:
            t = d1 / (d1 - d2)
            qx[m] = x1 + t * (x2 - x1)
            qy[m] = y1 + t * (y2 - y1)
            m += 1
    return m


@njit(cache=True, error_model="numpy")
def _point(ku, kv, cp, sp, x, y):
    """Second-order expansions of cos_i * cos_e * cos(lat) at cell offset (x, y), radians.

    ``ku = (d.n, d.n_l, d.n_p, d.n_ll, d.n_lp)`` for the direction d; ``n_pp = -n``.
    """
    x2, xy, y2 = x * x, x * y, y * y
    u = ku[0] * (1.0 - 0.5 * y2) + ku[1] * x + ku[2] * y + 0.5 * ku[3] * x2 + ku[4] * xy
    v = kv[0] * (1.0 - 0.5 * y2) + kv[1] * x + kv[2] * y + 0.5 * kv[3] * x2 + kv[4] * xy
    return u * v * (cp * (1.0 - 0.5 * y2) - sp * y)


@njit(cache=True, error_model="numpy")
def _polygon_integral(px, py, n, ku, kv, cp, sp):
    total = 0.0
    x0, y0 = px[0], py[0]
    for k in range(1, n - 1):
        x1, y1, x2, y2 = px[k], py[k], px[k + 1], py[k + 1]
        area = 0.5 * abs((x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0))
        # Edge midpoints: exact for quadratics (Strang & Fix 1973, Table 4.1).
        acc = (_point(ku, kv, cp, sp, 0.5 * (x0 + x1), 0.5 * (y0 + y1))
               + _point(ku, kv, cp, sp, 0.5 * (x1 + x2), 0.5 * (y1 + y2))
               + _point(ku, kv, cp, sp, 0.5 * (x0 + x2), 0.5 * (y0 + y2))) / 3.0
        total += area * acc
    return total


@njit(cache=True, error_model="numpy")
def _coeffs(d, g, j):
    return (
        d[0] * g[j, 0] + d[1] * g[j, 1] + d[2] * g[j, 2],
        d[0] * g[j, 3] + d[1] * g[j, 4],
        d[0] * g[j, 6] + d[1] * g[j, 7] + d[2] * g[j, 8],
        d[0] * g[j, 9] + d[1] * g[j, 10],
        d[0] * g[j, 12] + d[1] * g[j, 13],
    )


@njit(cache=True, error_model="numpy")
def _corner_signs(k, hx, hy):
    """(all corners >= 0, all corners <= 0) of the linear part of an expansion."""
    pos, neg = True, True
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            val = k[0] + k[1] * sx * hx + k[2] * sy * hy
            pos = pos and val >= 0.0
            neg = neg and val <= 0.0
    return pos, neg


@njit(parallel=True, cache=True, error_model="numpy")
def _lambert_kernel(S, O, scale, geom, moments, half, out):
    n_t, n_pix = out.shape
    for t in prange(n_t):
        s, o = S[t], O[t]
        p = (s[0] * o[0], s[1] * o[1], s[2] * o[2],
             0.5 * (s[0] * o[1] + s[1] * o[0]),
             0.5 * (s[0] * o[2] + s[2] * o[0]),
             0.5 * (s[1] * o[2] + s[2] * o[1]))
        px, py = np.empty(8), np.empty(8)
        qx, qy = np.empty(8), np.empty(8)
        for j in range(n_pix):
            u = s[0] * geom[j, 0] + s[1] * geom[j, 1] + s[2] * geom[j, 2]
            v = o[0] * geom[j, 0] + o[1] * geom[j, 1] + o[2] * geom[j, 2]
            r = half[j, 4]
            if u <= -r or v <= -r:
                out[t, j] = 0.0
                continue
            full = (p[0] * moments[j, 0] + p[1] * moments[j, 1] + p[2] * moments[j, 2]
                    + p[3] * moments[j, 3] + p[4] * moments[j, 4] + p[5] * moments[j, 5])
            if u >= r and v >= r:
                out[t, j] = scale[t] * full
                continue
            hx, hy = half[j, 0], half[j, 1]
            ku = _coeffs(s, geom, j)
            kv = _coeffs(o, geom, j)
            u_pos, u_neg = _corner_signs(ku, hx, hy)
            v_pos, v_neg = _corner_signs(kv, hx, hy)
            if u_neg or v_neg:
                out[t, j] = 0.0
                continue
            if u_pos and v_pos:
                out[t, j] = scale[t] * full
                continue
            px[0], py[0], px[1], py[1] = -hx, -hy, hx, -hy
            px[2], py[2], px[3], py[3] = hx, hy, -hx, hy
            n = 4
            if not u_pos:
                n = _clip(px, py, n, ku[0], ku[1], ku[2], qx, qy)
                px[:n] = qx[:n]
                py[:n] = qy[:n]
            if not v_pos and n > 2:
                n = _clip(px, py, n, kv[0], kv[1], kv[2], qx, qy)
                px[:n] = qx[:n]
                py[:n] = qy[:n]
            val = 0.0
            if n > 2:
                val = _polygon_integral(px, py, n, ku, kv, half[j, 2], half[j, 3]) / np.pi
            out[t, j] = scale[t] * max(val, 0.0)
