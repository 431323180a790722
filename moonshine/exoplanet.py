"""An unresolved exoplanet: Keplerian orbit, spin, reflected light curve and blind spin.

The planet is a point source: the telescope measures the disk-integrated irradiance
``y(t) = sum_j A[t, j] x_j`` of :mod:`moonshine.transport.planet`, with the star in place
of the Sun.  This module supplies the geometry (directions to the star and to the
observer in the planet's body-fixed frame) and the blind estimate of the spin.

Frames.  *Sky frame*: origin at the star, ``+Z`` toward the observer, ``X, Y`` in the
sky plane.  *Node frame*: ``x`` along the ascending node of the orbit on the sky plane,
``z`` along the orbit normal (the direction of the orbital angular momentum).  The node
frame goes to the sky frame by ``Rx(i)`` (inclination ``i``: 0 face-on, 90 edge-on);
the longitude of the node only turns the sky plane and does not change an unresolved
light curve, so it is not a parameter.  The planet is at (Murray & Dermott 1999,
Eqs. 2.122; Winn 2010, "Transits and Occultations", Eqs. 2-4, with ``Omega = 0``)::

    r = a (1 - e cos E),  E - e sin E = 2 pi (t - t_p) / P   (Kepler's equation)
    f = 2 atan2(sqrt(1 + e) sin(E/2), sqrt(1 - e) cos(E/2)),  u = omega + f
    X = r cos u,  Y = r sin u cos i,  Z = r sin u sin i

so a transit (planet in front of the star) happens at ``u = 90 deg``.  The phase
angle (star-planet-observer) obeys ``cos alpha = -Z / r = -sin u sin i``.

Spin.  The north pole has obliquity ``eps`` (angle from the orbit normal; > 90 deg is
retrograde) and azimuth ``phi`` in the orbital plane, measured from the ascending node
in the direction of motion (``phi = 90 deg`` tilts the pole toward the observer; the
northern summer solstice is at ``u = phi + 180 deg``).  As in the IAU rotation models
(Archinal et al. 2018, Eq. 1 with the orbital plane as reference plane), the body-fixed
frame goes to the node frame by ``Rz(phi + 90) Rx(eps) Rz(W)``, with the prime meridian
angle ``W(t) = W0 + 360 (t - t_0) / P_rot`` measured from the ascending node of the
equator on the orbital plane; ``P_rot`` is the sidereal period.

Light travel time across the orbit (at most ``2 a / c``, 17 min at 1 AU) is ignored:
the simulation and the reconstruction use the same geometry.
"""

import warnings
from dataclasses import dataclass, field

import numpy as np

from .constants import AU_KM, DAY_S, SOLAR_FLUX_1AU, SUN_RADIUS_KM
from .transport.planet import planet_matrix

#: Parsec in km (IAU 2015 Resolution B2: 648000/pi au).
PC_KM = 648_000.0 / np.pi * AU_KM
#: Nominal solar mass parameter GM, km^3/s^2 (IAU 2015 Resolution B3).
GM_SUN_KM3_S2 = 1.3271244e11


# --- orbit --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Orbit:
    """A Keplerian orbit and its star, as seen from ``distance_pc``.

    ``period_days``; ``eccentricity``; ``inclination_deg`` (0 face-on, 90 edge-on);
    ``periastron_deg`` (argument of periastron, from the ascending node);
    ``periastron_jd`` (time of periastron, Julian date on the time scale of the
    light curve); ``semi_major_axis_au`` (None: from Kepler's third law with
    ``star_mass_msun``); ``star_luminosity_lsun`` scales the stellar flux;
    ``star_radius_rsun`` decides when the planet is hidden behind the star.
    """

    period_days: float
    periastron_jd: float
    eccentricity: float = 0.0
    inclination_deg: float = 90.0
    periastron_deg: float = 90.0
    semi_major_axis_au: float | None = None
    star_mass_msun: float = 1.0
    star_luminosity_lsun: float = 1.0
    star_radius_rsun: float = 1.0
    distance_pc: float = 10.0

    @property
    def a_km(self):
        """Semi-major axis, km (Kepler's third law ``a^3 = GM P^2 / 4 pi^2`` if not given)."""
        if self.semi_major_axis_au is not None:
            return self.semi_major_axis_au * AU_KM
        gm = GM_SUN_KM3_S2 * self.star_mass_msun
        return (gm * (self.period_days * DAY_S / (2 * np.pi)) ** 2) ** (1.0 / 3.0)

    @property
    def distance_km(self):
        return self.distance_pc * PC_KM


def eccentric_anomaly(mean_anomaly_rad, e, tol=1e-14, max_iter=60):
    """Solve Kepler's equation ``E - e sin E = M`` (radians, vectorized Newton iteration).

    Starting point ``E0 = M + 0.85 e sign(sin M)`` (Danby 1988, "Fundamentals of
    Celestial Mechanics", Sec. 6.6), which converges for every ``0 <= e < 1``.
    """
    if not 0.0 <= e < 1.0:
        raise ValueError(f"eccentricity must be in [0, 1), got {e}")
    M = np.remainder(np.asarray(mean_anomaly_rad, float), 2 * np.pi)
    E = M + 0.85 * e * np.sign(np.sin(M))
    for _ in range(max_iter):
        dE = (E - e * np.sin(E) - M) / (1.0 - e * np.cos(E))
        E = E - dE
        if np.all(np.abs(dE) < tol):
            break
    return E


