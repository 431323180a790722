"""Ephemeris checks against numbers from outside moonshine (VALIDATION.md)."""

from datetime import datetime, timezone

import numpy as np
import pytest

from moonshine import ephemeris as E

OBLIQUITY_J2000 = np.radians(23.4392911)  # IAU 1980 mean obliquity at J2000.0

# USNO Astronomical Applications, "Phases of the Moon", 2010 (UT).
USNO_2010 = {
    "new": ["01-15 07:11", "02-14 02:51", "03-15 21:01", "04-14 12:29", "05-14 01:04",
            "06-12 11:15"],
    "first": ["01-23 10:53", "02-22 00:42", "03-23 11:00", "04-21 18:20", "05-20 23:43",
              "06-19 04:29"],
    "full": ["01-30 06:18", "02-28 16:38", "03-30 02:25", "04-28 12:18", "05-27 23:07",
             "06-26 11:30"],
    "last": ["01-07 10:39", "02-05 23:48", "03-07 15:42", "04-06 09:37", "05-06 04:15",
             "06-04 22:13"],
}
PHASE_DEG = {"new": 0.0, "first": 90.0, "full": 180.0, "last": 270.0}


def _ecliptic_longitude(v):
    """Longitude on the J2000 ecliptic (a common precession offset cancels in Moon - Sun)."""
    y = np.cos(OBLIQUITY_J2000) * v[:, 1] + np.sin(OBLIQUITY_J2000) * v[:, 2]
    return np.degrees(np.arctan2(y, v[:, 0])) % 360.0


@pytest.fixture(scope="module")
def half_year():
    ts = E.timescale()
    minutes = np.arange(0, 182 * 1440, 10)
    t = ts.utc(2010, 1, 1, 0, minutes)
    st = E.body_states(t)
    # Apparent directions seen from the geocentre: aberration by the Earth's velocity.
    def apparent(v):
        return E.aberrate(v / np.linalg.norm(v, axis=1, keepdims=True), st["earth_vel_km_s"])
    elong = (_ecliptic_longitude(apparent(st["moon_km"]))
             - _ecliptic_longitude(apparent(st["sun_km"]))) % 360.0
    return minutes, elong


@pytest.mark.parametrize("phase", list(USNO_2010))
def test_phase_instants_match_usno(half_year, phase):
    minutes, elong = half_year
    d = (elong - PHASE_DEG[phase] + 180.0) % 360.0 - 180.0
    i = np.flatnonzero((d[:-1] < 0) & (d[1:] >= 0))
    crossings = minutes[i] + (minutes[i + 1] - minutes[i]) * (-d[i]) / (d[i + 1] - d[i])
    epoch = datetime(2010, 1, 1, tzinfo=timezone.utc)
    for stamp in USNO_2010[phase]:
        when = datetime.strptime(f"2010-{stamp}", "%Y-%m-%d %H:%M").replace(tzinfo=timezone.utc)
        m = (when - epoch).total_seconds() / 60.0
        assert np.min(np.abs(crossings - m)) < 2.0, (phase, stamp)


def test_topocentric_altitudes_match_astropy(astropy_de421):
    import astropy.units as u
    from astropy.coordinates import AltAz, EarthLocation, get_body
    from astropy.time import Time

    rng = np.random.default_rng(42)
    jd_utc = 2455197.5 + rng.uniform(0, 365, 50)  # 2010
    t_astropy = Time(jd_utc, format="jd", scale="utc")
    ts = E.timescale()
    t = ts.from_astropy(t_astropy)
    lat, lon, h = E.SITES["boston"]
    out = E.compute(t, (lat, lon, h))
    loc = EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, h * u.m)
    frame = AltAz(obstime=t_astropy, location=loc)  # pressure 0: no refraction
    moon = get_body("moon", t_astropy, loc).transform_to(frame)
    sun = get_body("sun", t_astropy, loc).transform_to(frame)
    # Agreement is 0.6" (1.7e-4 deg); 3.6" catches a flipped aberration (36") or UTC
    # taken for UT1 (up to 0.9 s of the Earth's turn, 14").
    assert np.max(np.abs(moon.alt.deg - out["target_alt_deg"])) < 1e-3
    assert np.max(np.abs(sun.alt.deg - out["sun_alt_deg"])) < 1e-3
    # Azimuth east of north (a mirrored east axis would give 360 - az).
    d_az = (moon.az.deg - out["target_az_deg"] + 180.0) % 360.0 - 180.0
    assert np.max(np.abs(d_az * np.cos(moon.alt.rad))) < 1e-3


