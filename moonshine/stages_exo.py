"""Stages of exoplanet experiments: kind ``planet`` with ``target.orbit`` and ``target.spin``.

An exoplanet experiment is a planet experiment whose geometry comes from a Keplerian
orbit and a spin model (:mod:`moonshine.exoplanet`) instead of the JPL ephemeris.  The
ephemeris stage writes the datasets the planet stages read, under the same names
(``<body>_km``, ``sun_from_<body>_km`` with the star as the "Sun", ``observer_km``,
``<body>_rot`` body-fixed -> sky frame, ``phase_angle_deg``), so the planet kind's
transfer, observe, reconstruct and report stages (:mod:`moonshine.stages_planet`) run
unchanged.  ``target.body`` names the planet's twin (``earth``, ``mars``): its radius.

Each stage of the planet kind that needs to differ is replaced by a switch that runs
the planet version when ``target.orbit`` is absent (with the planet version's cache
fields, so the keys of Mars experiments do not change) and the exoplanet version here
when it is present:

* ``ephemeris``: orbit and spin geometry at the experiment's instants (TT);
* ``observability``: every instant is plausible unless the planet is behind the star;
* ``transfer``: the planet transfer, scaled by the star's luminosity, plus the rows'
  times (``row_jd_tt``) for the blind spin fit;
* ``reconstruct``: with ``target.spin.known: false``, the spin is estimated from the
  light curve of each run (:func:`moonshine.exoplanet.estimate_spin`, on the first band)
  and the map reconstructed with it; otherwise the planet version;
* ``report``: the planet report, then orbit, identifiability and spin-fit figures and
  metrics added to the published folder.
"""

import json
from dataclasses import dataclass

import numpy as np

from . import exoplanet as X
from . import stages as S
from . import stages_planet as P
from .constants import RADIUS_KM
from .pipeline import STAGES, Stage, folder_field, section_fields

KIND = "planet"


def is_exoplanet(exp):
    return exp.target.orbit is not None


def _jd_tt(utc_iso):
    from .config import parse_utc
    from .ephemeris import timescale

    return float(timescale().from_datetime(parse_utc(utc_iso)).tt)


def orbit_of(exp):
    """The experiment's :class:`moonshine.exoplanet.Orbit` (times as JD TT)."""
    o = exp.target.orbit
    return X.Orbit(period_days=o.period_days, periastron_jd=_jd_tt(o.periastron_time),
                   eccentricity=o.eccentricity, inclination_deg=o.inclination_deg,
                   periastron_deg=o.periastron_deg, semi_major_axis_au=o.semi_major_axis_au,
                   star_mass_msun=o.star_mass_msun, star_luminosity_lsun=o.star_luminosity_lsun,
                   star_radius_rsun=o.star_radius_rsun, distance_pc=o.distance_pc)


def spin_of(exp, first_jd):
    """The configured (true) :class:`moonshine.exoplanet.Spin`; epoch default: ``first_jd``."""
    s = exp.target.spin
    epoch = _jd_tt(s.epoch) if s.epoch is not None else float(first_jd)
    return X.Spin(period_h=s.period_h, epoch_jd=epoch, obliquity_deg=s.obliquity_deg,
                  azimuth_deg=s.azimuth_deg, prime_meridian_deg=s.prime_meridian_deg)


def radius_km(exp):
    return RADIUS_KM[exp.target.body]


# --- the switch between the planet and the exoplanet version of a stage ------------------

@dataclass
class _Switch(Stage):
    """A planet-kind stage whose ``run`` switches to the exoplanet version for experiments
    with ``target.orbit`` (``exo_sections`` then make its cache fields)."""

    base: Stage = None
    exo_sections: tuple = ()
    blind_version: str = "1"

    def fields(self, exp):
        if not is_exoplanet(exp):
            return self.base.fields(exp)
        data = section_fields(exp, self.exo_sections)
        data.update(kind=exp.kind, target_body=exp.target.body, exoplanet=True)
        if self.blind_version != "1" and not exp.target.spin.known:  # other keys stay
            data["blind_version"] = self.blind_version
        return data


