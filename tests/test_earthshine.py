"""Tests of the single-pixel-Moon earthshine transfer matrix (moonshine.transport.earthshine).

Geometry is synthetic (a circular lunar orbit, the Sun on a circle at 1 AU, a uniformly
rotating Earth), built here so these tests do not depend on the ephemeris stage.
"""

import math
from dataclasses import dataclass

import numpy as np
import pytest

from moonshine.brdf import hapke
from moonshine.grids import HealpixGrid, LatLonGrid, coarsen
from moonshine.transport import earthshine as es

from .geometry import AU, R_E, synthetic

R_M = 1737.4


def elongation_deg(days):
    """Sun-Earth-Moon angle of the synthetic geometry (0 at new Moon, 180 at full)."""
    sun, moon = synthetic(days)[:2]
    c = np.sum(sun * moon, 1) / np.linalg.norm(sun, axis=1) / np.linalg.norm(moon, axis=1)
    return np.degrees(np.arccos(c))


def find_elongation(target_deg, waxing=True):
    """A day in the first synthetic month with the given elongation (to ~0.01 deg)."""
    d = np.arange(0.0, 29.6, 0.001)
    e = elongation_deg(d)
    grow = np.gradient(e) > 0
    sel = grow if waxing else ~grow
    return float(d[sel][np.argmin(np.abs(e[sel] - target_deg))])


def _unit(v):
    return np.asarray(v, float) / np.linalg.norm(v)


def loop_rows(sun, moon, obs, erot, mrot, grid, lat_deg, lon_deg, t_index):
    """Plain per-pixel Python loop over the physics of DESIGN.md, for a few times."""
    rows = []
    for t in t_index:
        s_hat = _unit(sun[t])
        F = 1361.0 * (AU / np.linalg.norm(sun[t])) ** 2
        pts = []
        for la, lo in zip(np.radians(lat_deg), np.radians(lon_deg), strict=True):
            m = mrot[t] @ np.array([math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo),
                                    math.sin(la)])
            q = moon[t] + R_M * m
            o = _unit(obs[t] - q)
            if np.dot(m, sun[t] - q) <= 0 and np.dot(m, o) > 0:
                pts.append((q, m, o))
        row = np.zeros(grid.n_pix)
        for j in range(grid.n_pix):
            n = erot[t] @ grid.normals[j]
            p_pos = R_E * n
            cos_sun = float(np.dot(n, s_hat))
            if cos_sun <= 0:
                continue
            for q, m, o in pts:
                to_pix = _unit(p_pos - q)
                r = np.linalg.norm(p_pos - q)
                cos_emit = -float(np.dot(n, to_pix))
                cos_inc = float(np.dot(m, to_pix))
                if cos_emit <= 0 or cos_inc <= 0:
                    continue
                f = float(hapke(cos_inc, float(np.dot(m, o)), float(np.dot(to_pix, o))))
                row[j] += (F / math.pi * cos_sun * cos_emit * grid.solid_angle[j] * R_E**2
                           / r**2 * cos_inc * f) / len(pts)
        rows.append(row)
    return np.array(rows)


def _hapke_cases(seed=3):
    """``(mu0, mu, cos_g)``: generic directions, the earthshine regime (g < 2 deg, limb
    points), grazing incidence, and the edge cases i = e, psi = 0, psi = pi, g = 0."""
    rng = np.random.default_rng(seed)
    mu0 = np.concatenate([rng.uniform(0.02, 1.0, 300), rng.uniform(0.2, 0.5, 300),
                          rng.uniform(1e-6, 0.02, 100)])
    mu = np.concatenate([rng.uniform(0.02, 1.0, 300), rng.uniform(0.2, 0.5, 300),
                         rng.uniform(0.2, 0.5, 100)])
    g = np.concatenate([rng.uniform(0.0, 3.0, 300), rng.uniform(0.0, 0.035, 300),
                        rng.uniform(0.0, 3.0, 100)])
    i, e = np.arccos(mu0), np.arccos(mu)
    g = np.clip(g, np.abs(i - e), i + e)  # a realisable phase angle
    mu[0] = mu0[0]  # the blended case i = e
    g[1], g[2] = abs(i[1] - e[1]), i[2] + e[2]  # psi = 0 and psi = pi
    mu[3], g[3] = mu0[3], 0.0  # i = e, g = 0
    return mu0, mu, np.cos(g)


