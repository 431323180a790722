"""Reflectance models: each against a number from outside the code under test."""

import math

import numba
import numpy as np
import pytest
from scipy import integrate

from moonshine import brdf
from moonshine.brdf import HAPKE_MOON, get_brdf, h_function, hapke, hapke_core, hg_phase, shoe

TAN_T = math.tan(math.radians(HAPKE_MOON["theta_bar_deg"]))
MOON = (HAPKE_MOON["w"], HAPKE_MOON["b0"], HAPKE_MOON["h"], HAPKE_MOON["xi"])


def random_geometry(n, seed=0):
    """Consistent (cos_i, cos_e, cos_g): cos g = cos i cos e + sin i sin e cos psi."""
    rng = np.random.default_rng(seed)
    ci, ce = rng.uniform(0.01, 1, n), rng.uniform(0.01, 1, n)
    psi = rng.uniform(0, np.pi, n)
    cg = ci * ce + np.sqrt(1 - ci**2) * np.sqrt(1 - ce**2) * np.cos(psi)
    return ci, ce, cg


def test_lambert_is_one_over_pi_where_lit_and_seen():
    ci = np.array([0.5, 1.0, 0.0, -0.2, 0.3])
    ce = np.array([0.2, 1.0, 0.5, 0.5, -1e-9])
    np.testing.assert_array_equal(brdf.lambert(ci, ce), [1 / np.pi, 1 / np.pi, 0, 0, 0])


def test_minnaert_closed_form_and_constant_at_k_1():
    """0.5 (cos_i cos_e)^(k-1) by hand; k = 1 is the constant 0.5 (the paper's 1/2, not
    Lambert's 1/pi: see brdf.minnaert)."""
    assert brdf.minnaert(0.5, 0.5) == pytest.approx(0.5 * 0.25 ** (0.72 - 1))
    np.testing.assert_allclose(brdf.minnaert([0.3, 0.9], [0.7, 0.1], k=1.0), [0.5, 0.5])
    np.testing.assert_array_equal(brdf.minnaert([0.0, 0.5], [0.5, -0.1]), [0.0, 0.0])


@pytest.mark.parametrize("model", ["lambert", "minnaert", "hapke"])
def test_zero_where_unlit_or_hidden(model):
    f = get_brdf(model)
    ci = np.array([0.0, -0.5, 0.5, 0.5, -0.1])
    ce = np.array([0.5, 0.5, 0.0, -0.5, -0.1])
    np.testing.assert_array_equal(f(ci, ce, np.full(5, 0.3)), np.zeros(5))


@pytest.mark.parametrize("theta_bar_deg", [0.0, 20.0, 35.0])
def test_hapke_reciprocity(theta_bar_deg):
    """Helmholtz reciprocity f(i, e, g) = f(e, i, g) (Hapke 1984 built S to obey it)."""
    ci, ce, cg = random_geometry(20000)
    f1 = hapke(ci, ce, cg, theta_bar_deg=theta_bar_deg)
    f2 = hapke(ce, ci, cg, theta_bar_deg=theta_bar_deg)
    assert np.all(np.isfinite(f1)) and np.all(f1 > 0)
    np.testing.assert_allclose(f1, f2, rtol=1e-12)


def hapke_r_smooth(mu0, mu, g, w, b0, h, xi):
    """VALIDATION.md's r(i, e, g) of Hapke (1981, 1986) with the H function of Hapke
    (2002, eq. 13) and one Henyey-Greenstein lobe, written out independently."""
    B = b0 / (1 + math.tan(g / 2) / h)
    p = (1 - xi**2) / (1 + 2 * xi * math.cos(g) + xi**2) ** 1.5
    r0 = (1 - math.sqrt(1 - w)) / (1 + math.sqrt(1 - w))

    def H(x):
        return 1 / (1 - w * x * (r0 + (1 - 2 * r0 * x) / 2 * math.log((1 + x) / x)))

    return w / (4 * math.pi) * mu0 / (mu0 + mu) * ((1 + B) * p + H(mu0) * H(mu) - 1)


def test_hapke_smooth_matches_formula_written_out():
    """Without roughness, VALIDATION.md's r(i, e, g) over cos_i, coded here independently."""
    w, b0, h, xi = 0.3, 1.5, 0.05, -0.25
    ci, ce, cg = random_geometry(50, seed=3)
    for mu0, mu, c in zip(ci, ce, cg, strict=True):
        r = hapke_r_smooth(mu0, mu, math.acos(c), w, b0, h, xi)
        got = float(hapke(mu0, mu, c, w=w, b0=b0, h=h, xi=xi, theta_bar_deg=0.0))
        assert got == pytest.approx(r / mu0, rel=1e-12)