def _exoplanet_stage(name, sections, blind_version="1"):
    """Register ``fn`` as the exoplanet version of the planet kind's stage ``name``;
    ``blind_version`` changes the keys of blind-spin experiments (``target.spin.known:
    false``) only."""
    def register(fn):
        base = STAGES[(KIND, name)] if (KIND, name) in STAGES else STAGES[(None, name)]

        def run(ctx, out):
            return (fn if is_exoplanet(ctx.exp) else base.run)(ctx, out)

        STAGES[(KIND, name)] = _Switch(base.name, base.version, base.upstream, base.sections,
                                       run, base=base, exo_sections=tuple(sections),
                                       blind_version=blind_version)
        return fn
    return register


# --- ephemeris and observability ---------------------------------------------------------

def _instants(exp):
    from .config import time_offsets
    from .ephemeris import utc_offsets, utc_strings

    epoch, seconds = time_offsets(exp)
    t = utc_offsets(epoch, seconds)
    return np.atleast_1d(t.tt), np.atleast_1d(utc_strings(t)).astype("S20")


@_exoplanet_stage("ephemeris", sections=("time", "target.orbit", "target.spin"))
def exo_ephemeris_stage(ctx, out):
    exp = ctx.exp
    jd, utc = _instants(exp)
    orbit = orbit_of(exp)
    spin = spin_of(exp, jd[0])
    g = X.geometry(jd, orbit, spin)
    body = exp.target.body
    out["jd_tt"] = jd
    out["utc"] = utc
    out[f"{body}_km"] = g.planet_km
    out[f"sun_from_{body}_km"] = -g.planet_km
    out["observer_km"] = np.tile([0.0, 0.0, orbit.distance_km], (len(jd), 1))
    out[f"{body}_rot"] = g.rotation
    out["phase_angle_deg"] = g.phase_angle_deg
    out["illuminated_fraction"] = 0.5 * (1.0 + np.cos(np.radians(g.phase_angle_deg)))
    out["argument_of_latitude_deg"] = np.degrees(g.u_rad) % 360.0
    out["star_distance_km"] = g.d_star_km
    # Angular separation from the star on the sky, milliarcseconds.
    out["separation_mas"] = np.degrees(np.hypot(g.planet_km[:, 0], g.planet_km[:, 1])
                                       / orbit.distance_km) * 3.6e6
    out["occulted"] = X.occulted(g.planet_km, orbit)
    out.attrs["target"] = body
    out.attrs["observer"] = f"point source at {orbit.distance_pc:g} pc (+Z of the sky frame)"
    out.attrs["geocentric"] = False
    out.attrs["orbit"] = json.dumps({**vars(orbit), "a_au": orbit.a_km / X.AU_KM})
    out.attrs["spin"] = json.dumps(vars(spin))
    out.attrs["units"] = json.dumps({"positions": "km, sky frame, star at the origin, +Z to "
                                                  "the observer",
                                     "rotations": "body-fixed -> sky frame", "angles": "deg",
                                     "jd_tt": "days (TT)"})
    out.attrs["summary"] = (f"{len(jd)} instants of an orbit of {orbit.period_days:g} d "
                            f"(a = {orbit.a_km / X.AU_KM:.3f} AU, i = "
                            f"{orbit.inclination_deg:g} deg), phase angle "
                            f"{g.phase_angle_deg.min():.0f}-{g.phase_angle_deg.max():.0f} deg")


#: Reason code of an instant when the planet is behind the stellar disk.
BEHIND_STAR = 4


@_exoplanet_stage("observability", sections=("time", "target.orbit"))
def exo_observability_stage(ctx, out):
    from .observability import night_bins

    exp, eph = ctx.exp, ctx.inputs["ephemeris"]
    behind = eph["occulted"][:]
    mask = ~behind
    gap = S.night_gap_days(exp)
    bins = night_bins(eph["jd_tt"][:], mask, gap)
    out["mask"] = mask
    out["reason"] = np.where(mask, 0, BEHIND_STAR).astype(np.int8)
    out["bin"] = bins
    out.attrs["reasons"] = json.dumps({0: "observable", BEHIND_STAR: "behind_star"})
    out.attrs["n_observable"] = int(mask.sum())
    out.attrs["n_behind_star"] = int(behind.sum())
    out.attrs["n_nights"] = int(bins.max() + 1) if mask.any() else 0
    out.attrs["horizon"] = "none (a point source in space)"
    out.attrs["limits"] = json.dumps({"behind_star": "projected separation < stellar radius"})
    out.attrs["night_rule"] = (f"a new visit starts after a gap of more than {gap * 24:.2f} h "
                               "between kept instants")
    out.attrs["summary"] = S.observability_summary(out.attrs)


