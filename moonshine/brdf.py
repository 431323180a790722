"""Reflectance models (BRDFs) of planetary surfaces.

Convention, shared by every model and every transfer kernel:

``f(cos_i, cos_e, cos_g)`` is the bidirectional reflectance distribution function in
1/sr, with ``cos_i`` the cosine of the incidence angle, ``cos_e`` the cosine of the
emission angle and ``cos_g`` the cosine of the phase angle.  A surface element lit by
an irradiance ``F`` (W/m^2 on a plane normal to the beam) reflects the radiance
``L = F * cos_i * f`` (W m^-2 sr^-1).  Every model returns 0 where ``cos_i <= 0`` or
``cos_e <= 0``.  The albedo of a map pixel multiplies the BRDF outside the model
(a Lambertian pixel of albedo ``x`` has radiance ``x * F * cos_i / pi``).

Hapke's bidirectional reflectance ``r`` (radiance over incident irradiance, Hapke 1981)
relates to the BRDF by ``f = r / cos_i``.

All functions broadcast over arrays of any shape.  For compiled kernels the Hapke model
is also exposed as branch-free scalar arithmetic (:func:`hapke_core` and its helpers),
valid for ``mu0, mu > 0``; these functions are registered with numba, so they can be
called from inside any ``numba.njit`` function, and ``numba.njit(hapke_core)`` compiles.
:func:`simd_exp`, :func:`simd_log` and :func:`simd_atan` are elementary functions that
LLVM can vectorize, for compiled loops (numba's own call libm one value at a time).
"""

import math

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic, register_jitable

#: Guards denominators of the compiled cores against exact zeros (numba raises on 1/0).
_TINY = 1e-300

# Helfenstein & Veverka (1987), Icarus 72, 342-357, Table II: Hapke (1986) fit to the
# disk-integrated "average Moon": w = 0.21, h = 0.07, S(0) = 0.71, theta_bar = 20 deg,
# Legendre phase function P(g) = 1 + 0.29 cos g + 0.39 P2(cos g), so P(0) = 1.68
# (values as quoted by two independent public codes, not read from the paper itself).
# Hapke (1986): B0 = S(0) / (w P(0)) = 2.01.  We keep a single Henyey-Greenstein lobe
# whose back-scatter P(0) = (1 - xi) / (1 + xi)^2 equals 1.68: xi = -0.167.  The
# disk-integrated result follows Allen's lunar phase law to 0.04 mag over 10-110 deg.
HAPKE_MOON = {"w": 0.21, "b0": 2.0, "h": 0.07, "xi": -0.167, "theta_bar_deg": 20.0}

MINNAERT_K_MARS = 0.72


def _lit_and_seen(cos_i, cos_e):
    return (np.asarray(cos_i) > 0.0) & (np.asarray(cos_e) > 0.0)


def lambert(cos_i, cos_e, cos_g=None):
    """Lambertian BRDF ``1/pi`` (1/sr) where lit and visible, else 0."""
    return np.where(_lit_and_seen(cos_i, cos_e), 1.0 / np.pi, 0.0)


def minnaert(cos_i, cos_e, cos_g=None, k=MINNAERT_K_MARS):
    """Minnaert BRDF ``0.5 (cos_i cos_e)^(k - 1)`` (1/sr), the paper's Mars model.

    The paper (Sec. 4.2) uses the form of the Mars shape-from-shading literature with
    ``k = 0.72``; the radiance is then ``0.5 F cos_i^k cos_e^(k - 1)``, i.e.
    ``I/F = (pi/2) cos_i^k cos_e^(k-1)`` in Minnaert's (1941) form.
    """
    ok = _lit_and_seen(cos_i, cos_e)
    prod = np.where(ok, np.asarray(cos_i, dtype=float) * cos_e, 1.0)
    return np.where(ok, 0.5 * prod ** (k - 1.0), 0.0)