HAPKE_VARIANTS = [None, {"theta_bar_deg": 0.0},
                  {"w": 0.9, "b0": 0.5, "h": 0.2, "xi": 0.3, "theta_bar_deg": 35.0}]


@pytest.mark.parametrize("params", HAPKE_VARIANTS)
@pytest.mark.parametrize("form", ["_hapke_given_emission", "_hapke_simd"])
def test_hoisted_hapke_equals_brdf(params, form):
    """The kernels' split Hapke (emission terms hoisted; for the SIMD kernel also
    branch-free, one fraction, polynomial exp/log/atan) is brdf.hapke_core, case by case."""
    w, b0, h, xi, tan_t = es._hapke_args(params)
    chi = 1.0 / math.sqrt(1.0 + math.pi * tan_t**2)
    mu0, mu, cos_g = _hapke_cases()
    ref = hapke(mu0, mu, cos_g, **(params or {}))
    got = [getattr(es, form)(a, c, b, *es._hapke_emission_terms(b, tan_t, chi),
                             w, b0, h, xi, tan_t, chi)
           for a, b, c in zip(mu0, mu, cos_g, strict=True)]
    np.testing.assert_allclose(got, ref, rtol=1e-13, atol=0)


@pytest.mark.parametrize("params", HAPKE_VARIANTS)
def test_vectorized_pair_loop_equals_brdf(params):
    """The SIMD loop of the kernel (fused multiply-adds, two passes) for one lunar point:
    acc += weight * f_hapke where the weight is positive, nothing elsewhere."""
    w, b0, h, xi, tan_t = es._hapke_args(params)
    chi = 1.0 / math.sqrt(1.0 + math.pi * tan_t**2)
    mu0, _, cos_g = _hapke_cases()
    mu = 0.37  # one point: one emission direction
    cos_g = np.cos(np.clip(np.arccos(cos_g), np.abs(np.arccos(mu0) - np.arccos(mu)),
                           np.arccos(mu0) + np.arccos(mu)))
    n = mu0.size
    emit = es._hapke_emission_terms(mu, tan_t, chi)
    sin0, cos_psi = np.empty(n), np.empty(n)
    for j in range(n):
        sin0[j], cos_psi[j] = es._incidence_terms(mu0[j], cos_g[j], mu, emit[0])
    weight_n = np.where(np.arange(n) % 7 == 3, 0.0, 2.0)
    weight_d = np.full(n, 4.0)
    acc = np.ones(n)
    es._accumulate_pairs(n - 1, acc, weight_n, weight_d, mu0, sin0, cos_g, cos_psi, mu,
                         *emit, w, b0, h, xi, tan_t, chi, *np.empty((4, n)))
    expect = 1.0 + np.where(weight_n > 0, 0.5 * hapke(mu0, mu, cos_g, **(params or {})), 0.0)
    expect[-1] = 1.0  # beyond n
    np.testing.assert_allclose(acc, expect, rtol=1e-13, atol=0)


def test_bbso10_points():
    lat, lon = es.lunar_points("bbso10")
    assert lat.shape == lon.shape == (10,)
    west, east = lon < 0, lon > 0
    assert west.sum() == 5 and east.sum() == 5
    assert np.all((lon[west] >= -75) & (lon[west] <= -68))  # Grimaldi limb
    assert np.all((lon[east] >= 60) & (lon[east] <= 70))  # Crisium limb
    lat2, lon2 = es.lunar_points([{"lat_deg": 1.0, "lon_deg": 2.0}, (3.0, 4.0)])
    np.testing.assert_array_equal(lat2, [1.0, 3.0])
    np.testing.assert_array_equal(lon2, [2.0, 4.0])
    with pytest.raises(ValueError):
        es.lunar_points("nope")