# --- transfer ----------------------------------------------------------------------------

@_exoplanet_stage("transfer", sections=("grid", "target", "scene.brdf"))
def exo_transfer_stage(ctx, out):
    base = STAGES[(KIND, "transfer")].base
    base.run(ctx, out)  # scaled by the star's luminosity there
    eph = ctx.inputs["ephemeris"]
    out["row_jd_tt"] = eph["jd_tt"][:][out["time_index"][:]]
    out.attrs["unit"] = "W m^-2 per unit albedo (disk-integrated irradiance at the observer)"


# --- reconstruct: blind spin -------------------------------------------------------------

def _fit_inputs(exp, tr):
    from .brdf import get_brdf

    jd = tr["row_jd_tt"][:]
    orbit = orbit_of(exp)
    true = spin_of(exp, _instants(exp)[0][0])  # the ephemeris stage's epoch default
    # Only the gauge a light curve cannot fix (epoch, prime meridian: the map's longitude
    # origin) comes from the configured spin; period and pole are a fixed reference that
    # the fit replaces, so the blind search never sees the true spin.
    template = X.Spin(24.0, true.epoch_jd, 0.0, 0.0, true.prime_meridian_deg)
    brdf = get_brdf(exp.scene.brdf.model, **exp.scene.brdf.params)
    return jd, orbit, template, brdf


@_exoplanet_stage("reconstruct", sections=("reconstruction", "grid", "target", "scene.brdf"),
                  blind_version="6")
def exo_reconstruct_stage(ctx, out):
    exp = ctx.exp
    base = STAGES[(KIND, "reconstruct")].base
    if exp.target.spin.known:
        return base.run(ctx, out)
    tr, ob = ctx.inputs["transfer"], ctx.inputs["observe"]
    grid = exp.grid.build()
    search = exp.target.spin.search
    search_grid = search.grid.build()
    jd, orbit, template, brdf = _fit_inputs(exp, tr)
    bands = exp.scene.bands
    runs = P.runs_of(tr, ob)
    rows_of = P.sampling_rows(tr)
    x_hat = np.zeros((len(runs), len(bands), grid.n_pix))
    x_std = np.zeros_like(x_hat)
    n_used = np.zeros((len(runs), len(bands)), np.int64)
    diags, fits = [], []
    bar = ctx.progress("spin fit", len(runs), unit="runs")
    for r, (s, k, desc) in enumerate(runs):
        rows = rows_of[s]
        y, sig = P.run_data(ob, s, k, rows)
        ok0 = np.isfinite(y[0]) & np.isfinite(sig[0]) & (sig[0] > 0)
        if ok0.sum() < 10:
            raise ValueError(f"run {desc}: {int(ok0.sum())} usable points are too few to fit "
                             "the spin")
        fit = X.estimate_spin(jd[rows][ok0], y[0][ok0], sig[0][ok0], orbit, template,
                              search_grid, radius_km(exp), brdf,
                              period_range_h=tuple(search.period_range_h),
                              obliquity_step_deg=search.obliquity_step_deg,
                              azimuth_step_deg=search.azimuth_step_deg)
        A_hat = X.transfer_matrix(jd[rows], orbit, fit.spin(template), grid, radius_km(exp),
                                  brdf)
        run_diag = []
        for b in range(len(bands)):
            ok = np.isfinite(y[b]) & np.isfinite(sig[b]) & (sig[b] > 0)
            ne = P.band_normal_equations(A_hat, np.flatnonzero(ok), y[b][ok], sig[b][ok])
            xh, xs, d = S.solve(ne, grid, exp.reconstruction)
            x_hat[r, b], x_std[r, b] = xh[0], xs[0]
            n_used[r, b] = int(ok.sum())
            run_diag.append(d)
        diags.append(run_diag)
        fits.append(fit.as_dict())
        if r == 0:
            _write_fit(out, fit, A_hat @ x_hat[0, 0])
        bar.update()
    bar.close()
    P.write_runs(out, x_hat, x_std, n_used, runs, diags)
    out.attrs["spin_fits"] = json.dumps(S._json_safe(fits))
    f0 = fits[0]
    out.attrs["summary"] = (f"blind spin: P = {f0['period_h']:.5f} h, obliquity "
                            f"{f0['obliquity_deg']:.1f} deg, azimuth {f0['azimuth_deg']:.0f} "
                            f"deg ({f0['n_evaluations']} likelihood evaluations); "
                            f"{exp.reconstruction.prior} prior")