def _chandrasekhar_h(mu, w, n=64, iterations=30000):
    """Exact H function of isotropic scattering: fixed point of
    1/H(mu) = 1 - (w/2) mu integral_0^1 H(x)/(mu + x) dx (Chandrasekhar 1960, ch. V)."""
    x, c = np.polynomial.legendre.leggauss(n)
    x, c = 0.5 * (x + 1), 0.5 * c
    kernel = 0.5 * w * x[:, None] * c / (x[:, None] + x)
    H = np.ones(n)
    for _ in range(iterations):
        H, old = 1 / (1 - kernel @ H), H
        if np.max(np.abs(H - old)) < 1e-14:
            break
    mu = np.atleast_1d(mu)
    return 1 / (1 - 0.5 * w * mu * np.sum(c * H / (mu[:, None] + x), axis=1))


def test_chandrasekhar_solver_reproduces_table():
    """Chandrasekhar (1960), Table XI, conservative case: H(0.5) = 2.0128, H(1) = 2.9078."""
    np.testing.assert_allclose(_chandrasekhar_h([0.5, 1.0], 1.0), [2.0128, 2.9078], atol=5e-4)


@pytest.mark.parametrize("w", [0.1, 0.21, 0.5, 0.9, 0.99])
def test_h_function_2002_within_one_percent(w):
    """Hapke (2002): the approximation is within 1% of the exact H for every w."""
    mu = np.linspace(0.01, 1, 40)
    np.testing.assert_allclose(h_function(mu, w), _chandrasekhar_h(mu, w), rtol=0.01)


def test_hg_phase_normalized_and_backscattering():
    """(1/4pi) integral of p dOmega = 1; xi < 0 makes p(0) > p(pi)."""
    for xi in (-0.4, HAPKE_MOON["xi"], 0.3):
        mean = integrate.quad(lambda g, xi=xi: hg_phase(math.cos(g), xi) * math.sin(g) / 2,
                              0, math.pi)
        assert mean[0] == pytest.approx(1.0, abs=1e-10)
    assert hg_phase(1.0, -0.2) > 1 > hg_phase(-1.0, -0.2)


def test_moon_phase_lobe_back_scatters_as_the_average_moons_legendre_function():
    """Helfenstein and Veverka (1987)'s average Moon: p(g) = 1 + 0.29 cos g + 0.39 P2(cos g),
    so p(0) = 1.68; the single Henyey-Greenstein lobe that replaces it keeps p(0)."""
    assert hg_phase(1.0, HAPKE_MOON["xi"]) == pytest.approx(1.0 + 0.29 + 0.39, abs=0.005)


def test_shoe_amplitude_and_half_width():
    """B(0) = B0; B = B0/2 where tan(g/2) = h (h is the half width at half maximum)."""
    assert shoe(1.0, 2.0, 0.07) == pytest.approx(2.0)
    g = 2 * math.atan(0.07)
    assert shoe(math.cos(g), 2.0, 0.07) == pytest.approx(1.0, rel=1e-12)


def test_roughness_limits():
    """Hapke (1984): at i = e = 0 the shadowing function is S = 1 and the effective
    cosines are chi(theta) = 1/sqrt(1 + pi tan^2 theta); theta = 0 changes nothing."""
    chi = 1 / math.sqrt(1 + math.pi * TAN_T**2)
    m0, m1, s_over_mu0 = brdf.roughness_core(1.0, 1.0, 1.0, TAN_T)
    assert (m0, m1, s_over_mu0) == pytest.approx((chi, chi, 1.0), rel=1e-12)
    assert brdf.roughness_core(0.3, 0.8, 0.1, 0.0) == pytest.approx((0.3, 0.8, 1 / 0.3))


def test_roughness_darkens_grazing_geometry():
    """Shadowing and masking: a rough surface is darker than a smooth one near the limb
    and terminator at large phase (Hapke 1984, Fig. 8)."""
    ci, ce = np.cos(np.radians(80)), np.cos(np.radians(10))
    cg = np.cos(np.radians(90))
    assert hapke(ci, ce, cg) < 0.9 * hapke(ci, ce, cg, theta_bar_deg=0.0)