def test_sun_altitude_from_a_site_matches_skyfield_apparent():
    """The Sun's apparent altitude from Boston against Skyfield's own topocentric
    ``observe().apparent().altaz()`` (its relativistic aberration, for the site's full
    velocity), 200 instants of 2010: they agree to 0.0007"; the diurnal part of the
    site's velocity reversed would move it by up to 0.36"."""
    from skyfield.api import wgs84

    t = E.timescale().tt_jd(2455197.5 + np.random.default_rng(42).uniform(0, 365, 200))
    lat, lon, h = E.SITES["boston"]
    out = E.compute(t, (lat, lon, h))
    k = E.load_kernel()
    alt, _, _ = (k["earth"] + wgs84.latlon(lat, lon, elevation_m=h)).at(t).observe(
        k["sun"]).apparent().altaz()
    assert np.max(np.abs(alt.degrees - out["sun_alt_deg"])) < 0.01 / 3600


@pytest.mark.filterwarnings("ignore:Tried to get polar motions")
@pytest.mark.parametrize("site", ["boyden", "le-houga"])
def test_mars_altitudes_at_the_1963_65_sites_match_astropy(astropy_de421, site):
    """Mars (light-time, aberration) from the sites of the 1963-65 photometry, against
    astropy's AltAz at the same coordinates, 40 random instants of 1963-1965.  They agree
    to 4.5": astropy has no polar motion before its IERS table (it warns and uses a
    50-year mean) and the two take UT1 from different tables; 10" still catches a
    flipped aberration (up to 41") or Mars placed without light-time (tens of ")."""
    import astropy.units as u
    from astropy.coordinates import AltAz, EarthLocation, get_body
    from astropy.time import Time

    rng = np.random.default_rng(7)
    t_astropy = Time(2438030.5 + rng.uniform(0, 3 * 365, 40), format="jd", scale="utc")
    lat, lon, h = E.SITES[site]
    out = E.compute(E.timescale().from_astropy(t_astropy), (lat, lon, h), target="mars")
    loc = EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, h * u.m)
    mars = get_body("mars", t_astropy, loc).transform_to(AltAz(obstime=t_astropy,
                                                               location=loc))
    assert np.max(np.abs(mars.alt.deg - out["target_alt_deg"])) < 10 / 3600


def test_aberration_of_a_direction_across_the_motion_is_v_over_c():
    """Bradley's aberration: at right angles to the velocity a direction turns by
    arctan(v/c) toward it (20.49" for the Earth's 29.78 km/s); along it, not at all."""
    v = np.array([0.0, 29.78, 0.0])
    across = E.aberrate(np.array([1.0, 0.0, 0.0]), v)
    angle = np.degrees(np.arctan2(across[1], across[0])) * 3600.0
    assert angle == pytest.approx(np.degrees(np.arctan(29.78 / 299792.458)) * 3600.0, abs=1e-6)
    assert angle == pytest.approx(20.49, abs=0.01)
    np.testing.assert_allclose(E.aberrate(np.array([0.0, 1.0, 0.0]), v), [0.0, 1.0, 0.0])


def test_moon_distance_matches_astropy(astropy_de421):
    from astropy.coordinates import get_body
    from astropy.time import Time

    t_astropy = Time(2455197.5 + np.linspace(0, 365, 40), format="jd", scale="utc")
    out = E.compute(E.timescale().from_astropy(t_astropy), None)
    d_astropy = get_body("moon", t_astropy).distance.to_value("km")
    assert np.max(np.abs(np.linalg.norm(out["moon_km"], axis=1) - d_astropy)) < 1.0