def test_usable_points_by_phase():
    """At full Moon every near-side point is sunlit; at new Moon all are dark and visible.

    Waxing crescent/first quarter: the eastern (Crisium) limb is in sunlight first, as
    any lunar observing guide shows, so only the western (Grimaldi) points are usable.
    """
    lat, lon = es.lunar_points("bbso10")
    days = [find_elongation(180.0), find_elongation(0.0), find_elongation(10.0),
            find_elongation(90.0), find_elongation(25.0)]
    sun, moon, obs, erot, mrot = synthetic(days)
    geo = es.lunar_point_geometry(sun, moon, obs, mrot, lat, lon)
    n_use = geo["usable"].sum(axis=1)
    assert n_use[0] == 0
    assert n_use[1] == 10 and n_use[2] == 10
    np.testing.assert_array_equal(geo["usable"][3], lon < 0)
    # 25 deg from new Moon the terminator lies ~25 deg inside the east limb (tilted by
    # the orbit's inclination): the points at longitude 68 E are lit, the west ones not.
    u = geo["usable"][4]
    assert u[lon < 0].all() and not u[lon >= 68].any() and 5 < u.sum() < 10
    kept, n_points = es.usable_times(sun, moon, obs, mrot, lat, lon)
    np.testing.assert_array_equal(kept, [1, 2, 3, 4])
    np.testing.assert_array_equal(n_points, [10, 10, 5, u.sum()])
    A, kept2, n2 = es.earthshine_matrix(sun, moon, obs, erot, mrot, LatLonGrid(12, 6), lat, lon)
    assert A.shape == (4, 72)
    np.testing.assert_array_equal(kept2, kept)
    np.testing.assert_array_equal(n2, n_points)


@pytest.fixture(scope="module")
def month():
    """Six times through a month (crescent to gibbous, both sides of new Moon)."""
    days = [find_elongation(e, w) for e, w in
            [(15, True), (60, True), (100, True), (120, False), (70, False), (30, False)]]
    return synthetic(days)


def test_nonnegative_and_exact_zeros(month):
    """A > 0 exactly where some usable point has the pixel lit, facing it, above its horizon."""
    sun, moon, obs, erot, mrot = month
    grid = LatLonGrid(36, 18)
    lat, lon = es.lunar_points("bbso10")
    A, kept, _ = es.earthshine_matrix(sun, moon, obs, erot, mrot, grid, lat, lon)
    assert np.all(A >= 0)
    geo = es.lunar_point_geometry(sun, moon, obs, mrot, lat, lon)
    expect = np.zeros_like(A, dtype=bool)
    for row, t in enumerate(kept):
        n = grid.normals @ erot[t].T  # (J, 3) GCRS
        lit = n @ _unit(sun[t]) > 0
        for p in np.flatnonzero(geo["usable"][t]):
            d = R_E * n - geo["position_km"][t, p]  # point -> pixel
            facing = np.sum(n * d, 1) < 0
            above = d @ geo["normal"][t, p] > 0
            expect[row] |= lit & facing & above
    assert expect.any() and not expect.all()
    assert np.all(A[~expect] == 0.0)
    assert np.all(A[expect] > 0.0)
    never = ~expect.any(axis=0)
    assert never.any() and np.all(A[:, never] == 0.0)


def test_kernel_matches_python_loop(month):
    sun, moon, obs, erot, mrot = month
    grid = LatLonGrid(24, 12)
    lat, lon = es.lunar_points("bbso10")
    A, kept, _ = es.earthshine_matrix(sun, moon, obs, erot, mrot, grid, lat, lon)
    pick = [0, 2, len(kept) - 1]
    ref = loop_rows(sun, moon, obs, erot, mrot, grid, lat, lon, kept[pick])
    assert np.count_nonzero(ref) > 50
    np.testing.assert_allclose(A[pick], ref, rtol=1e-10, atol=0)