def orbit_position(t_jd, orbit):
    """Planet position relative to the star in the sky frame, km, ``(N, 3)``, and ``u`` (rad).

    ``u = omega + f`` is the argument of latitude (see the module docstring).
    """
    t = np.atleast_1d(np.asarray(t_jd, float))
    e = orbit.eccentricity
    E = eccentric_anomaly(2 * np.pi * (t - orbit.periastron_jd) / orbit.period_days, e)
    f = 2.0 * np.arctan2(np.sqrt(1 + e) * np.sin(E / 2), np.sqrt(1 - e) * np.cos(E / 2))
    r = orbit.a_km * (1.0 - e * np.cos(E))
    u = np.radians(orbit.periastron_deg) + f
    inc = np.radians(orbit.inclination_deg)
    pos = np.stack([r * np.cos(u), r * np.sin(u) * np.cos(inc), r * np.sin(u) * np.sin(inc)],
                   axis=-1)
    return pos, u


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(c), np.zeros_like(c)
    return np.stack([np.stack([one, zero, zero], -1), np.stack([zero, c, -s], -1),
                     np.stack([zero, s, c], -1)], -2)


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(c), np.zeros_like(c)
    return np.stack([np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1),
                     np.stack([zero, zero, one], -1)], -2)


# --- spin ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Spin:
    """Rotation of the planet: sidereal ``period_h``, ``obliquity_deg``, ``azimuth_deg``
    of the pole, and the prime meridian angle ``prime_meridian_deg`` at ``epoch_jd``
    (see the module docstring for the angles)."""

    period_h: float
    epoch_jd: float
    obliquity_deg: float = 0.0
    azimuth_deg: float = 0.0
    prime_meridian_deg: float = 0.0


def body_to_sky(t_jd, spin, inclination_deg):
    """Rotation matrices body-fixed -> sky frame, ``(N, 3, 3)``, at TT Julian dates
    ``t_jd``: the spin about the body's pole by the prime-meridian angle
    ``W = prime_meridian + 360 deg (t - epoch) / period`` (sidereal), then the fixed tilt
    of the pole (obliquity, its azimuth on the orbit, and the orbit's inclination)."""
    t = np.atleast_1d(np.asarray(t_jd, float))
    w = np.radians(spin.prime_meridian_deg) + 2 * np.pi * (t - spin.epoch_jd) * 24.0 / (
        spin.period_h)
    fixed = (_rx(np.radians(inclination_deg)) @ _rz(np.radians(spin.azimuth_deg + 90.0))
             @ _rx(np.radians(spin.obliquity_deg)))
    return fixed[None] @ _rz(w)


@dataclass
class Geometry:
    """Star and observer as seen from the planet at each time.

    ``planet_km`` (N, 3): planet from the star, sky frame; ``rotation`` (N, 3, 3):
    body-fixed -> sky; ``star_bf``, ``observer_bf`` (N, 3): unit vectors from the planet
    to the star and to the observer, body-fixed; ``d_star_km``, ``d_obs_km`` (N,);
    ``phase_angle_deg`` (N,); ``u_rad`` (N,): argument of latitude.
    """

    planet_km: np.ndarray
    rotation: np.ndarray
    star_bf: np.ndarray
    observer_bf: np.ndarray
    d_star_km: np.ndarray
    d_obs_km: np.ndarray
    phase_angle_deg: np.ndarray
    u_rad: np.ndarray


def geometry(t_jd, orbit, spin):
    """:class:`Geometry` of ``orbit`` and ``spin`` at the times ``t_jd``."""
    pos, u = orbit_position(t_jd, orbit)
    obs = np.array([0.0, 0.0, orbit.distance_km])
    to_obs = obs[None, :] - pos
    d_obs = np.linalg.norm(to_obs, axis=1)
    d_star = np.linalg.norm(pos, axis=1)
    s_sky = -pos / d_star[:, None]
    o_sky = to_obs / d_obs[:, None]
    R = body_to_sky(t_jd, spin, orbit.inclination_deg)
    cos_a = np.clip(np.sum(s_sky * o_sky, axis=1), -1.0, 1.0)
    return Geometry(pos, R, np.einsum("nji,nj->ni", R, s_sky), np.einsum("nji,nj->ni", R, o_sky),
                    d_star, d_obs, np.degrees(np.arccos(cos_a)), u)


def occulted(planet_km, orbit):
    """Times when the planet is behind the stellar disk (no reflected light reaches us):
    farther than the star (``z < 0``, the observer on +Z) and within ``R_star`` of it
    in projection; ``planet_km`` ``(N, 3)`` in the sky frame, star at the origin."""
    behind = planet_km[:, 2] < 0
    return behind & (np.hypot(planet_km[:, 0], planet_km[:, 1])
                     < orbit.star_radius_rsun * SUN_RADIUS_KM)


