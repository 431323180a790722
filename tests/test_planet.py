"""Disk-integrated transfer matrix: against closed forms, published phase laws and an
independent per-pixel loop."""

import math

import numpy as np
import pytest
from scipy import integrate

from moonshine.brdf import get_brdf, minnaert_geometric_albedo
from moonshine.grids import HealpixGrid, LatLonGrid
from moonshine.transport.planet import AU_KM, SOLAR_FLUX_1AU, flux_scale, planet_matrix

from .geometry import random_geometry

LAMBERT = get_brdf("lambert")
HAPKE = get_brdf("hapke")


def lambert_phase_law(a):
    """Lambert's law for a uniform Lambertian sphere, normalized to 1 at full phase
    (Russell 1916, ApJ 43, 173; VALIDATION.md): (sin a + (pi - a) cos a) / pi."""
    return (np.sin(a) + (np.pi - a) * np.cos(a)) / np.pi


def phase_sweep(a_rad, tilt=0.3, az=0.7):
    """(N, 3) sun and observer directions with phase angles a_rad, in a generic plane."""
    s = np.array([np.cos(tilt) * np.cos(az), np.cos(tilt) * np.sin(az), np.sin(tilt)])
    t = np.cross(s, [0.2, 0.1, 1.0])
    t /= np.linalg.norm(t)
    o = np.cos(a_rad)[:, None] * s + np.sin(a_rad)[:, None] * t
    return np.tile(s, (len(a_rad), 1)), o


def unit_matrix(s, o, grid, brdf=LAMBERT, **kw):
    """A with F R^2 / d^2 = 1 (d_sun = 1 AU, d_obs = R = 1)."""
    return planet_matrix(s, o, AU_KM, 1.0, grid, 1.0, brdf, solar_flux=1.0, **kw)


def disk_flux(brdf, a_deg, n_lon=90, n_lat=45, supersample=4):
    s, o = phase_sweep(np.radians(np.atleast_1d(a_deg)))
    grid = LatLonGrid(n_lon, n_lat)
    return unit_matrix(s, o, grid, brdf, supersample=supersample).sum(axis=1)


# --- Lambert sphere ---------------------------------------------------------------------


def test_full_phase_flux_is_two_thirds_of_a_disk():
    """Geometric albedo of a Lambert sphere is 2/3 (VALIDATION.md): at zero phase
    y = (2/3) F_sun(d) R^2 / d_obs^2 for albedo 1; check the absolute units too."""
    s = np.array([[0.0, 0.6, 0.8]])
    d_sun, d_obs, R = 1.52 * AU_KM, 7.8e7, 3389.5
    A = planet_matrix(s, s, d_sun, d_obs, LatLonGrid(75, 30), R, LAMBERT)
    expect = 2 / 3 * SOLAR_FLUX_1AU / 1.52**2 * R**2 / d_obs**2
    assert A.sum() == pytest.approx(expect, rel=1e-6)
    assert flux_scale(d_sun, d_obs, R) == pytest.approx(SOLAR_FLUX_1AU / 1.52**2 * R**2 / d_obs**2)


def test_lambert_phase_law_plain_path_at_360x180():
    """Pixel-centre sampling (no sub-pixel integration), 0-150 deg: within 0.5%."""
    a = np.radians(np.arange(0, 151, 2.0))
    s, o = phase_sweep(a)
    F = unit_matrix(s, o, LatLonGrid(360, 180), method="sample").sum(axis=1) / (2 / 3)
    rel = np.abs(F / lambert_phase_law(a) - 1)
    assert rel.max() < 5e-3  # measured 2.7e-5 (75 x 30: 1.0e-3)


def test_lambert_plain_path_converges_under_refinement():
    a = np.radians(np.arange(0, 151, 5.0))
    s, o = phase_sweep(a)
    errors = []
    for n_lon, n_lat in [(45, 22), (90, 45), (180, 90)]:
        F = unit_matrix(s, o, LatLonGrid(n_lon, n_lat), method="sample").sum(axis=1) / (2 / 3)
        errors.append(np.abs(F - lambert_phase_law(a)).max())
    assert errors[0] > 3 * errors[1] > 9 * errors[2]


def test_lambert_phase_law_exact_path_at_75x30():
    """The sub-pixel integral meets the issue's 1.5e-4 (of full-phase flux) at the
    paper's grid with a wide margin; relative error over 0-150 deg below 1e-4."""
    a = np.radians(np.arange(0, 151, 1.0))
    s, o = phase_sweep(a)
    F = unit_matrix(s, o, LatLonGrid(75, 30)).sum(axis=1) / (2 / 3)
    law = lambert_phase_law(a)
    assert np.abs(F - law).max() < 1.5e-5  # measured 6e-7
    assert np.abs(F / law - 1).max() < 1e-4  # measured 1.6e-5


