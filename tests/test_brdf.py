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


def test_minnaert_closed_form_and_lambert_limit():
    """0.5 (cos_i cos_e)^(k-1) by hand; k = 1 is the constant 0.5."""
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


def test_hapke_smooth_matches_formula_written_out():
    """Without roughness, VALIDATION.md's r(i, e, g) over cos_i, coded here independently."""
    w, b0, h, xi = 0.3, 1.5, 0.05, -0.25
    ci, ce, cg = random_geometry(50, seed=3)
    for mu0, mu, c in zip(ci, ce, cg, strict=True):
        g = math.acos(c)
        B = b0 / (1 + math.tan(g / 2) / h)
        p = (1 - xi**2) / (1 + 2 * xi * math.cos(g) + xi**2) ** 1.5
        r0 = (1 - math.sqrt(1 - w)) / (1 + math.sqrt(1 - w))

        def H(x, r0=r0):
            return 1 / (1 - w * x * (r0 + (1 - 2 * r0 * x) / 2 * math.log((1 + x) / x)))

        r = w / (4 * math.pi) * mu0 / (mu0 + mu) * ((1 + B) * p + H(mu0) * H(mu) - 1)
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
