"""Geometry of the Sun, Earth, Moon and Mars from the JPL DE421 ephemeris.

Everything here is offline: the ephemeris and the Earth-orientation tables come
from the installed ``skyfield-data`` and ``skyfield`` packages, and nothing is
ever downloaded.  Positions are in km, GCRS axes (which agree with the ICRS axes
to 0.02"), geocentric, and *astrometric*: each body is placed where it was when
the light that reaches the Earth's centre at ``t`` left it (Mars is up to 20
light-minutes away and turns 350.9 degrees a day).

Speed.  Skyfield's ``observer.at(t).observe(body).apparent().altaz()`` spends
almost all of its time in the IAU 2000A nutation series.  Here the
celestial-to-intermediate matrix ``C`` of Skyfield (precession-nutation, smooth
over days: its shortest nutation term of note, 0.23" at 13.66 days, bends less
than 0.001" between samples) is computed on a 6-hour grid and interpolated, and
the Earth rotation angle, which carries the fast daily turn, is evaluated
exactly at every time (IERS Conventions 2010, eq. 5.15).
"""

import importlib.util
import warnings
from functools import lru_cache
from pathlib import Path

import numpy as np

from .constants import C_KM_S, DAY_S

J2000 = 2451545.0

#: Named observing sites: (north latitude deg, east longitude deg, elevation m).
SITES = {
    "boston": (42.3601, -71.0589, 0.0),
    # Boyden Observatory, Bloemfontein, South Africa.
    "boyden": (-29.0389, 26.4056, 1387.0),
    # Le Houga Observatory (Pic du Midi's observing station), Gers, France: the village's
    # 43 46' 34" N, 0 10' 46" W, 148 m (the station's own position was not found).
    "le-houga": (43.7761, -0.1794, 148.0),
    "mauna-loa": (19.540, -155.573, 3397.0),
}


class EphemerisError(ValueError):
    """The ephemeris files are missing or a time lies outside their span."""


def _data_dir():
    spec = importlib.util.find_spec("skyfield_data")
    if spec is None or not spec.submodule_search_locations:
        raise EphemerisError(
            "the DE421 ephemeris is missing: install it with `pip install skyfield-data`"
        )
    return Path(list(spec.submodule_search_locations)[0]) / "data"


@lru_cache(maxsize=1)
def load_kernel():
    """The DE421 kernel (covers 1899-07-29 to 2053-10-09) from skyfield-data."""
    from skyfield.api import load_file

    path = _data_dir() / "de421.bsp"
    if not path.exists():
        raise EphemerisError(f"{path} is missing: reinstall with `pip install skyfield-data`")
    return load_file(str(path))


@lru_cache(maxsize=1)
def timescale():
    """A Skyfield timescale from the Delta-T and leap-second tables bundled in skyfield.

    ``builtin=True`` never reads skyfield-data's ``finals2000A.all`` (whose
    "expired" warning is about predictions of future polar motion, which this
    package does not use: polar motion is below 0.5", far under any limit here).
    """
    from skyfield.api import load

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return load.timescale(builtin=True)


def utc_offsets(epoch, seconds):
    """Skyfield times ``seconds`` (array) after ``epoch`` (an aware UTC datetime), added to
    the UTC seconds field as Skyfield's ``Timescale.utc`` does (a step over a leap second
    is one UTC second)."""
    return timescale().utc(epoch.year, epoch.month, epoch.day, epoch.hour, epoch.minute,
                           epoch.second + epoch.microsecond * 1e-6 + np.asarray(seconds))


def earth_rotation_angle(jd_ut1):
    """Earth rotation angle in radians (IERS Conventions 2010, eq. 5.15)."""
    du = np.asarray(jd_ut1) - J2000
    frac = np.mod(du, 1.0) + np.mod(0.7790572732640 + 0.00273781191135448 * du, 1.0)
    return 2.0 * np.pi * np.mod(frac, 1.0)


def _rot_z(angle):
    """Passive rotation matrices about z, shape ``(..., 3, 3)``."""
    c, s = np.cos(angle), np.sin(angle)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, s, z], -1), np.stack([-s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


def _rot_x(angle):
    """Passive rotation matrices about x, shape ``(..., 3, 3)``."""
    c, s = np.cos(angle), np.sin(angle)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, s], -1),
                     np.stack([z, -s, c], -1)], -2)