def _sub_observer_lon_lat(u, alpha0, delta0, w):
    """Sub-observer east longitude and latitude (deg) by spherical trig (IAU node convention).

    The node of the body's equator on the ICRF equator lies at right ascension
    alpha0 + 90 deg; the prime meridian is W degrees east of it along the body's
    equator (Archinal et al. 2011, Fig. 1).
    """
    a, d = np.radians(alpha0), np.radians(delta0)
    pole = np.stack([np.cos(d) * np.cos(a), np.cos(d) * np.sin(a), np.sin(d)], -1)
    node = np.stack([-np.sin(a), np.cos(a), np.zeros_like(a)], -1)
    third = np.cross(pole, node)
    theta = np.degrees(np.arctan2(np.sum(u * third, -1), np.sum(u * node, -1)))
    lat = np.degrees(np.arcsin(np.sum(u * pole, -1)))
    return (theta - w) % 360.0, lat


def _formula_angles_mars(jd_tdb):
    """VALIDATION.md's IAU 2015 Mars model, leading terms written out independently."""
    d = jd_tdb - 2451545.0
    T = d / 36525.0
    s = lambda x: np.sin(np.radians(x))
    c = lambda x: np.cos(np.radians(x))
    alpha0 = (317.269202 - 0.10927547 * T + 0.000068 * s(198.991226 + 19139.4819985 * T)
              + 0.000238 * s(226.292679 + 38280.8511281 * T)
              + 0.000052 * s(249.663391 + 57420.7251593 * T)
              + 0.000009 * s(266.183510 + 76560.6367950 * T)
              + 0.419057 * s(79.398797 + 0.5042615 * T))
    delta0 = (54.432516 - 0.05827105 * T + 0.000051 * c(122.433576 + 19139.9407476 * T)
              + 0.000141 * c(43.058401 + 38280.8753272 * T)
              + 0.000031 * c(57.663379 + 57420.7517205 * T)
              + 0.000005 * c(79.476401 + 76560.6495004 * T)
              + 1.591274 * c(166.325722 + 0.5042615 * T))
    W = (176.049863 + 350.891982443297 * d + 0.000145 * s(129.071773 + 19140.0328244 * T)
         + 0.000157 * s(36.352167 + 38281.0473591 * T)
         + 0.000040 * s(56.668646 + 57420.9295360 * T)
         + 0.000001 * s(67.364003 + 76560.2552215 * T)
         + 0.000001 * s(104.792680 + 95700.4387578 * T)
         + 0.584542 * s(95.391654 + 0.5042615 * T))
    return alpha0, delta0, W


def test_mars_sub_earth_longitude_matches_rotation_formula():
    ts = E.timescale()
    t = ts.utc(2010, 1, 29, np.arange(0, 48, 0.5))  # around the 2010 opposition
    out = E.compute(t, None, target="mars")
    to_earth = -out["mars_km"] / np.linalg.norm(out["mars_km"], axis=1, keepdims=True)
    bf = np.einsum("nji,nj->ni", out["mars_rot"], to_earth)
    lon_code = np.degrees(np.arctan2(bf[:, 1], bf[:, 0])) % 360
    jd_emit = t.tdb - out["light_time_s"] / 86400.0
    lon_ref, lat_ref = _sub_observer_lon_lat(to_earth, *_formula_angles_mars(jd_emit))
    assert np.max(np.abs((lon_code - lon_ref + 180) % 360 - 180)) < 1e-6
    assert np.max(np.abs(np.degrees(np.arcsin(bf[:, 2])) - lat_ref)) < 1e-6
    # Light-time matters: Mars turns 350.89 deg/day, about 1.4 deg in the ~4.6 min of 2010-01-29.
    lon_no_lt, _ = _sub_observer_lon_lat(to_earth, *_formula_angles_mars(t.tdb))
    shift = np.median(np.abs((lon_no_lt - lon_code + 180) % 360 - 180))
    assert shift > 1.0 and shift < 2.0