def transfer_matrix(t_jd, orbit, spin, grid, radius_km, brdf, out=None, method="auto"):
    """Light-curve transfer matrix ``A`` (N, n_pix), W/m^2 per unit albedo at the observer.

    :func:`moonshine.transport.planet.planet_matrix` (``method`` as there) with the
    star's flux ``SOLAR_FLUX_1AU * L / L_sun`` at 1 AU.
    """
    g = geometry(t_jd, orbit, spin)
    return planet_matrix(g.star_bf, g.observer_bf, g.d_star_km, g.d_obs_km, grid, radius_km,
                         brdf, solar_flux=SOLAR_FLUX_1AU * orbit.star_luminosity_lsun, out=out,
                         method=method)


# --- blind spin: periodogram and marginal likelihood ---------------------------------------

def periodogram(t_jd, y, sigma, period_range_h=(4.0, 200.0), oversample=10, nterms=2,
                trend=None, min_trend=0.05):
    """Generalized Lomb-Scargle periodogram of a light curve (astropy ``LombScargle``).

    ``trend`` (N,): the light curve of a uniform planet (the phase curve); the
    periodogram is then of ``y / trend``, the rotational modulation relative to the
    phase curve, with the points where the trend is below ``min_trend`` of its maximum
    (thin crescents) left out.  Without it the phase curve's slow variation leaks into
    the harmonics.  ``nterms = 2`` fits a fundamental and its first harmonic at each
    frequency, so the peak falls on the rotation frequency even when the light curve's
    second harmonic is strong (two bright continents per turn).  Frequencies in cycles
    per day, on a grid ``1 / (oversample T)`` for a light curve spanning ``T`` days, up
    to ``1 / nterms`` of the Nyquist frequency of the median cadence (so that no fitted
    harmonic aliases).  Returns ``(frequency, power)``.
    """
    from astropy.timeseries import LombScargle

    t = np.asarray(t_jd, float)
    y = np.asarray(y, float)
    dy = np.broadcast_to(np.asarray(sigma, float), t.shape).astype(float)
    if trend is not None:
        trend = np.asarray(trend, float)
        keep = trend > min_trend * trend.max()
        t, y, dy = t[keep], y[keep] / trend[keep], dy[keep] / trend[keep]
    span = max(t.max() - t.min(), 1e-6)
    nyquist = 0.5 / np.median(np.diff(np.sort(t)))
    f_lo = 24.0 / period_range_h[1]
    f_hi = min(24.0 / period_range_h[0], nyquist / nterms)
    shortest = 24.0 * nterms / nyquist  # h: the shortest period whose harmonics do not alias
    if f_hi <= f_lo:
        raise ValueError(f"target.spin.search.period_range_h: {period_range_h[0]:g}-"
                         f"{period_range_h[1]:g} h is shorter than this cadence can sample "
                         f"(from {shortest:.3g} h: {nterms} harmonics under the Nyquist "
                         f"period {24 / nyquist:.3g} h); observe more often or search longer "
                         "periods")
    if f_hi < 24.0 / period_range_h[0]:
        warnings.warn(f"target.spin.search.period_range_h: this cadence samples periods "
                      f"from {shortest:.3g} h only, so the spin search covers "
                      f"{shortest:.3g}-{period_range_h[1]:g} h, not from "
                      f"{period_range_h[0]:g} h", stacklevel=2)
    freq = np.arange(f_lo, f_hi, 1.0 / (oversample * span))
    power = LombScargle(t, y, dy, nterms=nterms).power(freq)
    return freq, power


@dataclass
class SpinFit:
    """Result of :func:`estimate_spin`; angles in degrees, periods in hours."""

    period_h: float
    obliquity_deg: float
    azimuth_deg: float
    log_evidence: float
    strength: float
    apparent_period_h: float
    periodogram: tuple
    period_scan: tuple
    angle_scan: tuple
    n_evaluations: int
    harmonics: tuple = ()
    history: list = field(default_factory=list)
    #: Standard deviations of the fit: period (h), obliquity and azimuth (deg), the root
    #: mean square error under the Laplace peaks of ``modes`` (:func:`mode_mixture`;
    #: with one peak, its :func:`laplace_std`); None where the evidence has no maximum's
    #: curvature.
    std: dict = field(default_factory=dict)
    #: The evidence's peaks described by ``std``, the fit's first: period, obliquity,
    #: azimuth, log evidence and share of their mass (``weight``).
    modes: list = field(default_factory=list)

    def spin(self, template):
        """A :class:`Spin` with the fitted values and ``template``'s gauge (epoch, W0)."""
        return Spin(self.period_h, template.epoch_jd, self.obliquity_deg, self.azimuth_deg,
                    template.prime_meridian_deg)

    def as_dict(self):
        return {"period_h": self.period_h, "obliquity_deg": self.obliquity_deg,
                "azimuth_deg": self.azimuth_deg, "log_evidence": self.log_evidence,
                "strength": self.strength, "apparent_period_h": self.apparent_period_h,
                "n_evaluations": self.n_evaluations,
                **{f"{k}_std": v for k, v in self.std.items()}, "modes": self.modes}