def earth_rotation(t, sample_days=0.25):
    """ITRS -> GCRS rotation matrices ``(N, 3, 3)`` for Skyfield times ``t``.

    ``GCRS = R @ ITRS``.  Polar motion is neglected (< 0.5").  The matrix ``C``
    (GCRS -> CIRS) is interpolated from samples every ``sample_days``; the Earth
    rotation angle is exact at every time.
    """
    ts = timescale()
    tt = np.atleast_1d(t.tt)
    grid = np.arange(tt.min() - sample_days, tt.max() + 2 * sample_days, sample_days)
    C = np.asarray(ts.tt_jd(grid).C)  # (3, 3, n_grid)
    Ct = np.empty((len(tt), 3, 3))
    for i in range(3):
        for j in range(3):
            Ct[:, i, j] = np.interp(tt, grid, C[i, j])
    # GCRS -> ITRS is rot_z(ERA) @ C (passive); its transpose maps ITRS -> GCRS.
    itrs_from_gcrs = _rot_z(earth_rotation_angle(np.atleast_1d(t.ut1))) @ Ct
    return np.swapaxes(itrs_from_gcrs, -1, -2)


def iau_rotation(alpha0_deg, delta0_deg, w_deg):
    """Body-fixed -> ICRF rotation matrices from IAU pole and prime meridian angles.

    The ICRF -> body-fixed transform is ``R3(W) R1(90 - delta0) R3(90 + alpha0)``
    (Archinal et al. 2011, Celest. Mech. Dyn. Astr. 109, 101, Fig. 1); the
    returned matrices are its transpose, shape ``(N, 3, 3)``.
    """
    a, d, w = (np.radians(np.asarray(v, float)) for v in (alpha0_deg, delta0_deg, w_deg))
    m = _rot_z(w) @ _rot_x(np.pi / 2 - d) @ _rot_z(np.pi / 2 + a)
    return np.swapaxes(m, -1, -2)


def _sind(x):
    return np.sin(np.radians(x))


def _cosd(x):
    return np.cos(np.radians(x))


def moon_orientation(jd_tdb):
    """IAU 2009 lunar pole and prime meridian ``(alpha0, delta0, W)`` in degrees.

    Archinal et al. 2011 (the WGCCRE 2009 report), Table 2; about 150 m accurate.
    """
    d = np.asarray(jd_tdb, float) - J2000
    T = d / 36525.0
    E = {
        1: 125.045 - 0.0529921 * d, 2: 250.089 - 0.1059842 * d, 3: 260.008 + 13.0120009 * d,
        4: 176.625 + 13.3407154 * d, 5: 357.529 + 0.9856003 * d, 6: 311.589 + 26.4057084 * d,
        7: 134.963 + 13.0649930 * d, 8: 276.617 + 0.3287146 * d, 9: 34.226 + 1.7484877 * d,
        10: 15.134 - 0.1589763 * d, 11: 119.743 + 0.0036096 * d, 12: 239.961 + 0.1643573 * d,
        13: 25.053 + 12.9590088 * d,
    }
    s = {k: _sind(v) for k, v in E.items()}
    c = {k: _cosd(v) for k, v in E.items()}
    alpha0 = (269.9949 + 0.0031 * T - 3.8787 * s[1] - 0.1204 * s[2] + 0.0700 * s[3]
              - 0.0172 * s[4] + 0.0072 * s[6] - 0.0052 * s[10] + 0.0043 * s[13])
    delta0 = (66.5392 + 0.0130 * T + 1.5419 * c[1] + 0.0239 * c[2] - 0.0278 * c[3]
              + 0.0068 * c[4] - 0.0029 * c[6] + 0.0009 * c[7] + 0.0008 * c[10] - 0.0009 * c[13])
    W = (38.3213 + 13.17635815 * d - 1.4e-12 * d**2 + 3.5610 * s[1] + 0.1208 * s[2]
         - 0.0642 * s[3] + 0.0158 * s[4] + 0.0252 * s[5] - 0.0066 * s[6] - 0.0047 * s[7]
         - 0.0046 * s[8] + 0.0028 * s[9] + 0.0052 * s[10] + 0.0040 * s[11] + 0.0019 * s[12]
         - 0.0044 * s[13])
    return alpha0, delta0, W