def test_hapke_continuous_across_i_equals_e():
    """The two cases of Hapke's S join at i = e (the blend must not jump)."""
    mu = 0.6
    cg = mu * mu + (1 - mu * mu) * math.cos(1.0)
    left = float(hapke(mu + 1e-9, mu, cg))
    mid = float(hapke(mu, mu, cg))
    right = float(hapke(mu - 1e-9, mu, cg))
    assert left == pytest.approx(mid, rel=1e-7) and right == pytest.approx(mid, rel=1e-7)


def test_hapke_core_compiles_with_numba_and_matches_numpy():
    """The colleague's kernel contract: numba.njit(hapke_core) on scalars in a loop."""
    jitted = numba.njit(hapke_core)

    @numba.njit
    def loop(ci, ce, cg, w, b0, h, xi, tan_t):
        out = np.empty(ci.size)
        for k in range(ci.size):
            out[k] = hapke_core(ci[k], ce[k], cg[k], w, b0, h, xi, tan_t)
        return out

    ci, ce, cg = random_geometry(500, seed=7)
    expect = hapke(ci, ce, cg)
    np.testing.assert_allclose(loop(ci, ce, cg, *MOON, TAN_T), expect, rtol=1e-13)
    for k in range(0, 500, 50):
        assert jitted(ci[k], ce[k], cg[k], *MOON, TAN_T) == pytest.approx(expect[k], rel=1e-13)
    # Edge geometry: no ZeroDivisionError (numba's default error model) at i = e = g = 0.
    assert np.isfinite(jitted(1.0, 1.0, 1.0, *MOON, TAN_T))
    assert np.isfinite(jitted(1.0, 1.0, 1.0, *MOON, 0.0))


def test_get_brdf_dispatch_and_errors():
    assert get_brdf("lambert")(0.5, 0.5, 1.0) == pytest.approx(1 / np.pi)
    assert get_brdf("minnaert", k=1.0)(0.3, 0.4) == pytest.approx(0.5)
    f = get_brdf("hapke", w=0.3)
    assert f.model == "hapke" and f.params == {"w": 0.3}
    assert f(0.5, 0.6, 0.8) == pytest.approx(float(hapke(0.5, 0.6, 0.8, w=0.3)))
    with pytest.raises(ValueError, match="lambert, minnaert, hapke"):
        get_brdf("phong")
    with pytest.raises(ValueError, match="unknown parameters"):
        get_brdf("hapke", omega=0.2)


def _elementwise(func):
    """A compiled loop applying the jit-only scalar ``func`` to an array."""
    @numba.njit(error_model="numpy")
    def loop(x):
        out = np.empty(x.size)
        for k in range(x.size):
            out[k] = func(x[k])
        return out
    return loop


@numba.njit(error_model="numpy")
def _log_pairs(x, y):
    a, b = np.empty(x.size), np.empty(x.size)
    for k in range(x.size):
        a[k], b[k] = brdf.simd_log_pair(x[k], y[k])
    return a, b


@numba.njit(error_model="numpy")
def _h_inverse_pairs(x, y, w):
    a, b = np.empty(x.size), np.empty(x.size)
    for k in range(x.size):
        a[k], b[k] = brdf.h_inverse_pair_simd(x[k], y[k], w)
    return a, b


def _ulps(got, ref):
    """Largest relative difference in units of float64 epsilon (exact where ref is 0)."""
    zero = ref == 0
    assert np.array_equal(got[zero], ref[zero])
    return np.max(np.abs(got - ref)[~zero] / np.abs(ref[~zero])) / np.finfo(float).eps