def laplace_std(log_density, x0, steps, target_drop=1.0, n_adapt=4, n_newton=2, full=False):
    """Laplace approximation of ``exp(log_density)`` near ``x0``: ``(x, std)``, the
    maximum polished by Newton steps and ``sqrt(diag((-H)^-1))`` there (Bishop 2006,
    Sec. 4.4), ``H`` the Hessian by central differences; with ``full``, also the log
    density at ``x`` and ``log det (-H)^-1`` (NaN without a maximum), for the peak's mass
    ``exp(log_density(x)) (2 pi)^(n/2) det((-H)^-1)^(1/2)`` (Bishop 2006, Eq. 4.135).

    Each coordinate's step starts at ``steps`` and is rescaled, ``h sqrt(target_drop /
    drop)``, until one step lowers the density by 0.5-2 times ``target_drop``: the
    differences then sample the peak's own width, not a roughness below it (too small a
    step) nor its skew (too large a step); for a quadratic every step is exact.  A Newton
    step ``-H^-1 g`` is kept only if it stays within two steps of ``x`` (a longer one would
    leave the neighbourhood sampled, for another peak) and raises the density (at most
    ``n_newton``).
    ``std`` is NaN where ``-H`` is not positive definite (no maximum, or a direction the
    density ignores)."""
    x, h = np.array(x0, float), np.array(steps, float)
    n, f0 = len(x), log_density(x)
    e = np.eye(n)
    for newton in range(n_newton + 1):
        for i in range(n):
            for _ in range(n_adapt):
                drop = f0 - 0.5 * (log_density(x + h[i] * e[i]) + log_density(x - h[i] * e[i]))
                ratio = target_drop / drop if drop > 0 else 16.0  # flat: widen
                if 0.5 <= ratio <= 2.0:
                    break
                h[i] *= float(np.clip(np.sqrt(ratio), 0.25, 4.0))
        g, H = np.empty(n), np.empty((n, n))
        for i in range(n):
            up, down = log_density(x + h[i] * e[i]), log_density(x - h[i] * e[i])
            g[i], H[i, i] = (up - down) / (2 * h[i]), (up - 2 * f0 + down) / h[i] ** 2
            for j in range(i + 1, n):
                a, b = h[i] * e[i], h[j] * e[j]
                H[i, j] = H[j, i] = (log_density(x + a + b) - log_density(x + a - b)
                                     - log_density(x - a + b)
                                     + log_density(x - a - b)) / (4 * h[i] * h[j])
        try:
            L = np.linalg.cholesky(-H)
        except np.linalg.LinAlgError:
            return (x, np.full(n, np.nan)) + ((f0, np.nan) if full else ())
        std = np.sqrt(np.sum(np.linalg.inv(L) ** 2, axis=0))
        logdet = -2.0 * float(np.sum(np.log(np.diag(L))))
        if newton == n_newton:
            break
        step = np.linalg.solve(-H, g)
        if np.any(np.abs(step) > 2.0 * h):  # beyond the sampled neighbourhood: another peak
            break
        x_new = x + step
        f_new = log_density(x_new)
        if not f_new > f0:
            break
        x, f0 = x_new, f_new
    return (x, std) + ((f0, logdet) if full else ())


def mode_mixture(x_best, modes, wrap=()):
    """Root-mean-square error of reporting ``x_best`` under a mixture of Laplace peaks.

    ``modes``: ``(x, std, log_density, log_det_cov)`` per peak (:func:`laplace_std` with
    ``full``), ``x_best`` among them.  Each peak's posterior mass is its Laplace evidence,
    ``w_k ~ exp(log_density_k + log_det_cov_k / 2)`` (Bishop 2006, Eq. 4.135), and the
    mixture's mean square error about ``x_best`` is ``sum_k w_k (std_k^2 + (x_k -
    x_best)^2)`` per coordinate: the Laplace std itself for a single peak.  Coordinates in
    ``wrap`` are angles in degrees, differenced modulo 360.  Returns ``(rms, weights)``.
    """
    x_best = np.asarray(x_best, float)
    log_w = np.array([f + 0.5 * ld for _, _, f, ld in modes])
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    d = np.array([np.asarray(x, float) - x_best for x, _, _, _ in modes])
    for j in wrap:
        d[:, j] = (d[:, j] + 180.0) % 360.0 - 180.0
    sd = np.array([s for _, s, _, _ in modes])
    return np.sqrt(w @ (sd**2 + d**2)), w