def _write_fit(out, fit, y_fit):
    freq, power = fit.periodogram
    out["periodogram_freq_per_day"] = freq
    out["periodogram_power"] = power
    periods, scans, starts = fit.period_scan
    out["period_scan_h"] = periods
    out["period_scan_log_evidence"] = scans
    out["period_scan_starts_deg"] = np.array(starts, float).reshape(-1, 2)
    obl, az, ev = fit.angle_scan
    out["angle_scan_obliquity_deg"] = obl
    out["angle_scan_azimuth_deg"] = az
    out["angle_scan_log_evidence"] = ev
    out["y_fit"] = y_fit


# --- report: the planet report plus orbit, identifiability and spin figures --------------

@_exoplanet_stage("report", sections=("output", "target"))
def exo_report_stage(ctx, out):
    """The planet report, staged inside this one's folder, plus the orbit, the spin fit
    and (blind) the identifiability at the fitted spin: one atomic publish."""

    from .identifiability import resolution_figure

    base = STAGES[(KIND, "report")].base
    exp = ctx.exp
    eph, tr, rc = (ctx.inputs[n] for n in ("ephemeris", "transfer", "reconstruct"))
    grid = exp.grid.build()

    def build(tmp):
        blind = "spin_fits" in rc.attrs
        # A blind light_curve.png would predict with A at the true spin; light_curve_fit.png
        # replaces it.
        metrics = S.staged_report(base.run, ctx, None, tmp, "planet",
                                  skip=("light_curve.png",) if blind else ())
        spin_true = json.loads(eph.attrs["spin"])
        metrics.update(orbit=json.loads(eph.attrs["orbit"]), spin_true=spin_true)
        ident = None
        if blind:
            fits = json.loads(rc.attrs["spin_fits"])
            f0 = fits[0]
            metrics["spin_fit"] = {
                **f0, "period_error_percent": 100.0 * (f0["period_h"] / spin_true["period_h"]
                                                       - 1),
                "obliquity_error_deg": f0["obliquity_deg"] - spin_true["obliquity_deg"],
                "azimuth_error_deg": (f0["azimuth_deg"] - spin_true["azimuth_deg"] + 180)
                % 360 - 180}
            fit = metrics["spin_fit"]
            # The errors in units of the fit's own (Laplace) std: ~N(0, 1) if it is honest.
            for key, err in (("period", fit["period_h"] - spin_true["period_h"]),
                             ("obliquity", fit["obliquity_error_deg"]),
                             ("azimuth", fit["azimuth_error_deg"])):
                std = fit.get(f"{key}_{'h' if key == 'period' else 'deg'}_std")
                fit[f"{key}_z"] = err / std if std else None
            if len(fits) > 1:
                metrics["spin_fits"] = fits
            # The planet report left it out: A must be at the fitted spin.
            ob = ctx.inputs["observe"]
            ident = P.identifiability(grid, ob, P.runs_of(tr, ob), P.sampling_rows(tr),
                                      json.loads(rc.attrs["diagnostics"]),
                                      list(exp.scene.bands), _fitted_transfer(exp, tr, rc))
        if ident is not None:
            metrics["identifiability"] = {**ident[1], "spin": "fitted"}
        if exp.output.figures:
            figs = tmp / "figures"
            _orbit_figure(figs / "orbit.png", eph, tr)
            if ident is not None:
                resolution_figure(figs / "resolution.png", grid, ident[0],
                                  title="at the fitted spin: ")
            if "periodogram_power" in rc:
                _spin_figure(figs / "spin_fit.png", rc, metrics["spin_fit"], spin_true)
                _fit_light_curve(figs / "light_curve_fit.png", eph, tr, ctx.inputs["observe"],
                                 rc)
        return metrics

    S.publish(ctx.results_dir, build, ctx.exp.name, field=folder_field(ctx.exp))