def mars_orientation(jd_tdb):
    """IAU 2015 Mars pole and prime meridian ``(alpha0, delta0, W)`` in degrees.

    Archinal et al. 2018 (the WGCCRE 2015 report), Table 2.
    """
    d = np.asarray(jd_tdb, float) - J2000
    T = d / 36525.0
    alpha0 = (317.269202 - 0.10927547 * T
              + 0.000068 * _sind(198.991226 + 19139.4819985 * T)
              + 0.000238 * _sind(226.292679 + 38280.8511281 * T)
              + 0.000052 * _sind(249.663391 + 57420.7251593 * T)
              + 0.000009 * _sind(266.183510 + 76560.6367950 * T)
              + 0.419057 * _sind(79.398797 + 0.5042615 * T))
    delta0 = (54.432516 - 0.05827105 * T
              + 0.000051 * _cosd(122.433576 + 19139.9407476 * T)
              + 0.000141 * _cosd(43.058401 + 38280.8753272 * T)
              + 0.000031 * _cosd(57.663379 + 57420.7517205 * T)
              + 0.000005 * _cosd(79.476401 + 76560.6495004 * T)
              + 1.591274 * _cosd(166.325722 + 0.5042615 * T))
    W = (176.049863 + 350.891982443297 * d
         + 0.000145 * _sind(129.071773 + 19140.0328244 * T)
         + 0.000157 * _sind(36.352167 + 38281.0473591 * T)
         + 0.000040 * _sind(56.668646 + 57420.9295360 * T)
         + 0.000001 * _sind(67.364003 + 76560.2552215 * T)
         + 0.000001 * _sind(104.792680 + 95700.4387578 * T)
         + 0.584542 * _sind(95.391654 + 0.5042615 * T))
    return alpha0, delta0, W


def site_itrs_km(lat_deg, lon_deg, elevation_m):
    """ITRS position of a site on the WGS84 ellipsoid, km, shape ``(3,)``."""
    from skyfield.api import wgs84

    return np.asarray(wgs84.latlon(lat_deg, lon_deg, elevation_m).itrs_xyz.km)


def local_up_north(lat_deg, lon_deg):
    """ITRS unit vectors of the geodetic zenith and north at a site, ``(3,)`` each."""
    la, lo = np.radians(lat_deg), np.radians(lon_deg)
    up = np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])
    north = np.array([-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)])
    return up, north


def aberrate(direction, velocity_km_s):
    """Apparent directions from geometric unit vectors (first-order aberration).

    ``u' = u + v/c - (u . v/c) u``, renormalized (Explanatory Supplement, 3.25),
    for an observer moving with ``velocity_km_s`` (..., 3).
    """
    beta = np.asarray(velocity_km_s) / C_KM_S
    u = direction + beta - np.sum(direction * beta, -1, keepdims=True) * direction
    return u / np.linalg.norm(u, axis=-1, keepdims=True)


def alt_az(vec_gcrs, earth_rot, lat_deg, lon_deg):
    """Altitude and azimuth (degrees, azimuth east of north) of GCRS vectors at a site."""
    up, north = local_up_north(lat_deg, lon_deg)
    east = np.cross(north, up)
    v = np.einsum("nji,nj->ni", earth_rot, vec_gcrs)  # GCRS -> ITRS
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    alt = np.degrees(np.arcsin(np.clip(v @ up, -1, 1)))
    az = np.degrees(np.arctan2(v @ east, v @ north)) % 360.0
    return alt, az


def phase_angle_deg(body_km, sun_km, observer_km):
    """Angle Sun-body-observer in degrees (all positions in one frame, km)."""
    a = sun_km - body_km
    b = observer_km - body_km
    cosg = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cosg, -1, 1)))


def _body_states(t):
    """Positions (km), light-times (days) and Earth velocity (km/s) at Skyfield times ``t``."""
    eph = load_kernel()
    earth = eph["earth"]
    bodies = {"sun": eph["sun"], "moon": eph["moon"], "mars": eph["mars barycenter"]}
    ts = timescale()
    out = {}
    for name, body in bodies.items():
        astro = earth.at(t).observe(body)
        out[f"{name}_km"] = np.asarray(astro.position.km).T
        out[f"lt_{name}"] = np.asarray(astro.light_time)
    # Where the Sun was, seen from Moon and Mars at the time their light left them.
    for name in ("moon", "mars"):
        t_emit = ts.tdb_jd(t.tdb - out[f"lt_{name}"])
        out[f"sun_from_{name}_km"] = np.asarray(
            (bodies["sun"] - bodies[name]).at(t_emit).position.km).T
    out["earth_vel_km_s"] = np.asarray(earth.at(t).velocity.km_per_s).T
    return out