class SpinLikelihood:
    """Gaussian marginal likelihood of a light curve as a function of the spin.

    For a trial spin the light curve is ``y = A(spin) x + n``, ``n ~ N(0, s^2 R)``, with
    the Gaussian derivative prior ``x ~ N(0, (lam Q')^-1)``.  ``R = diag(r^2)`` holds the
    relative noise of each point, ``r = sigma / geomean(sigma)`` (``R = I`` for a scalar
    sigma); the rows of ``A`` and ``y`` are whitened by ``r``, and since
    ``sum log r = 0`` the evidence below is that of the unwhitened data.  With the generalized
    eigen-solution ``AtA v_k = s_k Q' v_k`` (:class:`moonshine.inference.gaussian.
    EvidenceSpectrum`) the log evidence at ``alpha = lam s^2`` is (MacKay 1992;
    Bishop 2006, Eq. 3.86)::

        log p(y | spin, alpha, s) = -fit(alpha) / (2 s^2) + 1/2 sum_k log(alpha / (s_k + alpha))
                                    - n/2 log(2 pi s^2),
        fit(alpha) = y^T y - sum_k c_k^2 / (s_k + alpha),   c = V^T A^T y.

    Both ``s`` and ``alpha`` are set to their maximum-likelihood values (type-II ML):
    ``s^2 = fit / n`` in closed form, ``alpha`` by a grid and a bounded search.  A free
    noise level absorbs the model error of a search grid coarser than the map, which
    would otherwise swamp the known photon noise.  The profile is a function of the spin
    alone; its value is comparable between spins.
    """

    def __init__(self, t_jd, y, sigma, orbit, template, grid, radius_km, brdf):
        from .inference.gaussian import prior_precision
        from .inference.priors import gaussian_precision

        self.t = np.asarray(t_jd, float)
        if len(self.t) == 0:
            raise ValueError("an empty light curve has no spin likelihood")
        sigma = np.broadcast_to(np.asarray(sigma, float), self.t.shape)
        if not np.all(np.isfinite(sigma) & (sigma > 0)):
            raise ValueError("sigma must be positive and finite")
        log_s = np.log(sigma)
        # 1 / r, the whitening weights; exactly 1 for one noise level.
        self.inv_r = np.exp(np.mean(log_s) - log_s) if np.ptp(log_s) > 0 else np.ones_like(log_s)
        self.y = np.asarray(y, float) * self.inv_r
        self.orbit, self.template, self.grid = orbit, template, grid
        self.radius_km, self.brdf = radius_km, brdf
        D, w = grid.differences()
        Q = gaussian_precision(D, w)
        self.Qp, _ = prior_precision(Q)
        self.trace_q = float(Q.diagonal().sum())
        # Rows scaled to unit flux: the evidence is invariant to it, the eigensolver likes it.
        self.scale = 1.0 / max(float(np.max(np.abs(self.y))), 1e-300)
        self.A = np.empty((len(self.t), grid.n_pix))
        self.n_evaluations = 0

    def spin(self, period_h, obliquity_deg, azimuth_deg):
        tp = self.template
        return Spin(float(period_h), tp.epoch_jd, float(obliquity_deg),
                    float(azimuth_deg) % 360.0, tp.prime_meridian_deg)

    def profile(self, A):
        """``(max log evidence, strength)`` for a transfer matrix ``A`` (N, n_pix).

        The fit term is evaluated as an explicit residual,
        ``fit = |y - A m|^2 + alpha m^T Q' m`` with the posterior mean
        ``m = V c / (s + alpha)`` (and ``m^T Q' m = sum_k c_k^2 / (s_k + alpha)^2``):
        the closed form ``y^T y - sum c^2 / (s + alpha)`` loses every digit when the
        data fit to 1e-6 (60 dB) and the prior is nearly improper along the constant map.
        """
        import scipy.linalg as sl
        from scipy.optimize import minimize_scalar

        from .inference.gaussian import AUTO_STRENGTHS

        As = A * (self.scale * self.inv_r)[:, None]
        z = self.y * self.scale
        AtA = As.T @ As
        s, V = sl.eigh(AtA, self.Qp, check_finite=False)
        s = np.clip(s, 0.0, None)
        c = V.T @ (As.T @ z)
        n = len(z)
        unit = np.trace(AtA) / self.trace_q

        def log_ev(log_strength):
            alpha = np.exp(np.atleast_1d(log_strength)) * unit
            h = c[:, None] / (s[:, None] + alpha[None, :])
            resid = z[:, None] - As @ (V @ h)
            fit = np.sum(resid**2, axis=0) + alpha * np.sum(h * h, axis=0)
            logdet = np.sum(np.log(alpha[None, :] / (s[:, None] + alpha[None, :])), axis=0)
            return (0.5 * logdet - 0.5 * n * np.log(fit / n)
                    - 0.5 * n * (1.0 + np.log(2 * np.pi)))

        grid = np.log(AUTO_STRENGTHS[::3])
        vals = log_ev(grid)
        k = int(np.argmax(vals))
        lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
        res = minimize_scalar(lambda g: -log_ev(g)[0], bounds=(lo, hi), method="bounded",
                              options={"xatol": 1e-2})
        best = (-res.fun, res.x) if -res.fun > vals[k] else (vals[k], grid[k])
        # Back to the units of y: p(y) = p(z) scale^n for z = scale y.
        return float(best[0] + n * np.log(self.scale)), float(np.exp(best[1]))

    def __call__(self, period_h, obliquity_deg, azimuth_deg):
        """``(log evidence, strength)`` at a trial spin."""
        transfer_matrix(self.t, self.orbit, self.spin(period_h, obliquity_deg, azimuth_deg),
                        self.grid, self.radius_km, self.brdf, out=self.A)
        self.n_evaluations += 1
        return self.profile(self.A)