def _fitted_transfer(exp, tr, rc):
    """``transfer_rows(r, rows)``: run ``r``'s rows of ``A`` at that run's fitted spin."""
    jd, orbit, template, brdf = _fit_inputs(exp, tr)
    fits = json.loads(rc.attrs["spin_fits"])
    grid = exp.grid.build()

    def transfer_rows(r, rows):
        f = fits[r]
        spin = X.Spin(f["period_h"], template.epoch_jd, f["obliquity_deg"], f["azimuth_deg"],
                      template.prime_meridian_deg)
        return X.transfer_matrix(jd[rows], orbit, spin, grid, radius_km(exp), brdf)

    return transfer_rows


def _days(eph, tr):
    jd = tr["row_jd_tt"][:]
    return jd - eph["jd_tt"][0]


def _orbit_figure(path, eph, tr):
    import matplotlib.pyplot as plt

    from . import plots

    d = _days(eph, tr)
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.4), constrained_layout=True)
    axes[0].plot(d, tr["phase_angle_deg"][:], ".", ms=1.5)
    axes[0].set_ylabel("phase angle (deg)", fontsize=8)
    axes[1].plot(d, tr["sub_observer_lat_deg"][:], ".", ms=1.5, label="sub-observer")
    axes[1].plot(d, tr["sub_solar_lat_deg"][:], ".", ms=1.5, label="sub-stellar")
    axes[1].set_ylabel("latitude (deg)", fontsize=8)
    axes[1].legend(fontsize=7, markerscale=5)
    ti = tr["time_index"][:]
    axes[2].plot(d, eph["separation_mas"][:][ti], ".", ms=1.5)
    axes[2].set_ylabel("separation from the star (mas)", fontsize=8)
    for ax, title in zip(axes, ("phase angle", "sub-observer and sub-stellar latitude",
                                "projected separation"), strict=True):
        ax.set_xlabel("days from the first instant", fontsize=8)
        ax.set_title(title, fontsize=9)
        ax.tick_params(labelsize=7)
    plots.save(fig, path)