def test_supersample_equals_finer_grid_coarsened(month):
    """Supersampling by 2 sums the fine grid's columns onto their parents (grids.coarsen)."""
    sun, moon, obs, erot, mrot = month
    lat, lon = es.lunar_points("bbso10")
    coarse = LatLonGrid(15, 6)
    fine, parent = coarse.supersampled(2)
    A2, k2, _ = es.earthshine_matrix(sun, moon, obs, erot, mrot, coarse, lat, lon, supersample=2)
    Af, kf, _ = es.earthshine_matrix(sun, moon, obs, erot, mrot, fine, lat, lon)
    np.testing.assert_array_equal(k2, kf)
    np.testing.assert_allclose(A2, coarsen(Af, parent, coarse.n_pix), rtol=1e-12, atol=0)


@dataclass
class OnePixel:
    """A grid of a single Earth pixel (what the kernel reads from a grid)."""

    normal: tuple
    omega: float

    n_pix = 1

    @property
    def normals(self):
        return np.array([self.normal], float)

    @property
    def solid_angle(self):
        return np.array([self.omega])


def test_single_pixel_hand_computation():
    """One pixel and one point with chosen angles; the answer written out by hand.

    Sun on +x at exactly 1 AU (F = 1361 W m^-2): cos_sun = cos 45 deg.  The point lies
    r = 380,000 km from the pixel along +y: cos_emit = cos 45 deg.  Its normal is tilted
    beta = 30 deg from the pixel direction away from the Sun (so it is in earthshine):
    cos_inc = cos 30 deg.  The observer is seen gamma = 1.2 deg from the pixel, in a
    plane at phi = 60 deg to the first (off-plane: the roughness azimuth is then
    well-conditioned): g = gamma, cos_obs = cos beta cos gamma - sin beta sin gamma cos phi.
    """
    beta, gamma, r, omega = math.radians(30.0), math.radians(1.2), 380_000.0, 1e-4
    n = np.array([math.sqrt(0.5), math.sqrt(0.5), 0.0])
    pixel = R_E * n
    q = pixel + np.array([0.0, r, 0.0])
    m = np.array([-math.sin(beta), -math.cos(beta), 0.0])
    phi = math.radians(60.0)
    o = np.array([math.sin(gamma) * math.cos(phi), -math.cos(gamma),
                  math.sin(gamma) * math.sin(phi)])
    cos_obs = math.cos(beta) * math.cos(gamma) - math.sin(beta) * math.sin(gamma) * math.cos(phi)
    z = np.array([0.0, 0.0, 1.0])
    moon_rot = np.stack([m, np.cross(z, m), z], axis=-1)[None]  # body x -> m
    args = (np.array([[AU, 0.0, 0.0]]), (q - R_M * m)[None], (q + 384_000.0 * o)[None],
            np.eye(3)[None], moon_rot, OnePixel(tuple(n), omega), [0.0], [0.0])
    A, kept, n_points = es.earthshine_matrix(*args)
    f = float(hapke(math.cos(beta), cos_obs, math.cos(gamma)))
    expect = (1361.0 / math.pi * math.cos(math.pi / 4) * math.cos(math.pi / 4)
              * omega * R_E**2 / r**2 * math.cos(beta) * f)
    np.testing.assert_array_equal(kept, [0])
    np.testing.assert_array_equal(n_points, [1])
    np.testing.assert_allclose(A[0, 0], expect, rtol=1e-12)

    # The same point in sunlight: the Sun at exactly 1 AU, 60 deg from its normal.
    th = math.atan2(m[1], m[0]) + math.radians(60.0)
    s_hat = np.array([math.cos(th), math.sin(th), 0.0])
    sun2 = q + AU * s_hat
    cos_i = 0.5
    L = es.sunlit_radiance(sun2[None], (q - R_M * m)[None], (q + 384_000.0 * o)[None], moon_rot,
                           [0.0], [0.0])
    assert cos_i > 0
    expect_L = 1361.0 * cos_i * float(hapke(cos_i, cos_obs, float(s_hat @ o)))
    np.testing.assert_allclose(L[0, 0], expect_L, rtol=1e-12)
    assert es.earthshine_matrix(sun2[None], *args[1:])[0].shape == (0, 1)