def minnaert_geometric_albedo(k=MINNAERT_K_MARS):
    """Geometric albedo of a uniform sphere of unit albedo under :func:`minnaert`.

    At zero phase ``cos_i = cos_e = mu`` and the radiance is ``0.5 F mu^(2k - 1)``; the
    disk sends ``2 pi 0.5 F integral_0^1 mu^(2k) dmu (R/d)^2`` (``dOmega = 2 pi dmu``), a
    white Lambert disk ``F (R/d)^2``: ``p = pi / (2k + 1)``, 1.29 for Mars's ``k``.  So an
    albedo under the paper's constant 0.5 is not a Lambert albedo (``p = 2/3`` of it):
    Mars's ``p_V`` of 0.16 needs a mean albedo of 0.124.
    """
    return np.pi / (2.0 * k + 1.0)


# --- Branch-free elementary functions for compiled kernels ------------------------------
# numba calls libm for exp, log and atan one value at a time (~10-20 ns each): LLVM has no
# vector versions of them without Intel's SVML, which the pip builds of llvmlite lack.
# Written as polynomials, selects and bit operations, loops calling these functions are
# vectorized by LLVM (AVX2/AVX-512), ~1.5 ns a value.  Accuracy: within 3 ulp of numpy
# (the tests compare them over their whole domains).  Divisions and square roots are
# the slowest vector instructions (~8-12 cycles for 4 doubles, on one unit), so these
# functions use at most one division each, and several reciprocals share one division
# where they can (``1/a = b * (1/(a b))``).
# Compiled code only (numba intrinsics); loops should be compiled with
# ``error_model="numpy"``, so that divisions carry no zero check (which stops vectorizing).


def _inline_jit(func):
    """``numba.njit`` inlined at numba-IR level into every caller: LLVM's inliner keeps
    a function this size out of line once it has two call sites, and a call in a loop
    stops its vectorization."""
    return numba.njit(inline="always", error_model="numpy")(func)


@intrinsic
def _float_bits(typingctx, x):
    """The IEEE-754 bits of a float64 as an int64 (a bit cast, no conversion)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))
    return types.int64(types.float64), codegen


@intrinsic
def _bits_float(typingctx, n):
    """The float64 whose IEEE-754 bits are the int64 ``n``."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())
    return types.float64(types.int64), codegen


_LOG2E = 1.0 / math.log(2.0)
# Cody & Waite split of ln 2 (Cephes exp.c): _LN2_HI has few bits, so n * _LN2_HI is exact.
_LN2_HI = 6.93145751953125e-1
_LN2_LO = 1.42860682030941723212e-6
#: Below this, :func:`simd_exp` is 0 (exp(-708) = 3e-308: subnormal results are dropped).
EXP_FLUSH = -708.0
_INV_FACT = tuple(1.0 / math.factorial(k) for k in range(14))


@_inline_jit
def simd_exp(x):
    """``exp(x)`` for ``x <= 709``, vectorizable; 0 for ``x < EXP_FLUSH`` (-708).

    ``exp(x) = 2^n exp(r)`` with ``n = round(x / ln 2)``, ``|r| <= ln(2)/2`` (Cody & Waite
    1980 reduction, Cephes constants), ``exp(r)`` by its Taylor series to degree 13
    (truncation < 5e-18 relative) and ``2^n`` assembled from its exponent bits.
    No division.
    """
    xc = max(x, EXP_FLUSH)
    n = np.floor(xc * _LOG2E + 0.5)
    r = xc - n * _LN2_HI - n * _LN2_LO
    c = _INV_FACT
    p = c[13]
    p = p * r + c[12]
    p = p * r + c[11]
    p = p * r + c[10]
    p = p * r + c[9]
    p = p * r + c[8]
    p = p * r + c[7]
    p = p * r + c[6]
    p = p * r + c[5]
    p = p * r + c[4]
    p = p * r + c[3]
    p = p * r + c[2]
    p = p * r + 1.0
    p = p * r + 1.0
    two_n = _bits_float((np.int64(n) + 1023) << 52)
    return p * two_n if x >= EXP_FLUSH else 0.0


_SQRT2 = math.sqrt(2.0)
_LN2 = math.log(2.0)
_MANTISSA = 0x000FFFFFFFFFFFFF
_ONE_BITS = 0x3FF0000000000000