def test_simd_exp_log_atan_agree_with_numpy():
    """The vectorizable elementary functions of the compiled kernels are numpy's to a few
    ulp over their whole domains (exp: 0 below EXP_FLUSH; atan: up to +inf)."""
    rng = np.random.default_rng(11)
    x = np.concatenate([-rng.uniform(0, 1, 100000), rng.uniform(brdf.EXP_FLUSH, 709, 100000),
                        -(10.0 ** rng.uniform(-300, 2.85, 100000)), [0.0, brdf.EXP_FLUSH]])
    assert _ulps(_elementwise(brdf.simd_exp)(x), np.exp(x)) < 2
    assert np.all(_elementwise(brdf.simd_exp)(np.array([-708.5, -1e300, -np.inf])) == 0.0)
    x = np.concatenate([rng.uniform(0.5, 3, 100000), 10.0 ** rng.uniform(-307, 308, 100000),
                        [1.0, 2.0, math.sqrt(2.0), np.finfo(float).max, np.finfo(float).tiny]])
    assert _ulps(_elementwise(brdf.simd_log)(x), np.log(x)) < 3
    y = 10.0 ** rng.uniform(-307, 308, x.size)
    lx, ly = _log_pairs(x, y)
    assert _ulps(lx, np.log(x)) < 4 and _ulps(ly, np.log(y)) < 4
    x = np.concatenate([rng.uniform(0, 3, 100000), 10.0 ** rng.uniform(-300, 300, 100000),
                        [0.66, 2.414213562373095, 1e20, np.inf]])
    got = _elementwise(brdf.simd_atan)(x)
    assert _ulps(got, np.arctan(x)) < 2 and _elementwise(brdf.simd_atan)(np.zeros(1))[0] == 0


@pytest.mark.parametrize("w", [0.1, 0.21, 0.9, 0.99])
def test_h_inverse_pair_is_h_function(w):
    rng = np.random.default_rng(5)
    x, y = rng.uniform(1e-4, 1.5, 20000), rng.uniform(1e-4, 1.5, 20000)
    dx, dy = _h_inverse_pairs(x, y, w)
    np.testing.assert_allclose(dx, 1 / h_function(x, w), rtol=2e-15)
    np.testing.assert_allclose(dy, 1 / h_function(y, w), rtol=2e-15)


# --- Hapke (1984) macroscopic roughness, written out from the published equations ------


def hapke1984_rough(i, e, psi, theta_bar):
    """Hapke (1984), Icarus 59, 41, eqs. 46-51 (Hapke 2012, "Theory of Reflectance and
    Emittance Spectroscopy", 2nd ed., eqs. 12.45-12.54): ``(mu0_e, mu_e, S)`` for the
    incidence and emission angles ``i``, ``e``, the azimuth ``psi`` between the planes
    of incidence and emission (``psi = 0``: source and detector on the same side,
    ``g = |i - e|``) and the mean slope ``theta_bar``, all in radians.

    chi = 1/sqrt(1 + pi tan^2 tb), E1(x) = exp(-(2/pi) cot tb cot x),
    E2(x) = exp(-(1/pi) cot^2 tb cot^2 x), eta(x) = chi [cos x + sin x tan tb
    E2(x)/(2 - E1(x))], f(psi) = exp(-2 tan(psi/2)).  For i <= e:
      mu0_e = chi [cos i + sin i tan tb (cos psi E2(e) + sin^2(psi/2) E2(i)) / D],
      mu_e  = chi [cos e + sin e tan tb (E2(e) - sin^2(psi/2) E2(i)) / D],
      D = 2 - E1(e) - (psi/pi) E1(i),
      S = mu_e/eta(e) cos i/eta(i) chi / (1 - f + f chi cos i/eta(i));
    for e <= i:
      mu0_e = chi [cos i + sin i tan tb (E2(i) - sin^2(psi/2) E2(e)) / D'],
      mu_e  = chi [cos e + sin e tan tb (cos psi E2(i) + sin^2(psi/2) E2(e)) / D'],
      D' = 2 - E1(i) - (psi/pi) E1(e),
      S = mu_e/eta(e) cos i/eta(i) chi / (1 - f + f chi cos e/eta(e)).
    """
    tt = math.tan(theta_bar)
    chi = 1 / math.sqrt(1 + math.pi * tt**2)

    def E1(x):
        return math.exp(-2 / (math.pi * tt * math.tan(x)))

    def E2(x):
        return math.exp(-1 / (math.pi * tt**2 * math.tan(x) ** 2))

    def eta(x):
        return chi * (math.cos(x) + math.sin(x) * tt * E2(x) / (2 - E1(x)))

    f = math.exp(-2 * math.tan(psi / 2))
    s2 = math.sin(psi / 2) ** 2
    if i <= e:
        D = 2 - E1(e) - psi / math.pi * E1(i)
        mu0_e = chi * (math.cos(i) + math.sin(i) * tt * (math.cos(psi) * E2(e) + s2 * E2(i)) / D)
        mu_e = chi * (math.cos(e) + math.sin(e) * tt * (E2(e) - s2 * E2(i)) / D)
        last = math.cos(i) / eta(i)
    else:
        D = 2 - E1(i) - psi / math.pi * E1(e)
        mu0_e = chi * (math.cos(i) + math.sin(i) * tt * (E2(i) - s2 * E2(e)) / D)
        mu_e = chi * (math.cos(e) + math.sin(e) * tt * (math.cos(psi) * E2(i) + s2 * E2(e)) / D)
        last = math.cos(e) / eta(e)
    S = mu_e / eta(e) * math.cos(i) / eta(i) * chi / (1 - f + f * chi * last)
    return mu0_e, mu_e, S