def test_lambert_exact_path_random_geometry():
    """2000 random Sun/observer pairs at all phases, 75 x 30: max error << 1.5e-4."""
    s, o, a = random_geometry(2000)
    F = unit_matrix(s, o, LatLonGrid(75, 30)).sum(axis=1) / (2 / 3)
    assert np.abs(F - lambert_phase_law(a)).max() < 1.5e-5  # measured 9e-7


def test_lambert_on_healpix_uses_plain_path():
    a = np.radians(np.arange(0, 151, 10.0))
    s, o = phase_sweep(a)
    F = unit_matrix(s, o, HealpixGrid(32)).sum(axis=1) / (2 / 3)
    assert np.abs(F / lambert_phase_law(a) - 1).max() < 2e-3


# --- pixels, checked one by one against scipy's adaptive quadrature ----------------------


def _cell_integral(s, o, grid, j, epsabs=1e-13):
    """integral over pixel j of max(0, s.n) max(0, o.n) / pi dOmega, by scipy dblquad."""
    r, c = divmod(j, grid.n_lon)
    lat1, lat0 = grid.lat_edges_rad[r], grid.lat_edges_rad[r + 1]
    lon0, lon1 = grid.lon_edges_rad[c], grid.lon_edges_rad[c + 1]

    def f(lat, lon):
        n = (math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat))
        ci = max(0.0, s[0] * n[0] + s[1] * n[1] + s[2] * n[2])
        ce = max(0.0, o[0] * n[0] + o[1] * n[1] + o[2] * n[2])
        return ci * ce * math.cos(lat) / math.pi

    return integrate.dblquad(f, lon0, lon1, lat0, lat1, epsabs=epsabs, epsrel=1e-12)[0]


def test_exact_path_pixels_against_dblquad():
    """Pixels wholly lit and visible agree to 1e-10 (closed-form moments); pixels cut by
    the terminator or limb to 2e-5 of a pixel's full-sun value (measured up to 7e-6)."""
    grid = LatLonGrid(75, 30)
    s, o, _ = random_geometry(3, seed=5, max_phase_deg=120)
    A = unit_matrix(s, o, grid)
    full_sun = grid.solid_angle.max() / np.pi
    rng = np.random.default_rng(1)
    for t in range(3):
        ci, ce = grid.normals @ s[t], grid.normals @ o[t]
        inside = np.flatnonzero((ci > 0.15) & (ce > 0.15))
        near = lambda a, b: (np.abs(a) < 0.04) & (b > -0.04)
        cut = np.flatnonzero(near(ci, ce) | near(ce, ci))
        for j in rng.choice(inside, 3, replace=False):
            assert A[t, j] == pytest.approx(_cell_integral(s[t], o[t], grid, j), rel=1e-10)
        for j in rng.choice(cut, 6, replace=False):
            assert abs(A[t, j] - _cell_integral(s[t], o[t], grid, j)) < 2e-5 * full_sun


def _plain_loop(s, o, grid, brdf, supersample):
    """The sampled matrix written as a per-pixel Python loop over fine pixels (math only)."""
    fine, parent = grid.supersampled(supersample) if supersample > 1 else (grid, range(grid.n_pix))
    out = np.zeros((len(s), grid.n_pix))
    for t in range(len(s)):
        cos_g = float(np.dot(s[t], o[t]))
        for k, p in enumerate(parent):
            lat, lon = fine.lat_rad[k], fine.lon_rad[k]
            n = (math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat))
            ci = sum(a * b for a, b in zip(s[t], n, strict=True))
            ce = sum(a * b for a, b in zip(o[t], n, strict=True))
            if ci > 0 and ce > 0:
                out[t, p] += ci * ce * float(brdf(ci, ce, cos_g)) * fine.solid_angle[k]
    return out


@pytest.mark.parametrize("model", ["lambert", "minnaert", "hapke"])
def test_sampled_kernel_matches_per_pixel_loop(model):
    grid = LatLonGrid(12, 6)
    s, o, _ = random_geometry(4, seed=2)
    f = get_brdf(model)
    A = unit_matrix(s, o, grid, f, method="sample", supersample=2)
    np.testing.assert_allclose(A, _plain_loop(s, o, grid, f, 2), rtol=1e-10, atol=1e-14)