@_inline_jit
def _log_split(x):
    """``(e, m)`` with ``x = 2^e m``, ``m`` in ``[sqrt(1/2), sqrt(2))``, read from the bits
    of a positive, finite, normal ``x``."""
    b = _float_bits(x)
    e = (b >> 52) - 1023
    m = _bits_float((b & _MANTISSA) | _ONE_BITS)  # in [1, 2)
    big = m > _SQRT2
    return np.float64(e + 1 if big else e), (0.5 * m if big else m)


@_inline_jit
def _log_series(e, s):
    """``e ln 2 + 2 atanh(s)``, ``2 atanh(s) = 2 (s + s^3/3 + ... + s^23/23)`` for
    ``|s| <= 0.172`` (truncation < 2e-18)."""
    z = s * s
    p = 1.0 / 23.0
    p = p * z + 1.0 / 21.0
    p = p * z + 1.0 / 19.0
    p = p * z + 1.0 / 17.0
    p = p * z + 1.0 / 15.0
    p = p * z + 1.0 / 13.0
    p = p * z + 1.0 / 11.0
    p = p * z + 1.0 / 9.0
    p = p * z + 1.0 / 7.0
    p = p * z + 1.0 / 5.0
    p = p * z + 1.0 / 3.0
    return e * _LN2 + (2.0 * s + 2.0 * s * (z * p))


@_inline_jit
def simd_log(x):
    """Natural logarithm of a positive, finite, normal float64, vectorizable.

    ``x = 2^e m`` with ``m`` in ``[sqrt(1/2), sqrt(2))`` (from the bits), then
    ``ln m = 2 atanh(s)``, ``s = (m - 1)/(m + 1)``, by its series.  One division.
    """
    e, m = _log_split(x)
    return _log_series(e, (m - 1.0) / (m + 1.0))


@_inline_jit
def simd_log_pair(x, y):
    """``(ln x, ln y)`` as :func:`simd_log`, the two sharing one division."""
    ex, mx = _log_split(x)
    ey, my = _log_split(y)
    inv = 1.0 / ((mx + 1.0) * (my + 1.0))
    return (_log_series(ex, (mx - 1.0) * (my + 1.0) * inv),
            _log_series(ey, (my - 1.0) * (mx + 1.0) * inv))


# Cephes atan.c (S. L. Moshier, "Methods and programs for mathematical functions", 1989):
# atan(t) = t + t z P(z)/Q(z), z = t^2, |t| <= 0.66 after range reduction.
_ATAN_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1,
           -7.500855792314704667340e1, -1.228866684490136173410e2,
           -6.485021904942025371773e1)
_ATAN_Q = (2.485846490142306297962e1, 1.650270098316988542046e2,
           4.328810604912902668951e2, 4.853903996359136964868e2,
           1.945506571482613964425e2)
_TAN_3PI_8 = 2.41421356237309504880
_MOREBITS = 6.123233995736765886130e-17  # pi/2 - fl(pi/2)


@_inline_jit
def simd_atan(x):
    """``atan(x)`` for ``x >= 0`` (up to +inf), vectorizable: Cephes' algorithm.

    Cephes reduces ``x > tan(3 pi/8)`` to ``pi/2 + atan(-1/x)`` and ``x > 0.66`` to
    ``pi/4 + atan((x - 1)/(x + 1))``, then ``atan(t) = t + t z P(z)/Q(z)``.  With the
    reduced argument kept as a fraction ``t = u/v`` and ``P``, ``Q`` evaluated as
    homogeneous polynomials in ``(u^2, v^2)``, ``atan(t) = u (Q~ + u^2 P~)/(v Q~)``: one
    division.  ``v`` is capped at 1e20 (beyond, ``atan(x) = pi/2`` in float64).
    """
    big = x > _TAN_3PI_8
    mid = x > 0.66
    u = -1.0 if big else (x - 1.0 if mid else x)
    v = min(x, 1e20) if big else (x + 1.0 if mid else 1.0)
    base = 0.5 * np.pi if big else (0.25 * np.pi if mid else 0.0)
    extra = _MOREBITS if big else (0.5 * _MOREBITS if mid else 0.0)
    u2, v2 = u * u, v * v
    v4 = v2 * v2
    v6 = v4 * v2
    v8 = v4 * v4
    p, q = _ATAN_P, _ATAN_Q
    pp = (((p[0] * u2 + p[1] * v2) * u2 + p[2] * v4) * u2 + p[3] * v6) * u2 + p[4] * v8
    qq = ((((u2 + q[0] * v2) * u2 + q[1] * v4) * u2 + q[2] * v6) * u2 + q[3] * v8) * u2
    qq = qq + q[4] * (v8 * v2)
    return base + (u * (qq + u2 * pp) / (v * qq) + extra)