#: Spacing of the knots through which body states are splined, days.  The fastest
#: geocentric motion is the Moon's (27.3 d, plus 14 d perturbations of ~4,000 km):
#: a cubic spline through hourly knots is good to ~1e-5 km.
KNOT_DAYS = 1.0 / 24.0


def body_states(t):
    """Body states at every time of ``t``, splined through hourly knots when that is cheaper.

    The Chebyshev evaluations of the kernel dominate the cost; a year at 3-minute
    steps needs 20 times fewer of them through knots.
    """
    from scipy.interpolate import CubicSpline

    tdb = np.atleast_1d(t.tdb)
    knots = np.arange(tdb.min() - 2 * KNOT_DAYS, tdb.max() + 3 * KNOT_DAYS, KNOT_DAYS)
    if len(knots) >= len(tdb):
        return _body_states(t)
    states = _body_states(timescale().tdb_jd(knots))
    return {k: CubicSpline(knots, v, axis=0)(tdb) for k, v in states.items()}


def compute(times, site, target="moon", chunk=20000, progress=None, states=None):
    """Ephemeris arrays for Skyfield ``times`` seen from ``site``.

    ``site`` is ``None`` for the geocentre or ``(lat_deg, lon_deg, elevation_m)``.
    Returns a dict of the datasets named in DESIGN.md (positions in km, GCRS axes,
    geocentric; rotations body-fixed -> GCRS; angles in degrees).  The observer's
    altitudes use apparent directions (annual and diurnal aberration) without
    refraction, as Skyfield's ``altaz()`` does when given no weather.  ``states``: the
    :func:`body_states` of ``times``, to share them between several sites.
    """
    st = body_states(times) if states is None else states
    n = len(st["sun_km"])
    out = {k: st[k] for k in ("sun_km", "moon_km", "mars_km", "sun_from_moon_km",
                              "sun_from_mars_km")}
    tdb = np.atleast_1d(times.tdb)
    out["moon_rot"] = iau_rotation(*moon_orientation(tdb - st["lt_moon"]))
    out["mars_rot"] = iau_rotation(*mars_orientation(tdb - st["lt_mars"]))
    out["earth_rot"] = R = np.empty((n, 3, 3))
    for lo in range(0, n, chunk):
        R[lo:lo + chunk] = earth_rotation(times[lo:lo + chunk])
        if progress:
            progress(min(chunk, n - lo))
    tgt = out[f"{target}_km"]
    out["light_time_s"] = st[f"lt_{target}"] * DAY_S
    obs = np.zeros_like(tgt) if site is None else np.einsum("nij,j->ni", R, site_itrs_km(*site))
    out["observer_km"] = obs
    # Phase at the Earth's centre (the almanac convention for illuminated fraction).
    sun_from_target = out[f"sun_from_{target}_km"]
    cos_phase = -np.sum(sun_from_target * tgt, -1) / (
        np.linalg.norm(sun_from_target, axis=-1) * np.linalg.norm(tgt, axis=-1))
    out["illuminated_fraction"] = 0.5 * (1.0 + cos_phase)
    out["phase_angle_deg"] = phase_angle_deg(tgt, tgt + sun_from_target, obs)
    for k in ("target_alt_deg", "target_az_deg", "sun_alt_deg"):
        out[k] = np.full(n, np.nan)
    if site is not None:
        # Observer velocity: Earth's barycentric velocity plus the site's diurnal motion.
        omega = 7.292115e-5  # rad/s, IERS Conventions 2010, Table 1.1
        v_site = np.cross(np.array([0.0, 0.0, omega]), site_itrs_km(*site))
        v = st["earth_vel_km_s"] + np.einsum("nij,j->ni", R, v_site)
        for vec, key in ((tgt - obs, "target"), (out["sun_km"] - obs, "sun")):
            u = aberrate(vec / np.linalg.norm(vec, axis=-1, keepdims=True), v)
            alt, az = alt_az(u, R, site[0], site[1])
            out[f"{key}_alt_deg"] = alt
            if key == "target":
                out["target_az_deg"] = az
    return out


def utc_strings(t):
    """ISO 8601 UTC strings with a ``Z`` suffix, to the second."""
    return np.asarray(t.utc_strftime("%Y-%m-%dT%H:%M:%SZ"))