# --- structure ------------------------------------------------------------------------


@pytest.mark.parametrize("model,method", [("lambert", "exact"), ("lambert", "sample"),
                                          ("minnaert", "sample"), ("hapke", "sample")])
def test_nonnegative(model, method):
    s, o, _ = random_geometry(300, seed=4)
    A = unit_matrix(s, o, LatLonGrid(36, 18), get_brdf(model), method=method)
    assert np.all(A >= 0) and np.all(np.isfinite(A))


@pytest.mark.parametrize("method", ["exact", "sample"])
def test_columns_zero_exactly_for_pixels_never_lit(method):
    """Sun declination 35-60 deg north: every point south of latitude -55 deg is dark at
    all times (the terminator reaches at most 90 - 35 = 55 deg south): the 5 rows whose
    north edge is at -60 deg or below."""
    rng = np.random.default_rng(3)
    n = 400
    dec = np.radians(rng.uniform(35, 60, n))
    ra = rng.uniform(-np.pi, np.pi, n)
    s = np.stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)], axis=1)
    _, o, _ = random_geometry(n, seed=9)
    grid = LatLonGrid(75, 30)
    A = unit_matrix(s, o, grid, method=method)
    north_edge_deg = np.degrees(grid.lat_edges_rad[:-1]).repeat(grid.n_lon)
    never = north_edge_deg <= -55.0 + 1e-9
    assert never.sum() == 5 * 75
    assert np.all(A[:, never] == 0.0)
    assert np.all(A[:, north_edge_deg > 0].max(axis=0) > 0)


def test_float32_and_out_and_errors():
    s, o, _ = random_geometry(50, seed=8)
    grid = LatLonGrid(30, 15)
    A64 = unit_matrix(s, o, grid)
    A32 = unit_matrix(s, o, grid, dtype=np.float32)
    assert A32.dtype == np.float32
    np.testing.assert_allclose(A32, A64, rtol=1e-6, atol=1e-9 * A64.max())
    buf = np.full((50, grid.n_pix), np.nan)
    assert unit_matrix(s, o, grid, out=buf) is buf
    np.testing.assert_array_equal(buf, A64)
    with pytest.raises(ValueError, match="auto, exact, sample"):
        unit_matrix(s, o, grid, method="fast")
    with pytest.raises(ValueError, match="Lambert"):
        unit_matrix(s, o, grid, HAPKE, method="exact")


# --- Minnaert ---------------------------------------------------------------------------


@pytest.mark.parametrize("k", [0.72, 0.5, 1.0])
def test_minnaert_zero_phase_closed_form(k):
    """At zero phase cos_i = cos_e = mu on the visible hemisphere, so with
    f = 0.5 (cos_i cos_e)^(k-1) the disk integral is
        integral cos_i cos_e f dOmega = 0.5 * 2 pi * integral_0^1 mu^(2k) dmu = pi / (2k + 1)
    (dOmega = 2 pi dmu about the sub-solar point).  k = 1 gives 0.5 * 2pi/3."""
    s = np.array([[0.3, -0.2, 0.9]])
    F = unit_matrix(s, s, LatLonGrid(75, 30), get_brdf("minnaert", k=k), supersample=4).sum()
    assert F == pytest.approx(math.pi / (2 * k + 1), rel=1e-4)  # measured 2e-5
    assert minnaert_geometric_albedo(k) == pytest.approx(F, rel=1e-4)


# --- Hapke Moon -------------------------------------------------------------------------


def allen_v(a_deg):
    """Allen's lunar phase law, V magnitude (Allen, Astrophysical Quantities; VALIDATION.md)."""
    a = np.abs(a_deg)
    return -12.73 + 0.026 * a + 4.0e-9 * a**4


def test_hapke_moon_follows_allens_phase_law():
    """Disk-integrated Hapke Moon vs Allen's law, 10-110 deg, normalized at 10 deg."""
    a = np.arange(10.0, 111.0, 10.0)
    F = disk_flux(HAPKE, a)
    model = -2.5 * np.log10(F / F[0])
    resid = model - (allen_v(a) - allen_v(10.0))
    # Measured 0.037 mag; 0.06 fails a smooth surface (0.35) or a w of 0.5 (0.17).
    assert np.abs(resid).max() < 0.06