@_inline_jit
def h_inverse_pair_simd(x, y, w):
    """``(1/H(x), 1/H(y))`` of :func:`h_function` for ``x, y > 0``, vectorizable, with two
    divisions in all (the two ratios ``(1 + x)/x`` share one, the two logarithms one)."""
    gamma = np.sqrt(1.0 - w)
    r0 = (1.0 - gamma) / (1.0 + gamma)
    inv = 1.0 / max(x * y, 1e-300)
    lx, ly = simd_log_pair((1.0 + x) * y * inv, (1.0 + y) * x * inv)
    return (1.0 - w * x * (r0 + 0.5 * (1.0 - 2.0 * r0 * x) * lx),
            1.0 - w * y * (r0 + 0.5 * (1.0 - 2.0 * r0 * y) * ly))


# --- Hapke: branch-free scalar-compatible pieces -------------------------------------


@register_jitable
def hg_phase(cos_g, xi):
    """Single-lobe Henyey-Greenstein particle phase function of the phase angle.

    ``p(g) = (1 - xi^2) / (1 + 2 xi cos g + xi^2)^1.5`` (Hapke 2012, eq. 6.7, with the
    phase angle in place of the scattering angle): ``xi < 0`` scatters backward.
    Normalized to a mean of 1 over the sphere.
    """
    return (1.0 - xi * xi) / (1.0 + 2.0 * xi * cos_g + xi * xi) ** 1.5


@register_jitable
def shoe(cos_g, b0, h):
    """Shadow-hiding opposition surge ``B(g) = B0 / (1 + tan(g/2) / h)`` (Hapke 1986)."""
    tan_half = np.sqrt((1.0 - cos_g) / (1.0 + cos_g + _TINY))
    return b0 / (1.0 + tan_half / h)


@register_jitable
def h_function(x, w):
    """Chandrasekhar's H function for isotropic scatterers, Hapke's (2002) approximation.

    ``H(x) = 1 / (1 - w x (r0 + (1 - 2 r0 x)/2 ln((1 + x)/x)))`` with
    ``r0 = (1 - sqrt(1 - w)) / (1 + sqrt(1 - w))`` (Hapke 2002, Icarus 157, eq. 13);
    better than 1% everywhere, against about 4% for the 1981 form.  Valid for x > 0.
    """
    gamma = np.sqrt(1.0 - w)
    r0 = (1.0 - gamma) / (1.0 + gamma)
    return 1.0 / (1.0 - w * x * (r0 + 0.5 * (1.0 - 2.0 * r0 * x) * np.log((1.0 + x) / x)))


@register_jitable
def _eta(mu, sin, tan_t, chi):
    """Hapke (1984) eq. 48: the effective cosine of a rough surface at psi = 0."""
    cot = np.minimum(mu / (tan_t * sin + _TINY), 1e150)  # cot(theta_bar) cot(angle)
    e1 = np.exp(-2.0 / np.pi * cot)
    e2 = np.exp(-1.0 / np.pi * cot * cot)
    return chi * (mu + sin * tan_t * e2 / (2.0 - e1)), e1, e2