def _lambert_phase(alpha):
    return (math.sin(alpha) + (math.pi - alpha) * math.cos(alpha)) / math.pi


def test_sub_earth_point_sees_lambert_phase_law():
    """Sum of a row = disk-integrated Lambert sphere (VALIDATION.md: Phi(a), p = 2/3 of A).

    A far Moon (D = 1e10 km), a farther Sun (1e6 AU) and a geocentric observer make
    cos_inc, cos_obs, g and the Sun's direction constant over the Earth to
    O(R_E / D) = 6e-7, so the row sum is
    ``(F/pi) f(1, 1, 1) (2 pi / 3) R_E^2 Phi(alpha) / D^2`` for Earth phase angle alpha.
    The pixelized terminator and limb err by a few 1e-4; supersampling removes that.
    """
    alpha, D = math.radians(60.0), 1e10
    sun = 1e6 * AU * np.array([[math.cos(alpha), math.sin(alpha), 0.0]])
    moon = np.array([[D, 0.0, 0.0]])
    z = np.array([0.0, 0.0, 1.0])
    xb = np.array([-1.0, 0.0, 0.0])
    moon_rot = np.stack([xb, np.cross(z, xb), z], axis=-1)[None]
    F = 1361.0 / 1e12
    exact = (F / math.pi * float(hapke(1.0, 1.0, 1.0)) * 2 * math.pi / 3 * R_E**2
             * _lambert_phase(alpha) / (D - R_M) ** 2)

    def rel_err(grid, ss):
        A = es.earthshine_matrix(sun, moon, np.zeros((1, 3)), np.eye(3)[None], moon_rot, grid,
                                 [0.0], [0.0], supersample=ss)[0]
        return abs(A.sum() / exact - 1)

    assert rel_err(LatLonGrid(75, 30), 1) < 1e-3
    assert rel_err(LatLonGrid(75, 30), 8) < 2e-5
    assert rel_err(HealpixGrid(16), 4) < 5e-5


def lambert_earth_light(alpha, eps):
    """``(E, delta)`` for a Lambert sphere of radius R, albedo 1, at phase angle ``alpha``
    seen from distance ``d = R / eps``: the irradiance ``E`` (in units of the solar
    flux at the sphere) on a plane facing it, and the offset ``delta`` (in units of R)
    of its photocentre from its centre, toward the Sun, across the line of sight.

    Derived here.  Observer on +z, Sun at ``(sin a, 0, cos a)``, surface normal
    ``n = (cos b sin p, sin b, cos b cos p)``, ``dOmega = cos b db dp``; the lit and
    visible part is ``a - pi/2 < p < pi/2``, the radiance ``cos_sun / pi``, and:
      int cos_sun n_z dOmega = (2/3) [sin a + (pi - a) cos a]  (Lambert's law, 2/3 pi Phi),
      int cos_sun n_x n_z dOmega = (pi/8) sin a (1 + cos a)  (the photocentre),
      int cos_sun (3 n_z^2 - 1) dOmega = (pi/8) (3 cos a - 1) (1 + cos a),
    the last for the finite distance: ``cos_emit / r^2`` along the line of sight is
    ``(n_z + eps (3 n_z^2 - 1)) / d^2`` to first order in ``eps`` (it vanishes on the
    limb, so the limb's shift is of second order).  So, to ``O(eps^2)``,
    ``E = eps^2 (2/3) [Phi(a) + (3 eps / 16) (3 cos a - 1) (1 + cos a)]`` and
    ``delta = (3 pi / 16) sin a (1 + cos a) / (sin a + (pi - a) cos a)`` (0.59 at
    quarter phase).
    """
    ca, sa = math.cos(alpha), math.sin(alpha)
    E = eps**2 * 2 / 3 * (_lambert_phase(alpha) + 3 * eps / 16 * (3 * ca - 1) * (1 + ca))
    return E, 3 * math.pi / 16 * sa * (1 + ca) / (sa + (math.pi - alpha) * ca)