def _formula_angles_moon(jd_tdb):
    """VALIDATION.md's IAU 2009 Moon model (Archinal et al. 2011, Table 2), written out."""
    d = jd_tdb - 2451545.0
    T = d / 36525.0
    s = lambda x: np.sin(np.radians(x))
    c = lambda x: np.cos(np.radians(x))
    E1, E2, E3 = 125.045 - 0.0529921 * d, 250.089 - 0.1059842 * d, 260.008 + 13.0120009 * d
    E4, E5, E6 = 176.625 + 13.3407154 * d, 357.529 + 0.9856003 * d, 311.589 + 26.4057084 * d
    E7, E8, E9 = 134.963 + 13.0649930 * d, 276.617 + 0.3287146 * d, 34.226 + 1.7484877 * d
    E10, E11, E12 = 15.134 - 0.1589763 * d, 119.743 + 0.0036096 * d, 239.961 + 0.1643573 * d
    E13 = 25.053 + 12.9590088 * d
    alpha0 = (269.9949 + 0.0031 * T - 3.8787 * s(E1) - 0.1204 * s(E2) + 0.0700 * s(E3)
              - 0.0172 * s(E4) + 0.0072 * s(E6) - 0.0052 * s(E10) + 0.0043 * s(E13))
    delta0 = (66.5392 + 0.0130 * T + 1.5419 * c(E1) + 0.0239 * c(E2) - 0.0278 * c(E3)
              + 0.0068 * c(E4) - 0.0029 * c(E6) + 0.0009 * c(E7) + 0.0008 * c(E10)
              - 0.0009 * c(E13))
    W = (38.3213 + 13.17635815 * d - 1.4e-12 * d**2 + 3.5610 * s(E1) + 0.1208 * s(E2)
         - 0.0642 * s(E3) + 0.0158 * s(E4) + 0.0252 * s(E5) - 0.0066 * s(E6) - 0.0047 * s(E7)
         - 0.0046 * s(E8) + 0.0028 * s(E9) + 0.0052 * s(E10) + 0.0040 * s(E11)
         + 0.0019 * s(E12) - 0.0044 * s(E13))
    return alpha0, delta0, W


@pytest.mark.filterwarnings("ignore:ERFA function")  # UTC before 1960: TDB - TT needs UT
def test_moon_sub_earth_point_matches_rotation_formula():
    """The sub-Earth longitude and latitude from ``moon_rot`` against the IAU 2009 formula
    written out above, 40 dates 1900-2050, evaluated at d = TDB (from astropy's time
    scales, not Skyfield's) minus the light-time |moon_km| / c.  Measured 6e-9 deg; the
    limit 1e-7 deg catches the 0.0040 sin E11 term's sign (>= 4.6e-4 deg), W without the
    light-time (2e-4 deg), TT for TDB (up to 2.5e-7 deg) and UTC for TDB (0.01 deg)."""
    from astropy.time import Time

    rng = np.random.default_rng(11)
    t_astropy = Time(np.sort(2415020.5 + rng.uniform(0.0, 150 * 365.25, 40)), format="jd",
                     scale="tt")
    ts = E.timescale()
    # One date at a time: compute's Earth-rotation grid would span the whole 150 years.
    out = [E.compute(ts.from_astropy(t_astropy[i:i + 1]), None) for i in range(40)]
    moon_km = np.concatenate([o["moon_km"] for o in out])
    dist = np.linalg.norm(moon_km, axis=1)
    to_earth = -moon_km / dist[:, None]
    bf = np.einsum("nji,nj->ni", np.concatenate([o["moon_rot"] for o in out]), to_earth)
    lon_code = np.degrees(np.arctan2(bf[:, 1], bf[:, 0]))
    lat_code = np.degrees(np.arcsin(bf[:, 2]))
    tdb = t_astropy.tdb
    jd_emit = (tdb.jd1 - 2451545.0) + tdb.jd2 - dist / 299792.458 / 86400.0 + 2451545.0
    lon_ref, lat_ref = _sub_observer_lon_lat(to_earth, *_formula_angles_moon(jd_emit))
    assert np.max(np.abs((lon_code - lon_ref + 180) % 360 - 180)) < 1e-7
    assert np.max(np.abs(lat_code - lat_ref)) < 1e-7
    assert np.ptp(lat_ref) > 10.0  # the dates sample the latitude libration