def _spin_figure(path, rc, fit, truth):
    import matplotlib.pyplot as plt

    from . import plots

    fig, axes = plt.subplots(1, 3, figsize=(16, 3.6), constrained_layout=True)
    f, p = rc["periodogram_freq_per_day"][:], rc["periodogram_power"][:]
    axes[0].plot(f, p, lw=0.7)
    f_sid = 24.0 / truth["period_h"]
    axes[0].axvline(f_sid, color="k", ls=":", lw=1, label=f"true sidereal {f_sid:.4f} /d")
    axes[0].axvline(24.0 / fit["apparent_period_h"], color="tab:red", lw=0.8, ls="--",
                    label=f"chosen {24.0 / fit['apparent_period_h']:.4f} /d")
    axes[0].set_xlabel("frequency (cycles per day)", fontsize=8)
    axes[0].set_ylabel("power (two-term, relative to the phase curve)", fontsize=8)
    axes[0].set_title(f"periodogram: apparent period {fit['apparent_period_h']:.4f} h", fontsize=9)
    axes[0].legend(fontsize=7)
    per, scans = rc["period_scan_h"][:], rc["period_scan_log_evidence"][:]
    starts = rc["period_scan_starts_deg"][:]
    for s, (eps, phi) in zip(scans, starts, strict=True):
        axes[1].plot(per, s - scans.max(), ".-", ms=3, lw=0.7,
                     label=f"obliquity {eps:.0f}, azimuth {phi:.0f}")
    axes[1].axvline(truth["period_h"], color="k", ls=":", lw=1)
    axes[1].axvline(fit["period_h"], color="tab:red", lw=1)
    # Scale to the cells searched: a pole's frequencies outside its sense's are -inf.
    low = max(float(np.min((scans - scans.max())[np.isfinite(scans)])), -5e4)
    axes[1].set_ylim(1.05 * low - 1.0, 0.05 * -low + 1.0)
    axes[1].set_xlabel("sidereal period (h)", fontsize=8)
    axes[1].set_ylabel("log evidence - max", fontsize=8)
    pm = f" +- {fit['period_h_std']:.1g}" if fit.get("period_h_std") else ""
    axes[1].set_title(f"period scan (half-resolution map): fit {fit['period_h']:.5f}{pm} h "
                      f"(error {fit['period_error_percent']:+.4f}%)", fontsize=9)
    axes[1].legend(fontsize=6)
    obl, az = rc["angle_scan_obliquity_deg"][:], rc["angle_scan_azimuth_deg"][:]
    ev = rc["angle_scan_log_evidence"][:]
    h_az, h_obl = 0.5 * (az[1] - az[0]), 0.5 * (obl[1] - obl[0])
    im = axes[2].imshow(np.maximum(ev - ev.max(), -2e4), origin="lower", aspect="auto",
                        extent=(az[0] - h_az, az[-1] + h_az, obl[0] - h_obl, obl[-1] + h_obl),
                        cmap="viridis")
    axes[2].plot(fit["azimuth_deg"], fit["obliquity_deg"], "rx", ms=8, mew=2, label="fit")
    axes[2].plot(truth["azimuth_deg"], truth["obliquity_deg"], "o", mfc="none", mec="w", ms=13,
                 mew=1.5, label="true")  # a ring: the fit's cross stays visible inside it
    others = fit.get("modes", [])[1:]
    if others:  # the other peaks the stds describe, with their share of the mass
        axes[2].plot([m["azimuth_deg"] for m in others], [m["obliquity_deg"] for m in others],
                     "o", mfc="none", mec="tab:red", ms=8, label="other peaks (mass)")
        for m in others:
            axes[2].annotate(f"{m['weight']:.0%}", (m["azimuth_deg"], m["obliquity_deg"]),
                             xytext=(5, 5), textcoords="offset points", fontsize=7,
                             color="tab:red")
    axes[2].set_xlabel("azimuth of the pole (deg)", fontsize=8)
    axes[2].set_ylabel("obliquity (deg)", fontsize=8)
    pm = f" +- {fit['obliquity_deg_std']:.2g}" if fit.get("obliquity_deg_std") else ""
    axes[2].set_title(f"log evidence at the best period: obliquity {fit['obliquity_deg']:.1f}"
                      f"{pm} (true {truth['obliquity_deg']:g})", fontsize=9)
    axes[2].legend(fontsize=7)
    fig.colorbar(im, ax=axes[2], fraction=0.046, pad=0.02).set_label("log evidence - max",
                                                                      fontsize=8)
    plots.save(fig, path)


def _fit_light_curve(path, eph, tr, ob, rc):
    """The first run's light curve (first band) and the blind fit's prediction."""
    import matplotlib.pyplot as plt

    from . import plots

    rows = P.sampling_rows(tr)[0]
    y, sig = P.run_data(ob, 0, 0 if ob.attrs["mode"] == "simulated" else None, rows)
    d = _days(eph, tr)[rows]
    y_fit = rc["y_fit"][:]
    res = (y[0] - y_fit) / sig[0]
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(11, 4.6), sharex=True, height_ratios=[3, 1.3],
                                 constrained_layout=True)
    a0.plot(d, y[0], ".", ms=1.5, color="0.3", label="observed y")
    a0.plot(d, y_fit, ".", ms=1, color="tab:orange", label="A(fitted spin) x_hat")
    a0.set_ylabel("irradiance (W m$^{-2}$)", fontsize=8)
    a0.set_title(f"blind reconstruction: residual rms {np.sqrt(np.nanmean(res**2)):.2f} sigma",
                 fontsize=9)
    a0.legend(fontsize=8, markerscale=5)
    a1.plot(d, res, ".", ms=1.5, color="tab:blue")
    a1.set_ylabel("residual / sigma", fontsize=8)
    a1.set_xlabel("days from the first instant", fontsize=8)
    plots.save(fig, path)