@pytest.mark.parametrize("params,rtol", [(None, 1e-2), ({"b0": 0.0}, 1e-3)])
def test_earthshine_to_moonlight_ratio_near_quarter(params, rtol):
    """Earthshine over sunlit radiance at first quarter for a uniform Lambert Earth of
    albedo 0.3 (the Earth's Bond albedo, Goode et al. 2001), against a closed form.

    Seen from the dark point (at d = 60 R_E) the Earth is a 1.9 deg half-lit disk.  Its
    irradiance on the point's surface is linear in the point's normal m: ``m . V`` with
    ``V`` the light vector (integral of radiance times direction), of length
    ``F_sun A E`` and pointing at the photocentre (:func:`lambert_earth_light`, from
    Lambert's law).  The lunar BRDF varies across the disk, so the earthshine radiance
    ``F_sun A E cos_inc f(cos_inc, cos_obs, g)``, with both cosines and ``g`` taken
    toward the photocentre, errs at second order in R_E/d, over the scale on which f
    varies.  The observer is on the Earth, so g is within 2 deg of 0, where the
    opposition surge (width h = 0.07, 4 deg) is not wide against the disk: ``B(g)``
    falls by up to 16% across the lit disk (g = 0.4-1.5 deg), and the point source
    misses 0.6% of the Moon's earthshine (1e-2 asserted); without the surge
    (``b0 = 0``) the closed form holds to 4e-4 (1e-3 asserted).  The sunlit radiance is
    ``F_sun cos_i f``.  VALIDATION.md: the Moon's ratio is roughly 1e-4 (3e-5..3e-4
    asserted; 5.8e-5 here).
    """
    day = find_elongation(90.0)
    sun, moon, obs, erot, mrot = synthetic([day])
    grid = LatLonGrid(75, 30)
    dark = es.earthshine_matrix(sun, moon, obs, erot, mrot, grid, [0.0], [-60.0],
                                hapke_params=params, supersample=4)[0]
    bright = es.sunlit_radiance(sun, moon, obs, mrot, [0.0], [60.0], hapke_params=params)
    ratio = 0.3 * float(dark[0].sum()) / float(bright[0, 0])

    def point(lon_deg):
        lon = math.radians(lon_deg)
        m = mrot[0] @ np.array([math.cos(lon), math.sin(lon), 0.0])
        q = moon[0] + R_M * m
        return m, q, _unit(obs[0] - q)

    m, q, o = point(-60.0)
    d, s_hat, to_earth = np.linalg.norm(q), _unit(sun[0]), _unit(-q)
    E, delta = lambert_earth_light(math.acos(float(s_hat @ q) / d), R_E / d)
    across = _unit(s_hat - (s_hat @ to_earth) * to_earth)
    v = _unit(to_earth + R_E / d * delta * across)  # toward the photocentre
    cos_inc = float(m @ v)
    F_earth = 1361.0 * (AU / np.linalg.norm(sun[0])) ** 2
    L_es = 0.3 * F_earth * E * cos_inc * float(hapke(cos_inc, float(m @ o), float(v @ o),
                                                     **(params or {})))
    m, q, o = point(60.0)
    s = _unit(sun[0] - q)
    L_sun = (1361.0 * (AU / np.linalg.norm(sun[0] - q)) ** 2 * float(m @ s)
             * float(hapke(float(m @ s), float(m @ o), float(s @ o), **(params or {}))))
    assert ratio == pytest.approx(L_es / L_sun, rel=rtol)
    if params is None:  # the Moon's parameters
        assert 3e-5 < ratio < 3e-4


def test_chunks_progress_dtype(month):
    sun, moon, obs, erot, mrot = month
    grid = LatLonGrid(12, 6)
    lat, lon = es.lunar_points("bbso10")
    calls = []
    A, kept, n = es.earthshine_matrix(sun, moon, obs, erot, mrot, grid, lat, lon, chunk=4,
                                      progress=calls.append)
    assert calls == [4, len(kept)]
    A32 = es.earthshine_matrix(sun, moon, obs, erot, mrot, grid, lat, lon,
                               dtype=np.float32)[0]
    assert A32.dtype == np.float32
    np.testing.assert_allclose(A32, A, rtol=1e-6, atol=1e-6 * A.max())