def test_mars_oppositions_and_distances():
    """Mars oppositions 1963 Feb 4, 1965 Mar 9, 2010 Jan 29, about 0.67 AU away
    (VALIDATION.md): the apparent geocentric ecliptic longitudes of Mars and the Sun differ
    by 180 deg within a day of noon on the date, with Mars 0.66-0.68 AU away then.
    Measured 11:57, 12:29, 19:43 UT at 0.671, 0.669, 0.664 AU."""
    ts = E.timescale()
    hours = np.arange(-5 * 24, 5 * 24 + 1, 1.0)
    for year, month, day in ((1963, 2, 4), (1965, 3, 9), (2010, 1, 29)):
        st = E.body_states(ts.utc(year, month, day, 12 + hours))

        def apparent(v, st=st):
            return E.aberrate(v / np.linalg.norm(v, axis=1, keepdims=True),
                              st["earth_vel_km_s"])

        lon_diff = (_ecliptic_longitude(apparent(st["mars_km"]))
                    - _ecliptic_longitude(apparent(st["sun_km"]))) % 360.0 - 180.0
        # One crossing of 180 deg in the ten days (it falls: Mars is retrograde then).
        (i,) = np.flatnonzero(np.sign(lon_diff[:-1]) != np.sign(lon_diff[1:]))
        when = hours[i] - lon_diff[i] / (lon_diff[i + 1] - lon_diff[i])
        assert abs(when) < 24.0, (year, when)
        km = np.interp(when, hours, np.linalg.norm(st["mars_km"], axis=1))
        assert 0.66 < km / 149_597_870.7 < 0.68, (year, km)  # IAU 2012 astronomical unit


def test_moon_librations_within_published_bounds():
    """Optical librations: about +-7.9 deg in longitude and +-6.7 deg in latitude."""
    ts = E.timescale()
    t = ts.utc(2010, 1, np.arange(1, 400, 0.25))
    lon, lat = _sub_earth_lon_lat(E.compute(t, None))
    assert 6.5 < np.max(np.abs(lon)) < 8.2
    assert 6.0 < np.max(np.abs(lat)) < 7.0


def _sub_earth_lon_lat(out):
    to_earth = -out["moon_km"] / np.linalg.norm(out["moon_km"], axis=1, keepdims=True)
    bf = np.einsum("nji,nj->ni", out["moon_rot"], to_earth)
    return np.degrees(np.arctan2(bf[:, 1], bf[:, 0])), np.degrees(np.arcsin(bf[:, 2]))


def test_moon_librations_match_astronomy_engine_and_meeus():
    """The sub-Earth point against astronomy-engine's ``Libration`` (its own lunar theory
    and Meeus's physical libration, not the IAU model) over 400 days: measured 0.008 deg
    in longitude, 0.028 in latitude (the two models' mean-Earth frames differ by ~0.02);
    and Meeus, Astronomical Algorithms, Example 53.a, 1992-04-12 0h TD: l = -1.23,
    b = +4.20 deg."""
    import astronomy

    ts = E.timescale()
    t = ts.utc(2010, 1, np.arange(1.0, 400.0, 2.7))
    lon, lat = _sub_earth_lon_lat(E.compute(t, None))
    ref = [astronomy.Libration(astronomy.Time.FromTerrestrialTime(tt - 2451545.0))
           for tt in t.tt]
    dlon = (lon - np.array([r.elon for r in ref]) + 180.0) % 360.0 - 180.0
    assert np.abs(dlon).max() < 0.02
    assert np.abs(lat - np.array([r.elat for r in ref])).max() < 0.05
    lon, lat = _sub_earth_lon_lat(E.compute(ts.tt(1992, 4, 12, np.array([0.0])), None))
    assert lon[0] == pytest.approx(-1.23, abs=0.01)
    assert lat[0] == pytest.approx(4.20, abs=0.04)