@register_jitable
def rough_cosines(mu_a, sin_a, eta_a, e1_a, e2_a, mu_b, sin_b, e1_b, e2_b, cos_psi, psi,
                  tan_t, chi):
    """Hapke (1984) eqs. 46, 47, 50 for the direction ``a`` nearer the normal
    (``mu_a >= mu_b``): effective cosines ``(mu_a_eff, mu_b_eff)`` and the denominator
    ``1 - f + f chi mu_a / eta_a`` of S.  Hapke's other case (eqs. 49, 50', 51) is
    this one with incidence and emission interchanged."""
    sin2_half = 0.5 * (1.0 - cos_psi)
    f = np.exp(-2.0 * np.sqrt((1.0 - cos_psi) / (1.0 + cos_psi + _TINY)))  # exp(-2 tan psi/2)
    d = 2.0 - e1_b - psi / np.pi * e1_a
    m_a = chi * (mu_a + sin_a * tan_t * (cos_psi * e2_b + sin2_half * e2_a) / d)
    m_b = chi * (mu_b + sin_b * tan_t * (e2_b - sin2_half * e2_a) / d)
    return m_a, m_b, 1.0 - f + f * chi * mu_a / eta_a


@register_jitable
def roughness_core(mu0, mu, cos_g, tan_t):
    """Hapke (1984) macroscopic roughness: effective cosines and the shadowing function.

    Returns ``(mu0_eff, mu_eff, s_over_mu0)`` where ``S(i, e, psi) = s_over_mu0 * mu0``
    is the shadowing function of Hapke (1984), eqs. 46-51 (Hapke 2012, eqs. 12.45-12.55),
    for a mean slope ``theta_bar`` with ``tan_t = tan(theta_bar)``.  The two cases
    ``i <= e`` and ``i >= e`` are blended by a sign weight (they agree at ``i = e``), so
    there is no branch.  ``tan_t = 0`` gives ``(mu0, mu, 1 / mu0)``.
    """
    chi = 1.0 / np.sqrt(1.0 + np.pi * tan_t * tan_t)
    sin0 = np.sqrt(np.maximum(1.0 - mu0 * mu0, 0.0))
    sin1 = np.sqrt(np.maximum(1.0 - mu * mu, 0.0))
    cos_psi = (cos_g - mu0 * mu) / (sin0 * sin1 + _TINY)
    cos_psi = np.minimum(np.maximum(cos_psi, -1.0), 1.0)
    psi = np.arccos(cos_psi)
    eta0, e1_0, e2_0 = _eta(mu0, sin0, tan_t, chi)
    eta1, e1_1, e2_1 = _eta(mu, sin1, tan_t, chi)
    m0_a, m1_a, den_a = rough_cosines(mu0, sin0, eta0, e1_0, e2_0, mu, sin1, e1_1, e2_1,
                                      cos_psi, psi, tan_t, chi)  # i <= e
    m1_b, m0_b, den_b = rough_cosines(mu, sin1, eta1, e1_1, e2_1, mu0, sin0, e1_0, e2_0,
                                      cos_psi, psi, tan_t, chi)  # i >= e
    a = 0.5 * (1.0 + np.sign(mu0 - mu))
    m0 = a * m0_a + (1.0 - a) * m0_b
    m1 = a * m1_a + (1.0 - a) * m1_b
    s_over_mu0 = m1 / eta1 / eta0 * chi * (a / den_a + (1.0 - a) / den_b)
    return m0, m1, s_over_mu0


@register_jitable
def rough_hapke(m0, m1, s_over_mu0, cos_g, w, b0, h, xi):
    """Hapke BRDF (1/sr) from the effective cosines and ``S / mu0`` (Hapke 1984, eq. 52):
    ``w/(4 pi) m0/(m0 + m1) [(1 + B(g)) p(g) + H(m0) H(m1) - 1] S / mu0``."""
    ms = (1.0 + shoe(cos_g, b0, h)) * hg_phase(cos_g, xi)
    ms = ms + h_function(m0, w) * h_function(m1, w) - 1.0
    return w / (4.0 * np.pi) * m0 / (m0 + m1) * ms * s_over_mu0