def test_rows_from_astropy_geometry_match_the_ephemeris_rows(astropy_de421):
    """End to end with independent geometry: the Sun, the Moon (DE421 through astropy,
    light time iterated here), Boston (``EarthLocation.get_gcrs``) and the Earth's
    orientation (astropy's ITRS -> GCRS through ERFA), fed to the plain loop, reproduce
    the rows built from moonshine's skyfield ephemeris on three ci-small evenings.  The
    lunar orientation is the IAU model in both (tested against astronomy-engine)."""
    import astropy.units as u
    from astropy.coordinates import (
        GCRS,
        ITRS,
        CartesianRepresentation,
        EarthLocation,
        get_body_barycentric,
    )
    from astropy.time import Time

    from moonshine import ephemeris as E

    utc = ["2010-02-21T01:00:00", "2010-02-22T02:30:00", "2010-02-23T04:00:00"]
    t_ap = Time(utc, scale="utc")
    site = E.SITES["boston"]
    ours = E.compute(E.timescale().from_astropy(t_ap), site)
    grid = LatLonGrid(24, 12)
    lat, lon = es.lunar_points("bbso10")
    A, kept, _ = es.earthshine_matrix(ours["sun_km"], ours["moon_km"], ours["observer_km"],
                                      ours["earth_rot"], ours["moon_rot"], grid, lat, lon)
    assert kept.tolist() == [0, 1, 2]

    earth = get_body_barycentric("earth", t_ap).xyz.to_value(u.km).T

    def geocentric(body):
        lt = np.zeros(len(utc))
        for _ in range(4):
            pos = get_body_barycentric(body, t_ap - lt * u.s).xyz.to_value(u.km).T - earth
            lt = np.linalg.norm(pos, axis=1) / 299792.458
        return pos

    loc = EarthLocation.from_geodetic(site[1] * u.deg, site[0] * u.deg, site[2] * u.m)
    obs = loc.get_gcrs(t_ap).cartesian.xyz.to_value(u.km).T
    erot = np.empty((len(utc), 3, 3))
    for k, axis in enumerate(np.eye(3) * 1e4):  # body-fixed axes, 10,000 km long
        itrs = ITRS(CartesianRepresentation(*axis, unit=u.km), obstime=t_ap)
        erot[:, :, k] = itrs.transform_to(GCRS(obstime=t_ap)).cartesian.xyz.to_value(u.km).T
    erot /= 1e4
    ref = loop_rows(geocentric("sun"), geocentric("moon"), obs, erot, ours["moon_rot"], grid,
                    lat, lon, range(len(utc)))
    scale = ref.max(axis=1, keepdims=True)
    assert np.abs(A - ref).max() / scale.min() < 1e-5  # measured 1.3e-6; Earth turned back: 1.06


@pytest.mark.parametrize("alt_deg, lit", [(0.1, True), (-0.1, True), (-0.25, True),
                                          (-0.29, False), (-2.0, False)])
def test_a_point_is_sunlit_while_the_suns_upper_limb_is_up(alt_deg, lit):
    """The Sun's disk is 0.2665 deg in radius from 1 AU (asin(695,700 km / 1 AU)): a
    point whose horizon cuts the disk is not an earthshine point (the rule the rim's
    lines follow too)."""
    point = np.array([es.MOON_RADIUS_KM, 0.0, 0.0])  # lat 0, lon 0 of a Moon at the origin
    a = math.radians(alt_deg)
    sun = point + AU * np.array([math.sin(a), math.cos(a), 0.0])
    geo = es.lunar_point_geometry(sun[None], np.zeros((1, 3)), np.array([[4e5, 0.0, 0.0]]),
                                  np.eye(3)[None], np.array([0.0]), np.array([0.0]))
    assert bool(geo["sunlit"][0, 0]) is lit and bool(geo["usable"][0, 0]) is not lit
    assert bool(es.sun_above_horizon(point, np.array([1.0, 0.0, 0.0]), sun)) is lit