def coarser_grid(grid):
    """The map grid of the joint period-pole scan: ``grid`` at half its resolution."""
    from .grids import HealpixGrid, LatLonGrid

    if grid.kind == "healpix":
        return HealpixGrid(max(grid.nside // 2, 1))
    return LatLonGrid(max(grid.n_lon // 2, 4), max(grid.n_lat // 2, 2))


def _local_maxima(ev):
    """Flat indices of the cells of ``ev`` (frequency, obliquity, azimuth) at least as
    high as their neighbours (azimuth wraps), best first, a value (a pole's azimuths)
    once."""
    from scipy.ndimage import maximum_filter

    peak = maximum_filter(ev, size=3, mode=("nearest", "nearest", "wrap"))
    flat = np.flatnonzero((ev == peak).ravel() & np.isfinite(ev.ravel()))
    flat = flat[np.argsort(ev.ravel()[flat])[::-1]]
    _, first = np.unique(ev.ravel()[flat], return_index=True)
    return flat[np.sort(first)]


#: Peaks of the spin's evidence within this of the best one's are described by the
#: stds (:func:`mode_mixture`); a peak 20 nats down holds 2e-9 of the best one's mass.
MODE_NATS = 20.0


def _same_peak(x, mode):
    """Whether the point ``x`` (frequency, obliquity, azimuth) lies within 3 of a Laplace
    peak's stds of its maximum in each coordinate (azimuth modulo 360 deg)."""
    d = np.abs(np.asarray(x) - mode[0])
    d[2] = 180.0 - abs(d[2] % 360.0 - 180.0)
    return bool(np.all(d <= 3.0 * mode[1]))


#: Harmonics of the periodogram's period whose best trial pole comes within this of the
#: best one's log evidence are all searched (:func:`estimate_spin`).
HARMONIC_TIE_NATS = 1000.0


def estimate_spin(t_jd, y, sigma, orbit, template, grid, radius_km, brdf,
                  period_range_h=(4.0, 200.0), obliquity_step_deg=15.0, azimuth_step_deg=45.0,
                  scan_step=0.1, n_starts=3, refine=True, progress=None):
    """Blind spin: the period from the periodogram, then the spin by marginal likelihood.

    ``L(P, eps, phi)`` is the profiled log evidence of :class:`SpinLikelihood`.

    1. ``f_app``: the peak of the two-term periodogram of the light curve relative to
       the phase curve (:func:`periodogram`), or its half or double (each harmonic whose
       best of ten trial poles is within :data:`HARMONIC_TIE_NATS` of the best gets step
       2; the one with the highest joint grid wins).  The apparent photometric frequency
       of reflected light lies between the sidereal and the synodic ones (which differ by
       the orbital frequency ``1/P_orb``), so it fixes the period only to ~``1/P_orb``.
    2. A joint grid over the sidereal frequency (``f_app +- 1.25 / P_orb`` on steps of
       ``scan_step / T``, ``T`` the span of the light curve: a step moves the spin phase
       by ``360 * scan_step`` degrees over the span; above ``f_app - 0.25 / P_orb`` for a
       prograde pole, below ``f_app + 0.25 / P_orb`` for a retrograde one), the obliquity
       (0..180 deg, by ``obliquity_step_deg``) and the azimuth (by
       ``azimuth_step_deg``), evaluated on ``grid`` at half its resolution
       (:func:`coarser_grid`).  Jointly, because at a wrong frequency the ranking of
       poles is meaningless (and the reverse): searching one at the other's guess lands
       in another peak with a log evidence hundreds of nats below the truth's, in three
       of four ordinary spins tried (obliquity 10-45 deg, any azimuth), where the joint
       grid's best cell was next to the truth in all four.
    3. The pole grid on ``grid`` itself at the frequency of the joint grid's best local
       maximum, then (``refine``) Nelder-Mead on (frequency, obliquity, azimuth) on
       ``grid`` from the ``n_starts`` best local maxima of each grid, restarted on a
       smaller simplex while that gains; the highest evidence wins.
    4. (``refine``) Lines through the best point in azimuth (+- two grid steps) and
       obliquity (+- one), on steps of a fifteenth of the grid's, for a narrower peak
       beside it; a fine climb from a line's best if it is higher, at most twice.

    ``template`` (a :class:`Spin`) supplies the gauge that a light curve cannot fix: the
    epoch and the prime meridian angle (the longitude origin of the map); its period and
    pole only set the reference orientation of the uniform-planet trend.
    ``y``, ``sigma``: the light curve and its noise std (scalar or per point), in the
    units of :func:`transfer_matrix`.  ``progress(n)`` is called per evaluation.
    Returns a :class:`SpinFit`.
    """
    from scipy.optimize import minimize

    t = np.asarray(t_jd, float)
    span = t.max() - t.min()
    like = SpinLikelihood(t, y, sigma, orbit, template, grid, radius_km, brdf)
    coarse = SpinLikelihood(t, y, sigma, orbit, template, coarser_grid(grid), radius_km, brdf)
    # The phase curve of a uniform planet does not depend on the spin.
    trend = transfer_matrix(t, orbit, template, grid, radius_km, brdf).sum(axis=1)
    freq, power = periodogram(t, y, sigma, period_range_h, trend=trend)
    f_peak = float(freq[np.argmax(power)])
    history = []
    bar = progress or (lambda n=1: None)

    def score(f, eps, phi, like=like):
        val, strength = like(24.0 / f, eps, phi)
        history.append((float(f), float(eps), float(phi), val, strength))
        bar(1)
        return val

    obliquities = np.arange(0.0, 180.0 + 1e-9, obliquity_step_deg)
    azimuths = np.arange(0.0, 360.0 - 1e-9, azimuth_step_deg)
    step = scan_step / span
    n_half = int(np.ceil(1.25 / orbit.period_days / step))
    margin = 0.25 / orbit.period_days

    def pole_grid(f, like, rows=slice(None)):
        """Log evidence (obliquity, azimuth) at frequency ``f``, -inf off ``rows``."""
        ev = np.full((len(obliquities), len(azimuths)), -np.inf)
        for a in np.arange(len(obliquities))[rows]:
            for b, phi in enumerate(azimuths):
                if obliquities[a] in (0.0, 180.0) and b > 0:  # a pole on the orbit normal
                    ev[a, b] = ev[a, 0]                        # has no azimuth
                else:
                    ev[a, b] = score(f, obliquities[a], phi, like=like)
        return ev

    def joint_grid(f_app):
        f_scan = f_app + step * np.arange(-n_half, n_half + 1)
        f_scan = f_scan[f_scan > 0]
        # The synodic frequency is the sidereal one -1/P_orb (prograde) or +1/P_orb
        # (retrograde), and the apparent one lies between them.
        def rows(f):
            return ~(((obliquities < 90.0) & (f < f_app - margin))
                     | ((obliquities > 90.0) & (f > f_app + margin)))

        return f_scan, np.stack([pole_grid(f, coarse, rows(f)) for f in f_scan])

    # A two-term periodogram also peaks at half the rotation frequency (whose harmonic is
    # the rotation), and at twice it for a planet with a strong second harmonic.  The
    # evidence at a few poles rules out a harmonic only by far: between f/2 and f it
    # differed by 30-90 nats where the true spin is 5,000 above both, so every harmonic
    # within HARMONIC_TIE_NATS of the best gets the joint grid.
    probe = ((0.0, 0.0), (180.0, 0.0)) + tuple((eps, phi) for eps in (45.0, 135.0)
                                               for phi in (0.0, 90.0, 180.0, 270.0))
    candidates = [f for f in (f_peak / 2, f_peak, 2 * f_peak) if freq[0] <= f <= freq[-1]]
    harmonic_ev = [max(score(f, eps, phi) for eps, phi in probe) for f in candidates]
    grids = {f: joint_grid(f) for f, v in zip(candidates, harmonic_ev, strict=True)
             if v >= max(harmonic_ev) - HARMONIC_TIE_NATS}
    f_app = max(grids, key=lambda f: np.max(grids[f][1]))
    f_scan, ev = grids[f_app]
    edge = 2.0 * (freq[1] - freq[0]) if len(freq) > 1 else 0.0  # two grid steps
    if f_app - freq[0] < edge or freq[-1] - f_app < edge:
        warnings.warn(f"the light curve's period {24.0 / f_app:.4g} h is at the edge of the "
                      f"periods searched ({24.0 / freq[-1]:.3g}-{24.0 / freq[0]:.4g} h): the "
                      "spin may lie outside them (target.spin.search.period_range_h)",
                      stacklevel=2)
    peaks = [np.unravel_index(k, ev.shape) for k in _local_maxima(ev)[:n_starts]]
    # The poles at the best peak's frequency on the search map itself: its peaks may lie
    # a coarse cell away from the half-resolution map's.
    f_best = f_scan[peaks[0][0]]
    ev1 = pole_grid(f_best, like)
    cells = [np.unravel_index(k, ev1.shape) for k in _local_maxima(ev1[None])[:n_starts]]
    starts = [(f_scan[i], obliquities[a], azimuths[b]) for i, a, b in peaks]
    starts += [(f_best, obliquities[a], azimuths[b]) for a, b in cells
               if (f_best, obliquities[a], azimuths[b]) not in starts]
    a, b = cells[0]
    best, best_val = np.array([f_best, obliquities[a], azimuths[b]]), float(ev1[a, b])
    scale0 = np.array([step, obliquity_step_deg / 2, azimuth_step_deg / 2])
    def climb(start, shrinks=(1.0, 0.25, 0.0625)):
        """Nelder-Mead from ``start``: ``(point, log evidence)``.  The peak is narrow (a
        degree at 60 dB) and a simplex collapses short of it: restarted on a finer simplex
        from where it stopped, while that gains."""
        start, val = np.array(start), -np.inf
        for shrink in shrinks:
            scale = scale0 * shrink

            def point(p, start=start, scale=scale):
                return (start[0] + p[0] * scale[0],
                        float(np.clip(start[1] + p[1] * scale[1], 0.0, 180.0)),
                        start[2] + p[2] * scale[2])

            res = minimize(lambda p, point=point: -score(*point(p)), np.zeros(3),
                           method="Nelder-Mead",
                           options={"xatol": 0.02, "fatol": 0.5, "maxfev": 60,
                                    "initial_simplex": np.vstack([np.zeros(3), np.eye(3)])})
            if -res.fun <= val + 0.5:
                break
            start, val = np.array(point(res.x)), float(-res.fun)
        return start, val

    ends = [(best, best_val)]  # where each refinement stopped
    for start in starts if refine else ():
        ends.append(climb(start))
        if ends[-1][1] > best_val:
            best, best_val = ends[-1]
    # At 60 dB over a year the true spin can be a needle a few degrees wide, 1,000s of
    # nats above the valleys around it, next to the peak climbed (82 h, obliquity 130:
    # peaks at azimuths 217.5 and 235, 3 deg wide): lines through the best point in
    # azimuth (+- two grid steps) and obliquity (+- one), on steps of 1/15 of the grid's,
    # and a fine climb from a line's best while that gains.
    az_line = np.arange(-30, 31) * azimuth_step_deg / 15.0
    obl_line = np.arange(-15, 16) * obliquity_step_deg / 15.0
    for _ in range(2 if refine else 0):
        f0, e0, p0 = best
        line = [(f0, e0, p0 + d) for d in az_line if d != 0]
        line += [(f0, e0 + d, p0) for d in obl_line if d != 0 and 0.0 <= e0 + d <= 180.0]
        vals = [score(*p) for p in line]
        k = int(np.argmax(vals))
        if vals[k] <= best_val + 0.5:
            break
        ends.append(climb(line[k], shrinks=(0.0625, 0.015625)))
        best, best_val = max((best, best_val), ends[-1], key=lambda e: e[1])
    f, eps, phi = best

    # The uncertainty: the profiled evidence as a likelihood of the spin (flat prior).
    # An obliquity past a pole is the pole at the opposite azimuth, so the steps may cross
    # it; at the pole itself the azimuth means nothing and only the period is described.
    def pole(p):
        eps = abs(p[1]) if p[1] <= 180.0 else 360.0 - p[1]
        return np.array([p[0], eps, (p[2] + (180.0 if eps != p[1] else 0.0)) % 360.0])

    def log_ev(p):
        return like(24.0 / p[0], *pole(p)[1:])[0]

    steps = (0.002 / span, 0.5, 1.0)
    x, sd, log_f, log_det = laplace_std(log_ev, best, steps, full=True)
    modes = []
    if np.all(np.isfinite(sd)):
        modes = [(pole(x), sd, log_f, log_det)]
        f, eps, phi = modes[0][0]
        # Other peaks the refinements ended on, each with its own Laplace peak: a light
        # curve that hardly fixes the pole (weeks of data, a coarse search map) has many
        # within a few nats, and the one peak's curvature would claim a precision the data
        # do not have (20 days every 4 h: obliquity 7.2 +- 0.03 deg, the truth 23.44).
        for p, v in sorted(ends, key=lambda e: -e[1]):
            if v >= log_f - MODE_NATS and not any(_same_peak(pole(p), m) for m in modes):
                xk, sdk, fk, ldk = laplace_std(log_ev, p, steps, full=True)
                if np.all(np.isfinite(sdk)) and not any(_same_peak(pole(xk), m) for m in modes):
                    modes.append((pole(xk), sdk, fk, ldk))
        sd, weights = mode_mixture(modes[0][0], modes, wrap=(2,))
    else:
        x1, sd1 = laplace_std(lambda p: log_ev([p[0], eps, phi]), [f], (0.002 / span,))
        f, sd = x1[0], np.array([sd1[0], np.nan, np.nan])
    best_val, strength = like(24.0 / f, eps, phi)
    std = {"period_h": float(24.0 * sd[0] / f**2), "obliquity_deg": float(sd[1]),
           "azimuth_deg": float(sd[2])}
    std = {k: (v if np.isfinite(v) else None) for k, v in std.items()}
    peaks_found = [{"period_h": float(24.0 / m[0][0]), "obliquity_deg": float(m[0][1]),
                    "azimuth_deg": float(m[0][2]), "log_evidence": float(m[2]),
                    "weight": float(w)} for m, w in zip(modes, weights, strict=True)] \
        if modes else []
    if len(modes) > 1 and weights[0] < 0.95:
        warnings.warn(f"the spin's evidence has {len(modes)} peaks within {MODE_NATS:g} nats "
                      f"of the best, which holds {100 * weights[0]:.0f}% of their mass: the "
                      "stds span them (spin_fit.modes)", stacklevel=2)
    return SpinFit(period_h=float(24.0 / f), obliquity_deg=float(eps),
                   azimuth_deg=float(phi % 360.0), log_evidence=best_val, strength=strength,
                   apparent_period_h=24.0 / f_app, periodogram=(freq, power),
                   harmonics=(24.0 / np.array(candidates), np.array(harmonic_ev)),
                   period_scan=(24.0 / f_scan, np.array([ev[:, a, b] for _, a, b in peaks]),
                                [(float(obliquities[a]), float(azimuths[b]))
                                 for _, a, b in peaks]),
                   angle_scan=(obliquities, azimuths, ev1),
                   n_evaluations=like.n_evaluations + coarse.n_evaluations,
                   history=history, std=std, modes=peaks_found)