def test_moon_orientation_matches_astronomy_engine():
    """IAU 2009 lunar pole and prime meridian against astronomy-engine's ``RotationAxis``
    (the same report's coefficients, typed by others), 1900 to 2050: a third transcription
    beside the code's and ``_formula_angles_moon``'s."""
    import astronomy

    jd = np.array([2415020.5, 2438000.5, 2451545.0, 2455226.5, 2466000.5, 2469807.5])
    a0, d0, w = E.moon_orientation(jd)
    for k, tt in enumerate(jd - 2451545.0):
        r = astronomy.RotationAxis(astronomy.Body.Moon, astronomy.Time.FromTerrestrialTime(tt))
        assert (a0[k], d0[k]) == pytest.approx((15.0 * r.ra, r.dec), abs=1e-8)
        assert (w[k] - r.spin + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-8)


def test_mars_orientation_matches_astronomy_engine():
    """IAU 2015 Mars pole and prime meridian against astronomy-engine's ``RotationAxis``
    (the same report's coefficients, typed by others), 1963 to 2040."""
    import astronomy

    jd = np.array([2438000.5, 2451545.0, 2455226.5, 2466000.5])
    a0, d0, w = E.mars_orientation(jd)
    for k, tt in enumerate(jd - 2451545.0):
        r = astronomy.RotationAxis(astronomy.Body.Mars, astronomy.Time.FromTerrestrialTime(tt))
        assert (a0[k], d0[k]) == pytest.approx((15.0 * r.ra, r.dec), abs=1e-8)
        assert (w[k] - r.spin + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-8)


def test_mars_prime_meridian_keeps_the_viking_1_lander_at_47_95137_west():
    """The IAU 2015 prime meridian was tied to the IAU 2009 one through the Viking 1
    lander, 47.95137 W (VALIDATION.md; Kuchynka et al. 2014, Icarus 229, 340).  The
    lander (22.27 N planetocentric) placed in the 2009 model (Archinal et al. 2011,
    Table 1: alpha0 = 317.68143 - 0.1061 T, delta0 = 52.88650 - 0.0609 T,
    W = 176.630 + 350.89198226 d) at its landing, 1976-07-20, comes back at 47.95137 W
    in moonshine's 2015 model, to 0.005 deg (a wrong W0 or rate would move it)."""
    from moonshine.grids import unit_vectors

    jd = 2443009.5
    d = jd - 2451545.0
    T = d / 36525.0
    iau2009 = E.iau_rotation([317.68143 - 0.1061 * T], [52.88650 - 0.0609 * T],
                             [176.630 + 350.89198226 * d])[0]
    icrf = iau2009 @ unit_vectors(np.radians(22.27), np.radians(-47.95137))
    body = E.iau_rotation(*E.mars_orientation(np.array([jd])))[0].T @ icrf
    west = -np.degrees(np.arctan2(body[1], body[0]))
    assert west == pytest.approx(47.95137, abs=0.005)
    assert np.degrees(np.arcsin(body[2])) == pytest.approx(22.27, abs=0.005)


def test_splined_states_match_direct_evaluation():
    ts = E.timescale()
    t = ts.utc(2010, 3, 1, 0, np.arange(0, 3 * 1440, 3))
    splined = E.body_states(t)
    direct = E._body_states(t)
    for k in ("moon_km", "sun_km", "mars_km"):
        assert np.max(np.linalg.norm(splined[k] - direct[k], axis=1)) < 1e-3  # km


def test_earth_rotation_matches_skyfield_itrs():
    from skyfield.framelib import itrs

    ts = E.timescale()
    t = ts.utc(2010, 6, 1, np.linspace(0, 24 * 30, 200))
    R = E.earth_rotation(t)
    ref = np.moveaxis(itrs.rotation_at(t), -1, 0)  # GCRS -> ITRS
    assert np.max(np.abs(R - np.swapaxes(ref, 1, 2))) < 1e-8  # 2 mas