def rough_geometry(n=50, seed=13):
    """(i, e, psi) in radians: i, e in 1-89 deg, half with i < e and half with i > e,
    psi over [0, pi]; and cos g = cos i cos e + sin i sin e cos psi (Hapke 1984)."""
    rng = np.random.default_rng(seed)
    a, b = np.radians(rng.uniform(1, 89, n)), np.radians(rng.uniform(1, 89, n))
    i = np.where(np.arange(n) % 2 == 0, np.minimum(a, b), np.maximum(a, b))
    e = np.where(np.arange(n) % 2 == 0, np.maximum(a, b), np.minimum(a, b))
    psi = rng.uniform(0, np.pi, n)
    return i, e, psi, np.cos(i) * np.cos(e) + np.sin(i) * np.sin(e) * np.cos(psi)


@pytest.mark.parametrize("theta_bar_deg", [10.0, HAPKE_MOON["theta_bar_deg"], 40.0])
def test_roughness_matches_hapke_1984_written_out(theta_bar_deg):
    """roughness_core's effective cosines and S = s_over_mu0 cos i against Hapke's (1984)
    eqs. 46-51 coded above from the paper, in both cases i < e and i > e."""
    tb = math.radians(theta_bar_deg)
    i, e, psi, cg = rough_geometry()
    assert (i < e).sum() == (i > e).sum() == 25
    for k in range(len(i)):
        m0, m1, s_over_mu0 = brdf.roughness_core(math.cos(i[k]), math.cos(e[k]), cg[k],
                                                 math.tan(tb))
        expect = hapke1984_rough(i[k], e[k], psi[k], tb)
        assert (m0, m1, s_over_mu0 * math.cos(i[k])) == pytest.approx(expect, rel=1e-10)


def test_roughness_hapke_1984_at_psi_zero_and_pi():
    """The end points psi = 0 (f = 1, g = |i - e|) and psi = pi (f = 0, g = i + e); psi
    is recovered from cos g, which costs the code ~1e-8 there."""
    tb = math.radians(HAPKE_MOON["theta_bar_deg"])
    for i, e in [(0.3, 1.2), (1.2, 0.3), (0.9, 1.4), (1.45, 0.6)]:
        for psi, g in [(0.0, abs(i - e)), (math.pi, i + e)]:
            got = brdf.roughness_core(math.cos(i), math.cos(e), math.cos(g), math.tan(tb))
            expect = hapke1984_rough(i, e, psi, tb)
            assert (got[0], got[1], got[2] * math.cos(i)) == pytest.approx(expect, rel=1e-6)


@pytest.mark.parametrize("params", [HAPKE_MOON,
                                    {"w": 0.6, "b0": 0.8, "h": 0.15, "xi": 0.2,
                                     "theta_bar_deg": 35.0}])
def test_rough_hapke_brdf_matches_hapke_1984_written_out(params):
    """Hapke (1984) eq. 52 (Hapke 2012, eq. 12.55): r_R(i, e, g) = r(mu0_e, mu_e, g)
    S(i, e, psi), the smooth r evaluated at the effective cosines (in mu0/(mu0 + mu) and
    both H functions) at the true phase angle g; the BRDF is r_R / cos i."""
    args = (params["w"], params["b0"], params["h"], params["xi"])
    tb = math.radians(params["theta_bar_deg"])
    i, e, psi, cg = rough_geometry(seed=21)
    got = hapke(np.cos(i), np.cos(e), cg, **params)
    for k in range(len(i)):
        mu0_e, mu_e, S = hapke1984_rough(i[k], e[k], psi[k], tb)
        g = math.acos(cg[k])
        r_R = hapke_r_smooth(mu0_e, mu_e, g, *args) * S
        assert got[k] == pytest.approx(r_R / math.cos(i[k]), rel=1e-10)