def test_hapke_full_moon_is_flat():
    """Full Moon: radiance within 10% of the centre out to 0.8 R (no limb darkening),
    where a Lambert sphere is 40% darker (cos e = 0.6)."""
    x, y = np.meshgrid(np.linspace(-0.8, 0.8, 81), np.linspace(-0.8, 0.8, 81))
    inside = x**2 + y**2 <= 0.64
    n = np.stack([x[inside], y[inside], np.sqrt(1 - x[inside] ** 2 - y[inside] ** 2)], axis=1)
    for g_deg in (0.0, 1.0):
        g = math.radians(g_deg)
        sun, obs = np.array([math.sin(g), 0.0, math.cos(g)]), np.array([0.0, 0.0, 1.0])
        ci, ce = n @ sun, n @ obs
        L = ci * HAPKE(ci, ce, math.cos(g))
        centre = math.cos(g) * float(HAPKE(math.cos(g), 1.0, math.cos(g)))
        assert L.min() > 0.9 * centre and L.max() < 1.1 * centre  # measured 0.98-1.01
        lam = ci * LAMBERT(ci, ce)
        assert lam.min() < 0.65 * lam.max()


def test_hapke_opposition_surge():
    """The disk at 0.5 deg is brighter than the straight-line (in magnitudes) extrapolation
    of 5-15 deg: the surge Allen's smooth law leaves out (VALIDATION.md)."""
    a = np.array([0.5, 5.0, 7.5, 10.0, 12.5, 15.0])
    m = -2.5 * np.log10(disk_flux(HAPKE, a))
    line = np.polyfit(a[1:], m[1:], 1)
    assert np.polyval(line, 0.5) - m[0] > 0.08  # measured 0.145 mag
    lam = -2.5 * np.log10(disk_flux(LAMBERT, a))  # Lambert: no surge
    assert np.polyval(np.polyfit(a[1:], lam[1:], 1), 0.5) - lam[0] < 0.0  # measured -0.012


def test_hapke_lunar_geometric_albedo():
    """Geometric albedo = disk flux at zero phase over that of a white Lambert disk
    (pi R^2 F / pi). Lunar p_V is about 0.11-0.12 (Lane & Irvine 1973; Allen's -12.73
    gives 0.12); the smooth extrapolation from 5-15 deg and the value at 0.5 deg bracket
    it."""
    a = np.array([0.5, 5.0, 10.0, 15.0])
    p = disk_flux(HAPKE, a)
    smooth = 10 ** (-0.4 * np.polyval(np.polyfit(a[1:], -2.5 * np.log10(p[1:]), 1), 0.0))
    assert 0.09 < smooth < 0.13  # measured 0.116
    assert 0.10 < p[0] < 0.15  # measured 0.131


def test_hapke_lunar_bond_albedo():
    """Bond albedo A = p q (Russell 1916): p the geometric albedo (the disk flux at zero
    phase over a white Lambert disk's), q = 2 integral_0^pi Phi(a) sin a da the phase
    integral, Phi normalized to 1 at a = 0.  The Moon's is about 0.07 (Lane & Irvine
    1973; VALIDATION.md).  Gauss-Legendre over the phase angle (the nodes avoid a = 0).

    Cross-check from the BRDF alone, without the planet's transfer matrix: a surface
    element at incidence cosine mu0 reflects F mu0 A_h(mu0) dA in all, with
    A_h(mu0) = integral f(mu0, mu, g) mu dOmega (the directional-hemispherical albedo);
    over the lit hemisphere (dA = 2 pi R^2 dmu0) and over the intercepted pi R^2 F,
    A = 2 integral_0^1 mu0 A_h(mu0) dmu0."""
    p = float(disk_flux(HAPKE, 0.0)[0])
    x, c = np.polynomial.legendre.leggauss(48)
    a, c = 0.5 * np.pi * (x + 1), 0.5 * np.pi * c
    q = 2 * np.sum(c * disk_flux(HAPKE, np.degrees(a)) / p * np.sin(a))
    assert 0.055 < p * q < 0.085  # measured p = 0.136, q = 0.479, A = 0.0652

    x, c = np.polynomial.legendre.leggauss(32)
    mu, cm = 0.5 * (x + 1), 0.5 * c
    phi, cp = 0.5 * np.pi * (x + 1), 0.5 * np.pi * c
    m0, m, ph = np.meshgrid(mu, mu, phi, indexing="ij")
    cos_g = m0 * m + np.sqrt((1 - m0**2) * (1 - m**2)) * np.cos(ph)
    a_h = 2 * np.einsum("ijk,j,k->i", HAPKE(m0, m, cos_g) * m, cm, cp)  # azimuth 0..2pi
    assert p * q == pytest.approx(2 * np.sum(cm * mu * a_h), rel=1e-3)  # measured 5e-5