def astropy_illumination(t_astropy, body, location=None):
    """Phase angle (deg) and illuminated fraction ``(1 + cos g) / 2`` from astropy, seen
    from the Earth's centre or from ``location`` (an ``EarthLocation``).

    Barycentric DE421 vectors read by astropy (jplephem, its own time scales): the Earth
    (plus the site's GCRS position, astropy's Earth rotation) at ``t``, the body and the
    Sun at the emission time ``t - lt`` (light-time iterated here), phase ``g`` = the
    angle between the body -> Sun and body -> observer vectors.
    """
    import astropy.units as u
    from astropy.coordinates import get_body_barycentric

    earth = get_body_barycentric("earth", t_astropy).xyz.to_value(u.km).T
    if location is not None:
        earth = earth + location.get_gcrs_posvel(t_astropy)[0].xyz.to_value(u.km).T
    lt = np.zeros(len(t_astropy))
    for _ in range(4):
        t_emit = t_astropy - lt * u.s
        pos = get_body_barycentric(body, t_emit).xyz.to_value(u.km).T
        lt = np.linalg.norm(pos - earth, axis=1) / 299792.458
    to_sun = get_body_barycentric("sun", t_emit).xyz.to_value(u.km).T - pos
    to_earth = earth - pos
    cos_g = np.sum(to_sun * to_earth, 1) / (np.linalg.norm(to_sun, axis=1)
                                            * np.linalg.norm(to_earth, axis=1))
    return np.degrees(np.arccos(cos_g)), 0.5 * (1.0 + cos_g)


@pytest.mark.parametrize("target", ["moon", "mars"])
def test_illuminated_fraction_and_phase_angle_match_astropy(astropy_de421, target):
    """Geocentric illuminated fraction and phase angle over two years against
    :func:`astropy_illumination` (astropy's reading of DE421, its own light-time and time
    scales; not Skyfield).  Measured 1e-11 in fraction, 1e-9 deg in phase; the limits
    (1e-9, 1e-6 deg) catch the Sun taken at the reception instead of the emission time
    (it moves the fraction by 1.3e-7 for the Moon, 2.5e-5 for Mars)."""
    from astropy.time import Time

    t_astropy = Time(2455197.5 + np.linspace(0.0, 700.0, 60), format="jd", scale="tt")
    out = E.compute(E.timescale().from_astropy(t_astropy), None, target=target)
    phase, frac = astropy_illumination(t_astropy, target)
    assert phase.min() < 3.0 and phase.max() > (170.0 if target == "moon" else 35.0)
    np.testing.assert_allclose(out["illuminated_fraction"], frac, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out["phase_angle_deg"], phase, rtol=0, atol=1e-6)


@pytest.mark.filterwarnings("ignore:Tried to get polar motions")
@pytest.mark.parametrize("target", ["moon", "mars"])
def test_phase_angle_from_a_site_matches_astropy(astropy_de421, target):
    """From Boston the phase angle is the angle at the body between the Sun and the site,
    not the Earth's centre (for the Moon up to about 1 deg apart), against astropy's
    site position over two years.  They agree to 0.3" (7.6e-5 deg): astropy and Skyfield
    place the site by different UT1 and polar-motion tables, a few hundred metres."""
    import astropy.units as u
    from astropy.coordinates import EarthLocation
    from astropy.time import Time

    lat, lon, h = E.SITES["boston"]
    t_astropy = Time(2455197.5 + np.linspace(0.0, 700.0, 60), format="jd", scale="utc")
    out = E.compute(E.timescale().from_astropy(t_astropy), (lat, lon, h), target=target)
    loc = EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, h * u.m)
    phase, _ = astropy_illumination(t_astropy, target, loc)
    geocentric, _ = astropy_illumination(t_astropy, target)
    if target == "moon":
        assert np.max(np.abs(phase - geocentric)) > 0.5
    np.testing.assert_allclose(out["phase_angle_deg"], phase, rtol=0, atol=3e-4)


def test_missing_ephemeris_names_the_package(monkeypatch, tmp_path):
    """No skyfield-data, or a skyfield-data without de421.bsp: an error saying what to
    install (nothing is downloaded)."""
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "skyfield_data" else find_spec(name, *a))
    E.load_kernel.cache_clear()
    try:
        with pytest.raises(E.EphemerisError, match="pip install skyfield-data"):
            E.load_kernel()
        monkeypatch.setattr(E, "_data_dir", lambda: tmp_path)
        with pytest.raises(E.EphemerisError, match=r"de421.bsp is missing: reinstall"):
            E.load_kernel()
    finally:
        E.load_kernel.cache_clear()  # the next caller loads the real kernel again