@register_jitable
def hapke_core(mu0, mu, cos_g, w, b0, h, xi, tan_t):
    """Hapke BRDF (1/sr) with macroscopic roughness, branch-free, for ``mu0, mu > 0``.

    ``f = r_R / mu0`` with ``r_R = r(mu0_eff, mu_eff, g) * S(i, e, psi)`` (Hapke 1984,
    eq. 52); ``r`` is Hapke's (1981) model with the SHOE term of Hapke (1986), a single
    Henyey-Greenstein lobe and the 2002 H functions.  ``tan_t = tan(theta_bar)``.
    """
    m0, m1, s_over_mu0 = roughness_core(mu0, mu, cos_g, tan_t)
    return rough_hapke(m0, m1, s_over_mu0, cos_g, w, b0, h, xi)


def hapke(
    cos_i,
    cos_e,
    cos_g,
    w=HAPKE_MOON["w"],
    b0=HAPKE_MOON["b0"],
    h=HAPKE_MOON["h"],
    xi=HAPKE_MOON["xi"],
    theta_bar_deg=HAPKE_MOON["theta_bar_deg"],
):
    """Hapke BRDF of the Moon (1/sr): bidirectional reflectance ``r`` over ``cos_i``.

    ``r(i, e, g) = w/(4 pi) mu0/(mu0 + mu) [(1 + B(g)) p(g) + H(mu0) H(mu) - 1] S``
    (Hapke 1981, 1984, 1986): shadow-hiding opposition surge ``B(g)``
    (:func:`shoe`), single Henyey-Greenstein lobe ``p(g)`` (:func:`hg_phase`),
    isotropic multiple scattering with the 2002 H functions (:func:`h_function`),
    and the macroscopic roughness correction of Hapke (1984) (``theta_bar_deg = 0``
    switches it off).

    Parameters default to the "average Moon" of Helfenstein & Veverka (1987, Icarus 72,
    342), Table II: ``w = 0.21``, ``h = 0.07``, ``theta_bar = 20 deg``, ``S(0) = 0.71``
    giving ``B0 = S(0) / (w p(0)) = 2.0``; their two-term Legendre phase function is
    replaced by one Henyey-Greenstein lobe of the same back-scatter ``p(0) = 1.68``
    (``xi = -0.167``).  ``tests/test_planet.py`` holds the disk-integrated model to
    Allen's lunar phase law, a flat full Moon and the opposition surge.
    """
    cos_i, cos_e, cos_g = np.broadcast_arrays(
        *(np.asarray(c, dtype=float) for c in (cos_i, cos_e, cos_g))
    )
    ok = (cos_i > 0.0) & (cos_e > 0.0)
    mu0 = np.where(ok, cos_i, 1.0)
    mu = np.where(ok, cos_e, 1.0)
    cg = np.clip(cos_g, -1.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        f = hapke_core(mu0, mu, cg, w, b0, h, xi, np.tan(np.radians(theta_bar_deg)))
    return np.where(ok, f, 0.0)


_MODELS = {"lambert": lambert, "minnaert": minnaert, "hapke": hapke}


def get_brdf(model, **params):
    """The BRDF ``f(cos_i, cos_e, cos_g)`` named by a config's ``brdf.model``.

    ``model`` is one of ``lambert``, ``minnaert`` (param ``k``) or ``hapke`` (params
    ``w``, ``b0``, ``h``, ``xi``, ``theta_bar_deg``); unspecified parameters take the
    literature defaults above.  The returned callable carries ``.model`` and ``.params``
    so that kernels can pick a specialized path (e.g. the exact Lambert integral).
    """
    if model not in _MODELS:
        raise ValueError(f"brdf.model: {model!r} is not one of {', '.join(_MODELS)}")
    func = _MODELS[model]
    if model == "lambert" and params:
        raise ValueError(f"brdf.model lambert takes no parameters, got {sorted(params)}")
    if model == "minnaert":
        unknown = set(params) - {"k"}
    elif model == "hapke":
        unknown = set(params) - set(HAPKE_MOON)
    else:
        unknown = set()
    if unknown:
        raise ValueError(f"brdf.model {model}: unknown parameters {sorted(unknown)}")

    def brdf(cos_i, cos_e, cos_g=None):
        return func(cos_i, cos_e, cos_g, **params)

    brdf.model = model
    brdf.params = dict(params)
    brdf.__doc__ = func.__doc__
    return brdf
