"""Stages of the ``planet`` kind (paper Sec. 4.2, Mars): sampling, photometry files, runs.

They override the generic stages of :mod:`moonshine.stages` for experiments of kind
``planet`` and reuse its helpers (the noise rule, the solver, the scores, the atomic
publishing of results).

* ``ephemeris``: as the generic stage, or, with ``observations.file``, at the instants of
  a photometry file (:mod:`moonshine.photometry`), each seen from its row's observatory
  (topocentric; parallax is negligible for the disk-integrated geometry but the
  observatory decides the altitude limits).  The file's rows are stored with it.
* ``observability``: the generic stage (plausible = planet above the minimum altitude,
  Sun below the maximum altitude).
* ``transfer``: selects, per entry of ``target.sampling`` and per realization
  (``noise.realizations``), ``n`` plausible times (``uniform``: evenly spread over all of
  them, the same in every realization; ``random``: a seeded, nested subset, redrawn per
  realization; ``all``), builds ``A`` once over the union of the selections and applies
  the optional per-observation phase correction (``target.phase_correction``).
* ``observe``: simulated observations at ``noise.psnr_db`` (``sigma`` per run from the
  run's own brightest observation; the noise is drawn per plausible time, level and
  realization, ``default_rng([noise.seed, level])`` or ``[noise.seed, level, j]`` for a
  repeat ``j >= 1``, so a time's noise is the same in every run that observes it), or
  the file's values and uncertainties (``observations.simulate`` replaces the values by
  a simulation with the file's relative uncertainties).  Simulated data are stored per
  entry (``y_runs``, levels x bands x rows, split by ``entry_offsets``) with
  ``sigma_runs``: the reconstruction reads only these, never the clean signal.  ``y``
  (bands x observations) and ``sigma`` (per band) are the first entry's at the first
  level; from a file, ``y_obs`` and ``sigma_obs`` (bands x rows of A, NaN where a band
  was not measured), also as ``y`` and ``sigma``.
* ``reconstruct``: one reconstruction per run (sampling x realization x noise level) and
  band, from normal equations accumulated over that band's rows, whitened by each row's
  sigma.
* ``report``: ``metrics.json`` with ``runs`` (``sampling``, ``n``, ``psnr_db``,
  ``pearson_r``, ``ssim``, ``lon_profile_r``, ``uniform_fit_psnr_db`` (the uniform map
  fitted to the run's data, the no-structure reference); with several realizations
  their means, a ``spread`` and the ``per_realization`` values) and ``identifiability``
  (the run with the most observations in the main band), tables ``runs.csv`` / ``runs.md``, and
  figures (a row of maps, longitude profiles, contribution maps, false colour,
  ``resolution.png``; maps of realization 0).
"""

import json
import warnings
from dataclasses import dataclass

import numpy as np

from . import ephemeris, photometry
from . import stages as S
from .cache import file_sha256
from .constants import RADIUS_KM
from .grids import normalized
from .metrics import COVERAGE_RULE
from .pipeline import STAGES, Stage, extends, folder_field, stage

KIND = ("planet",)

#: Latitudes of the longitude profile (the paper's Mars maps are best near the equator).
PROFILE_LAT_DEG = (-30.0, 30.0)


# --- cache keys that follow the contents of the photometry file --------------------------

def observations_path(exp):
    """The photometry file of an experiment (relative paths from the config's folder)."""
    from pathlib import Path

    p = Path(exp.observations.file)
    return p if p.is_absolute() else exp._base_dir / p


def _digest(exp):
    if exp.observations is None:
        return None
    try:
        return file_sha256(observations_path(exp))
    except OSError:
        return "unreadable"  # the stage itself reports the problem


@dataclass
class _FileStage(Stage):
    """A stage whose key also hashes the photometry file: editing the file recomputes it."""

    def fields(self, exp):
        return {**super().fields(exp), "observations_sha256": _digest(exp)}


def _planet_stage(name, version, upstream=(), sections=()):
    def register(fn):
        STAGES[("planet", name)] = _FileStage(name, version, tuple(upstream), tuple(sections), fn)
        return fn
    return register


# --- ephemeris ---------------------------------------------------------------------------

def load_observations(exp, warn=True):
    """The experiment's photometry file as :class:`moonshine.photometry.Photometry`.

    Rows outside ``time.start .. time.stop`` are counted, not used.  Without
    ``observations.strict`` bad rows are skipped, with a warning naming them if ``warn``
    (:func:`moonshine.pipeline.check_inputs` gives it once, before any stage).  A band of
    ``scene.bands`` with no usable row is a ``ValueError``.
    """
    from .config import parse_utc
    from .scene import band_names

    t = exp.time  # {start, stop, step} (config.Experiment checks)
    phot = _read_once(observations_path(exp), tuple(band_names(exp.scene.body)),
                      exp.observations.strict, (parse_utc(t.start), parse_utc(t.stop)),
                      tuple(exp.observations.sites))
    if not len(phot.line):
        why = f"{len(phot.problems)} bad" + ("" if not phot.problems else
                                             ", first line {}: {}".format(*phot.problems[0]))
        raise ValueError(f"{phot.path}: no usable rows ({why}; {len(phot.outside)} outside the "
                         f"time window {t.start} .. {t.stop})")
    # A band needs a measured value (or, to be simulated, a stated uncertainty).
    valued = phot.rel_sigma if exp.observations.simulate else phot.flux
    present = set(phot.band[np.isfinite(valued)])
    missing = [b for b in exp.scene.bands if b not in present]
    if missing:
        raise ValueError(f"{exp._path}: scene.bands: {', '.join(missing)} "
                         f"ha{'s' if len(missing) == 1 else 've'} no usable row in {phot.path} "
                         f"(its bands: {', '.join(sorted(present)) or 'none'}); list only "
                         "those bands")
    if phot.problems and warn:  # after the refusals, which say it in their one line
        shown = "; ".join(phot.messages(5))
        more = f" (and {len(phot.problems) - 5} more)" if len(phot.problems) > 5 else ""
        warnings.warn(f"skipped {len(phot.problems)} bad row(s) of {phot.path}: {shown}{more}",
                      stacklevel=2)
    return phot


_READ = {}  # the last file parsed: the check before the stages and the ephemeris stage share it


def _read_once(path, bands, strict, span, sites):
    """:func:`moonshine.photometry.read_photometry`, reusing the last result while the
    file's bytes are unchanged (hashing takes milliseconds, parsing a large file seconds)."""
    try:
        digest = file_sha256(path)
    except OSError:
        return photometry.read_photometry(path, bands, strict, span, sites)  # its error
    key = (str(path.resolve()), digest, bands, strict, span, sites)
    if key not in _READ:
        phot = photometry.read_photometry(path, bands, strict, span, sites)
        _READ.clear()
        _READ[key] = phot
    return _READ[key]


@_planet_stage("ephemeris", "3", sections=("observer", "time", "observations", "scene.body",
                                            "scene.bands"))
def planet_ephemeris_stage(ctx, out):
    exp = ctx.exp
    if exp.observations is None:
        return S.ephemeris_stage(ctx, out)
    phot = load_observations(exp, warn=False)
    instants = sorted(set(zip(phot.utc, phot.observatory, strict=True)))
    where = {key: i for i, key in enumerate(instants)}
    ts = ephemeris.timescale()
    n = len(instants)
    arrays = {}
    bar = ctx.progress("ephemeris", n, unit="times")
    for site in sorted({s for _, s in instants}):
        sel = np.array([i for i, (_, s) in enumerate(instants) if s == site])
        t = ts.from_datetimes([instants[i][0] for i in sel])
        coords = (None if site == "geocenter" else ephemeris.SITES[site]
                  if site in ephemeris.SITES else exp.observations.sites[site].coordinates())
        data = ephemeris.compute(t, coords, target=exp.target.body)
        data["jd_tt"] = np.atleast_1d(t.tt)
        for k, v in data.items():
            if k not in arrays:
                arrays[k] = np.full((n,) + v.shape[1:], np.nan)
            arrays[k][sel] = v
        bar.update(len(sel))
    bar.close()
    for k, v in arrays.items():
        out[k] = v
    out["utc"] = np.array([u.strftime("%Y-%m-%dT%H:%M:%SZ") for u, _ in instants], dtype="S20")
    out["site"] = np.array([s for _, s in instants], dtype=bytes)  # as long as the longest name
    bands = list(exp.scene.bands)
    band_index = np.array([bands.index(b) if b in bands else -1 for b in phot.band], np.int64)
    out["phot_instant"] = np.array([where[k] for k in zip(phot.utc, phot.observatory,
                                                          strict=True)], np.int64)
    out["phot_band"] = band_index
    out["phot_line"] = phot.line
    out["phot_flux"] = photometry.to_model_units(phot.flux)
    out["phot_sigma"] = photometry.to_model_units(phot.sigma)
    out["phot_rel_sigma"] = phot.rel_sigma
    summary = phot.summary()
    unused = sorted(set(phot.band[band_index < 0]))
    summary.update(n_rows_band_not_in_scene=int(np.sum(band_index < 0)),
                   bands_not_in_scene=unused, n_instants=n,
                   sites=sorted({s for _, s in instants}))
    out.attrs["photometry"] = json.dumps(summary)
    out.attrs["target"] = exp.target.body
    out.attrs["observer"] = "per row: " + ", ".join(summary["sites"])
    out.attrs["geocentric"] = all(s == "geocenter" for _, s in instants)
    out.attrs["units"] = json.dumps({"positions": "km, GCRS axes, geocentric, astrometric",
                                     "rotations": "body-fixed -> GCRS", "angles": "deg",
                                     "phot_flux": "W/m^2 (SOLAR_FLUX_1AU x F/F_sun)"})
    out.attrs["summary"] = (f"{n} instants from {phot.path.name} ({summary['n_measured']} "
                            f"measurements, {summary['n_missing']} missing, {summary['n_bad']} "
                            f"bad, {summary['n_outside_window']} outside the window)")


# --- transfer ----------------------------------------------------------------------------

def evenly_spread(n, k):
    """``k`` of ``n`` indices evenly spread: the centres of ``k`` equal shares."""
    return np.floor((np.arange(k) + 0.5) * n / k).astype(np.int64)


def select_times(n_plausible, sampling, realization=0):
    """Indices (sorted) into the plausible times chosen by one ``target.sampling`` entry.

    ``uniform``: the times at the centres of ``n`` equal shares of the plausible list
    (evenly spread over all plausible times, not over the calendar); ``random``:
    the first ``n`` of a seeded permutation (``default_rng(seed)``, or
    ``default_rng([seed, realization])`` for a repeat ``realization >= 1``), so samplings
    with one seed are nested within a realization; ``all``: every plausible time.
    """
    if sampling.kind == "all":
        return np.arange(n_plausible)
    n = sampling.n
    if n > n_plausible:
        raise ValueError(f"target.sampling: {sampling.kind} n = {n} exceeds the {n_plausible} "
                         "plausible times (lengthen the span, shorten time.step or relax "
                         "the observability limits)")
    if sampling.kind == "uniform":
        return evenly_spread(n_plausible, n)
    rng = np.random.default_rng(sampling.seed if realization == 0
                                else [sampling.seed, realization])
    perm = rng.permutation(n_plausible)
    return np.sort(perm[:n])


def samplings(exp):
    """The experiment's sampling entries (one ``all`` if none is given)."""
    from .config import Sampling

    return exp.target.sampling or [Sampling(kind="all")]


def _lon_lat_deg(v):
    return (np.degrees(np.arctan2(v[:, 1], v[:, 0])),
            np.degrees(np.arcsin(np.clip(v[:, 2], -1.0, 1.0))))


def _write_rows(ctx, out, eph, idx, grid, factor):
    """Dataset ``A``: the disk-integrated irradiance per unit albedo at the times ``idx``
    (:func:`moonshine.transport.planet.planet_matrix`), each row times its ``factor``.

    Returns the Sun and observer directions in the body frame and A's column sums.
    """
    from .brdf import get_brdf
    from .transport.planet import planet_matrix

    exp = ctx.exp
    body, brdf = exp.target.body, exp.scene.brdf
    rot, pos = eph[f"{body}_rot"][:][idx], eph[f"{body}_km"][:][idx]
    to_sun, to_obs = eph[f"sun_from_{body}_km"][:][idx], eph["observer_km"][:][idx] - pos
    # GCRS -> body-fixed is the transpose of the stored body-fixed -> GCRS rotation.
    s_bf = np.einsum("nji,nj->ni", rot, normalized(to_sun))
    o_bf = np.einsum("nji,nj->ni", rot, normalized(to_obs))
    model = get_brdf(brdf.model, **brdf.params)
    A = S._create_A(out, len(idx), grid.n_pix, np.float64)
    coverage = np.zeros(grid.n_pix)
    bar = ctx.progress("transfer", len(idx), unit="rows")
    for lo in range(0, len(idx), S.ROW_CHUNK):
        sl = slice(lo, min(lo + S.ROW_CHUNK, len(idx)))
        rows = factor[sl, None] * planet_matrix(
            s_bf[sl], o_bf[sl], np.linalg.norm(to_sun[sl], axis=1),
            np.linalg.norm(to_obs[sl], axis=1), grid, RADIUS_KM[body], model,
            supersample=exp.grid.supersample)
        A[sl] = rows
        coverage += rows.sum(axis=0)
        bar.update(sl.stop - sl.start)
    bar.close()
    out.attrs["unit"] = "W m^-2 per unit albedo (disk-integrated irradiance at the observer)"
    return s_bf, o_bf, coverage


@stage("transfer", "4", upstream=("ephemeris", "observability"),
       sections=("grid", "target", "scene.brdf", "noise.realizations"), kinds=KIND)
def planet_transfer_stage(ctx, out):
    exp = ctx.exp
    eph, obs = ctx.inputs["ephemeris"], ctx.inputs["observability"]
    grid = exp.grid.build()
    plausible = np.flatnonzero(obs["mask"][:])
    S.observability.require_observable(obs.attrs, len(plausible), exp)
    n_real = exp.noise.realizations
    # One entry per (sampling, realization), sampling-major: entry 0 is the first
    # sampling's realization 0 (the single-realization experiment).
    entries = [(i, j, s) for i, s in enumerate(samplings(exp)) for j in range(n_real)]
    chosen = [select_times(len(plausible), s, j) for _, j, s in entries]
    union = np.unique(np.concatenate(chosen)) if chosen else np.array([], np.int64)
    idx = plausible[union]
    alpha = eph["phase_angle_deg"][:][idx]
    brdf = exp.scene.brdf
    factor = photometry.phase_correction(alpha, exp.target.phase_correction, brdf.model,
                                         brdf.params)
    star = exp.target.orbit.star_luminosity_lsun if exp.target.orbit else 1.0  # L_sun
    s_bf, o_bf, coverage = _write_rows(ctx, out, eph, idx, grid, star * factor)
    out["sub_observer_lon_deg"], out["sub_observer_lat_deg"] = _lon_lat_deg(o_bf)
    out["sub_solar_lon_deg"], out["sub_solar_lat_deg"] = _lon_lat_deg(s_bf)
    out["phase_angle_deg"] = alpha
    out["phase_factor"] = factor
    out["time_index"] = idx
    out["plausible_index"] = union  # row -> position in the list of plausible times
    out["plausible_instants"] = plausible  # the ephemeris instants observability keeps
    out["bin"] = obs["bin"][:][idx]
    out["coverage"] = coverage
    rows = [np.searchsorted(union, c) for c in chosen]
    out["sampling_rows"] = np.concatenate(rows) if rows else np.array([], np.int64)
    out["sampling_offsets"] = np.cumsum([0] + [len(r) for r in rows])
    out.attrs["samplings"] = json.dumps([{**s.model_dump(mode="json"), "entry": i,
                                          "realization": j} for i, j, s in entries])
    out.attrs["realizations"] = n_real
    out.attrs["n_plausible"] = len(plausible)
    out.attrs["n_rows"] = len(idx)
    out.attrs["n_pixels_seen"] = int(np.sum(coverage > 0))
    out.attrs["phase_correction"] = exp.target.phase_correction or "none"
    out.attrs["summary"] = (f"A {len(idx)} x {grid.n_pix} over {len(samplings(exp))} "
                            f"sampling(s) x {n_real} realization(s) of "
                            f"{len(plausible)} plausible times; phase correction "
                            f"{exp.target.phase_correction or 'none'}")


def sampling_rows(tr):
    """Row indices of ``A`` per entry (sampling x realization), from a planet transfer file."""
    rows, off = tr["sampling_rows"][:], tr["sampling_offsets"][:]
    return [rows[a:b] for a, b in zip(off[:-1], off[1:], strict=True)]


# --- observe -----------------------------------------------------------------------------

def entry_realizations(tr):
    """The realization of each transfer entry (0 for every entry of older files)."""
    return np.array([s.get("realization", 0) for s in json.loads(tr.attrs["samplings"])],
                    np.int64)


# The generic scene; its version moves on with the Mars band albedos (now set by each
# band's geometric albedo), so no planet scene cached before is reused.
_scene = STAGES[(None, "scene")]
stage("scene", extends("scene", "1"), _scene.upstream, _scene.sections, KIND)(_scene.run)


@stage("observe", "5", upstream=("ephemeris", "transfer", "scene"),
       sections=("noise", "observations"), kinds=KIND)
def planet_observe_stage(ctx, out):
    exp = ctx.exp
    eph, tr, sc = ctx.inputs["ephemeris"], ctx.inputs["transfer"], ctx.inputs["scene"]
    A = tr["A"]
    x_true = sc["x_true"][:]
    n_bands, n_rows = x_true.shape[0], A.shape[0]
    y_clean = S._clean_signal(A, x_true, None, tr["bin"][:])
    out["y_clean"] = y_clean
    if exp.observations is None:
        levels = exp.noise.levels
        rows = sampling_rows(tr)
        n_real = int(tr.attrs.get("realizations", 1))
        shape = (n_bands, int(tr.attrs["n_plausible"]))

        def draws(j):
            # Standard normal noise per (level, band, plausible time) of realization j: a
            # time's noise does not depend on which other times the samplings chose.
            return np.stack([np.random.default_rng([exp.noise.seed, k] + ([j] if j else []))
                             .standard_normal(shape) for k in range(len(levels))])

        sigma = np.array([[S.noise_sigma(y_clean[:, r], p) if len(r) else np.zeros(n_bands)
                           for p in levels] for r in rows])
        z = [draws(j) for j in range(n_real)]
        where = tr["plausible_index"][:]
        # Each entry's noisy data, in the order of the transfer's sampling_rows: the
        # reconstruction reads these and sigma, never the clean signal or the draws.
        out["y_runs"] = np.concatenate(
            [y_clean[:, r][None] + sigma[e][:, :, None] * z[j][:, :, where[r]]
             for e, (r, j) in enumerate(zip(rows, entry_realizations(tr), strict=True))],
            axis=2) if rows else np.zeros((len(levels), n_bands, 0))
        out["entry_offsets"] = tr["sampling_offsets"][:]
        out["sigma_runs"] = sigma  # (entries, levels, bands)
        # DESIGN.md's names, as the other kinds': the first entry at the first level.
        out["y"] = out["y_runs"][0, :, :len(rows[0])] if rows else np.zeros((n_bands, 0))
        out["y"].attrs["rows"] = "rows sampling_rows[0:sampling_offsets[1]] of the transfer's A"
        out["sigma"] = sigma[0, 0] if rows else np.zeros(n_bands)
        out.attrs["mode"] = "simulated"
        out.attrs["psnr_db"] = levels
        out.attrs["realizations"] = n_real
        out.attrs["summary"] = (f"{n_rows} times x {n_bands} band(s), {len(rows)} sampling "
                                f"entries ({n_real} realization(s)) at PSNR "
                                f"{', '.join(f'{v:g}' for v in levels)} dB")
        return
    # A photometry file: place each usable row on its row of A.
    row_of_time = {int(t): r for r, t in enumerate(tr["time_index"][:])}
    inst, band = eph["phot_instant"][:], eph["phot_band"][:]
    row = np.array([row_of_time.get(int(i), -1) for i in inst], np.int64)
    rel, f, lines = eph["phot_rel_sigma"][:], eph["phot_flux"][:], eph["phot_line"][:]
    measured = (band >= 0) & np.isfinite(rel if exp.observations.simulate else f)
    use = (row >= 0) & measured
    plausible = np.isin(inst, tr["plausible_instants"][:])
    dropped = np.flatnonzero(measured & ~plausible)
    n_unsampled = int(np.sum(measured & plausible & (row < 0)))  # left out by target.sampling
    y = np.full((n_bands, n_rows), np.nan)
    sig = np.full((n_bands, n_rows), np.nan)
    if exp.observations.simulate:
        clean = y_clean[band[use], row[use]]
        noisy = clean * (1.0 + rel[use] * np.random.default_rng(exp.noise.seed)
                         .standard_normal(clean.shape))
        y[band[use], row[use]] = noisy
        # As for a measured file: the stated relative error of the measured flux (a sigma
        # proportional to the clean signal would hand the inversion the clean signal).
        sig[band[use], row[use]] = rel[use] * np.abs(noisy)
    else:
        y[band[use], row[use]] = f[use]
        sig[band[use], row[use]] = eph["phot_sigma"][:][use]
    out["y_obs"] = y
    out["sigma_obs"] = sig
    out["y"], out["sigma"] = out["y_obs"], out["sigma_obs"]  # hard links: DESIGN.md's names
    line = np.full((n_bands, n_rows), -1, np.int64)
    line[band[use], row[use]] = lines[use]
    suspects = [f"{observations_path(exp).name}:{line[b, r]}: band {exp.scene.bands[b]}'s "
                f"disk albedo {a:.3g} is {z:.1f} robust std from the band's median {m:.3g}"
                for b, r, a, m, z in photometry.suspect_rows(y, sig, S.row_sums(A))]
    if suspects:
        warnings.warn(f"{len(suspects)} measurement(s) far from the rest of their band (a "
                      f"magnitude's sign or a flux's unit?), e.g. {suspects[0]}", stacklevel=2)
    out.attrs["suspect_rows"] = json.dumps(suspects[:50])
    out.attrs["n_suspect"] = len(suspects)
    n_rejected = len(dropped)
    if n_rejected:
        # Which measurements the observability limits keep out, and why: real data taken
        # low or in twilight are the user's to keep (by relaxing the limits).
        where = inst[dropped[:50]]
        alt, sun = eph["target_alt_deg"][:][where], eph["sun_alt_deg"][:][where]
        path = observations_path(exp).name
        listed = [f"{path}:{n}: {exp.target.body.capitalize()} at {a:.1f} deg, the Sun at "
                  f"{u:.1f} deg" for n, a, u in zip(lines[dropped[:50]], alt, sun, strict=True)]
        warnings.warn(f"{n_rejected} measurement(s) outside the observability limits are "
                      f"not used, e.g. {listed[0]}; the observability section sets the limits",
                      stacklevel=2)
        out.attrs["rejected_rows"] = json.dumps(listed)
    per_band = {b: int(np.sum(np.isfinite(y[k]))) for k, b in enumerate(exp.scene.bands)}
    ok = np.isfinite(y)
    eff = {b: float(20 * np.log10(np.max(np.abs(y[k][ok[k]])) / np.sqrt(np.mean(sig[k][ok[k]]
                                                                               ** 2))))
           for k, b in enumerate(exp.scene.bands) if ok[k].any()}
    out.attrs["mode"] = "file, simulated values" if exp.observations.simulate else "file"
    out.attrs["psnr_db"] = []
    out.attrs["n_per_band"] = json.dumps(per_band)
    out.attrs["effective_psnr_db"] = json.dumps(eff)
    out.attrs["n_rows_rejected_by_observability"] = n_rejected
    out.attrs["n_rows_not_sampled"] = n_unsampled
    out.attrs["summary"] = (f"{int(ok.sum())} measurements at {n_rows} times ({out.attrs['mode']}"
                            f"), {n_rejected} outside the observability limits; effective "
                            f"PSNR {min(eff.values(), default=float('nan')):.1f}.."
                            f"{max(eff.values(), default=float('nan')):.1f} dB")


def runs_of(tr, ob):
    """The runs ``[(sampling index, level index or None, description dict)]``."""
    specs = json.loads(tr.attrs["samplings"])
    levels = list(ob.attrs["psnr_db"]) if ob.attrs["mode"] == "simulated" else [None]
    several = int(tr.attrs.get("realizations", 1)) > 1
    out = []
    for s, spec in enumerate(specs):
        for k, p in enumerate(levels):
            desc = {"sampling": spec["kind"], "n": spec.get("n"), "seed": spec.get("seed")}
            if several:
                desc["realization"] = int(spec["realization"])
            if p is not None:
                desc["noise_psnr_db"] = float(p)
            out.append((s, k if p is not None else None, desc))
    return out


def run_data(ob, s, k, rows):
    """Observations ``y`` and their std ``sigma`` (bands x len(rows), NaN where missing).

    ``rows``: entry ``s``'s rows of ``A`` (``sampling_rows(tr)[s]``); ``k`` the noise level
    (simulated) or None (a photometry file).
    """
    if ob.attrs["mode"] == "simulated":
        lo, hi = (int(v) for v in ob["entry_offsets"][s:s + 2])
        if hi - lo != len(rows):
            raise ValueError(f"entry {s}: {len(rows)} rows asked, {hi - lo} observed")
        sigma = ob["sigma_runs"][s, k][:, None] * np.ones(len(rows))
        return ob["y_runs"][k, :, lo:hi], sigma
    return ob["y_obs"][:][:, rows], ob["sigma_obs"][:][:, rows]


# --- reconstruct -------------------------------------------------------------------------

def band_normal_equations(A, rows, y, sigma):
    """Normal equations of one band over its rows, whitened by each row's ``sigma``.

    ``A``: (rows, pixels) array or HDF5 dataset; ``rows`` sorted indices of A; ``y``,
    ``sigma``: (len(rows),).  The result has ``sigma = 1`` (the rows are whitened) and
    keeps the whitened rows when there are fewer than pixels (:mod:`.inference.lowrank`).
    """
    from dataclasses import replace

    from .inference.gaussian import accumulate

    z = (y / sigma)[None, :]
    # whitening moves the noise covariance diag(sigma^2) into the evidence's log det
    logdet = 2.0 * float(np.sum(np.log(sigma)))
    if len(rows) < A.shape[1]:  # at most one n_pix x n_pix block in memory
        B = np.asarray(A[rows], float) / sigma[:, None]
        return replace(accumulate([(slice(None), B)], z, np.ones(1)), B=B, z=z.T,
                       logdet_C0=logdet)

    def chunks():
        for lo in range(0, len(rows), 4096):
            sl = slice(lo, min(lo + 4096, len(rows)))
            yield sl, np.asarray(A[rows[sl]], float) / sigma[sl, None]

    return replace(accumulate(chunks(), z, np.ones(1)), logdet_C0=logdet)


def write_runs(out, x_hat, x_std, n_used, runs, diags):
    """The reconstruct stage's datasets for several runs (the first is ``x_hat``)."""
    out["x_hat_runs"] = x_hat
    out["x_std_runs"] = x_std
    out["x_hat"] = x_hat[0]
    out["x_std"] = x_std[0]
    out["n_used"] = n_used
    out.attrs["runs"] = json.dumps([d for _, _, d in runs])
    out.attrs["diagnostics"] = json.dumps(S._json_safe(diags))


@stage("reconstruct", "6", upstream=("transfer", "observe"),
       sections=("reconstruction", "grid"), kinds=KIND)
def planet_reconstruct_stage(ctx, out):
    exp = ctx.exp
    tr, ob = ctx.inputs["transfer"], ctx.inputs["observe"]
    grid = exp.grid.build()
    A = tr["A"]
    bands = exp.scene.bands
    runs = runs_of(tr, ob)
    rows_of = sampling_rows(tr)
    x_hat = np.zeros((len(runs), len(bands), grid.n_pix))
    x_std = np.zeros_like(x_hat)
    diags, n_used = [], np.zeros((len(runs), len(bands)), np.int64)
    bar = ctx.progress("reconstruct", len(runs) * S.solve_steps(exp.reconstruction, len(bands)),
                       unit="steps")
    for r, (s, k, desc) in enumerate(runs):
        rows = rows_of[s]
        y, sig = run_data(ob, s, k, rows)
        run_diag = []
        for b, band in enumerate(bands):
            ok = np.isfinite(y[b]) & np.isfinite(sig[b]) & (sig[b] > 0)
            if not ok.any():
                what = ", ".join(f"{k} {v}" for k, v in desc.items() if v is not None)
                raise ValueError(f"band {band}: no observation left in run ({what}) after "
                                 "the observability limits and the sampling")
            ne = band_normal_equations(A, rows[ok], y[b][ok], sig[b][ok])
            xh, xs, d = S.solve(ne, grid, exp.reconstruction, bar.update)
            x_hat[r, b], x_std[r, b] = xh[0], xs[0]
            n_used[r, b] = int(ok.sum())
            run_diag.append(d)
        diags.append(run_diag)
    bar.close()
    write_runs(out, x_hat, x_std, n_used, runs, diags)
    out.attrs["summary"] = (f"{len(runs)} run(s) x {len(bands)} band(s), "
                            f"{exp.reconstruction.prior} prior")


# --- report ------------------------------------------------------------------------------

def longitude_profile(x, grid, lat_range_deg=PROFILE_LAT_DEG, n_bins=None):
    """Area-weighted mean of a map over ``lat_range_deg``, per longitude bin.

    Bins of ``360 / n_bins`` degrees from -180 (default: the grid's columns on a
    lat-lon grid, 36 bins on HEALPix).  Returns ``(lon_centres_deg, profile)``.
    """
    n_bins = n_bins or getattr(grid, "n_lon", 36)
    lat = np.degrees(grid.lat_rad)
    lon = (np.degrees(grid.lon_rad) + 180.0) % 360.0 - 180.0
    sel = (lat >= lat_range_deg[0]) & (lat <= lat_range_deg[1])
    idx = np.minimum(((lon + 180.0) / 360.0 * n_bins).astype(np.int64), n_bins - 1)
    w = grid.solid_angle * sel
    num = np.bincount(idx, w * np.asarray(x, float), n_bins)
    den = np.bincount(idx, w, n_bins)
    centres = -180.0 + (np.arange(n_bins) + 0.5) * 360.0 / n_bins
    with np.errstate(invalid="ignore"):
        return centres, num / den


def lon_profile_r(x_hat, x_true, grid):
    """Pearson r of the longitude profiles (latitudes -30..30) of two maps."""
    from .metrics import pearson_r

    _, a = longitude_profile(x_hat, grid)
    _, b = longitude_profile(x_true, grid)
    ok = np.isfinite(a) & np.isfinite(b)
    return pearson_r(a[ok], b[ok])


def _slug(desc):
    return S.run_label(desc).replace(" n=", "-").replace(", ", "-").replace(" ", "")


def _contribution(A, rows, grid):
    """Column sums of A over ``rows``, the fraction of rows in which each pixel counts,
    and the row sums (each row's light from a uniform unit map)."""
    cov = np.zeros(grid.n_pix)
    seen = np.zeros(grid.n_pix)
    row_sums = np.empty(len(rows))
    for lo in range(0, len(rows), 4096):
        Ac = np.asarray(A[rows[lo:lo + 4096]])
        cov += Ac.sum(axis=0)
        seen += (Ac > 0).sum(axis=0)
        row_sums[lo:lo + len(Ac)] = Ac.sum(axis=1)
    return cov, seen / max(len(rows), 1), row_sums


#: Metrics whose spread over realizations is reported.
SPREAD_KEYS = ("psnr_db", "pearson_r", "ssim", "lon_profile_r")


def combine_realizations(runs, results, n_real):
    """One result per (sampling entry, noise level): the mean over its realizations.

    ``runs`` from :func:`runs_of` (entries sampling-major, ``n_real`` realizations each),
    ``results`` one metrics dict per run.  Returns ``(first, combined)``: the indices of
    the realization-0 runs and, per entry and level, the mean of the metrics over the
    realizations (:func:`moonshine.metrics.summarize_realizations`) with ``realizations``,
    ``spread`` and ``per_realization``; with one realization, ``results`` unchanged.
    """
    from .metrics import pool_std_calibrations, summarize_realizations

    if n_real <= 1:
        return list(range(len(runs))), list(results)
    groups = {}
    for r, (s, k, _) in enumerate(runs):
        groups.setdefault((s // n_real, k), []).append(r)
    first, combined = [], []
    for idx in groups.values():
        per = [results[r] for r in idx]
        mean, spread = summarize_realizations(per, SPREAD_KEYS)
        mean.pop("realization", None)
        if "std_calibration" in mean:  # over the values of all repeats, not a mean of rms
            mean["std_calibration"] = pool_std_calibrations([p["std_calibration"] for p in per])
        keep = ("realization",) + SPREAD_KEYS + ("n_observations", "strength")
        combined.append({**mean, "realizations": len(per), "spread": spread,
                         "per_realization": [{q: p[q] for q in keep if q in p} for p in per]})
        first.append(idx[0])
    return first, combined


def _tables(folder, runs):
    # The spread over realizations (``psnr_db_std``, ...) and the std's calibration as
    # flat columns.
    runs = [{**r, **{f"{key}_std": sp["std"] for key, sp in r.get("spread", {}).items()},
             **{k: v for k, v in r.get("std_calibration", {}).items() if k != "n"}}
            for r in runs]
    cols = ["sampling", "n", "noise_psnr_db", "n_observations", "realizations", "psnr_db",
            "psnr_db_std", "pearson_r", "pearson_r_std", "ssim", "lon_profile_r",
            "lon_profile_r_std", "uniform_fit_psnr_db", "within_1_std", "within_2_std",
            "rms_z"]
    cols = [c for c in cols if any(c in r for r in runs)]
    fmt = lambda v: "" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
    csv_lines = [",".join(cols)] + [",".join(fmt(r.get(c)) for c in cols) for r in runs]
    (folder / "runs.csv").write_text("\n".join(csv_lines) + "\n")
    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(fmt(r.get(c)) for c in cols) + " |" for r in runs]
    (folder / "runs.md").write_text("\n".join(md) + "\n")


@stage("report", "17", upstream=("ephemeris", "observability", "transfer", "scene", "observe",
                                 "reconstruct"), sections=("output",), kinds=KIND)
def planet_report_stage(ctx, out):
    import time

    t_start = time.perf_counter()
    exp = ctx.exp
    grid = exp.grid.build()
    eph, tr, sc, ob, rc = (ctx.inputs[n] for n in ("ephemeris", "transfer", "scene", "observe",
                                                    "reconstruct"))
    bands = list(exp.scene.bands)
    A = tr["A"]
    x_true = sc["x_true"][:]
    x_hat_r, x_std_r = rc["x_hat_runs"][:], rc["x_std_runs"][:]
    diags = json.loads(rc.attrs["diagnostics"])
    runs = runs_of(tr, ob)
    rows_of = sampling_rows(tr)
    results, cover = [], []
    bar = ctx.progress("report", len(runs) + 2, unit="steps")  # runs, resolution, figures
    for r, (s, k, desc) in enumerate(runs):
        bar.update()
        y, sigma = run_data(ob, s, k, rows_of[s])
        has_data = np.isfinite(y).any(axis=0)
        rows = rows_of[s][has_data]
        cov, frac, row_sums = _contribution(A, rows, grid)
        m, seen = S.score(x_hat_r[r], x_true, grid, cov, x_std_r[r])
        flat = S.uniform_fit(S.uniform_fit_levels(row_sums, y[:, has_data], sigma[:, has_data]),
                             x_true, grid, cov)
        per_band = {}
        for b, band in enumerate(bands):
            mb, _ = S.score(x_hat_r[r, b], x_true[b], grid, cov)
            per_band[band] = {**{q: mb[q] for q in ("psnr_db", "pearson_r", "ssim")},
                              "lon_profile_r": lon_profile_r(x_hat_r[r, b], x_true[b], grid),
                              "n_observations": int(rc["n_used"][r, b]),
                              "strength": float(np.ravel(diags[r][b]["strength"])[0])}
        lat = np.degrees(grid.lat_rad)
        res = {**desc, **{q: m[q] for q in ("psnr_db", "pearson_r", "ssim", "std_calibration",
                                            "regions", "hemispheres")},
               "lon_profile_r": float(np.mean([v["lon_profile_r"] for v in per_band.values()])),
               "uniform_fit_psnr_db": flat["psnr_db"],
               "n_observations": int(len(rows)), "n_pixels_seen": int(np.sum(cov > 0)),
               "n_pixels_scored": int(seen.sum()),
               "southernmost_latitude_seen_deg": float(lat[cov > 0].min()) if cov.any() else None,
               "light_fraction_lat_30": float(cov[np.abs(lat) <= 30].sum() / cov.sum())
               if cov.sum() > 0 else None}
        if len(bands) > 1:
            res["bands"] = per_band
        else:
            res["strength"] = per_band[bands[0]]["strength"]
        S.warn_if_unphysical(x_hat_r[r], exp.name if len(runs) == 1 else
                             f"{exp.name}, {S.run_label(desc)}", len(rows), grid.n_pix)
        results.append(res)
        cover.append((cov, frac, seen, rows))
    # A blind exoplanet fit's resolution needs A at the fitted spin: its report adds it.
    ident = None if "spin_fits" in rc.attrs else identifiability(
        grid, ob, runs, rows_of, diags, bands, lambda r, rows: np.asarray(A[rows]))
    bar.update()
    n_real = int(tr.attrs.get("realizations", 1))
    shown, combined = combine_realizations(runs, results, n_real)
    first = combined[0]
    seconds = S.input_seconds(ctx)
    metrics = {k: first[k] for k in ("psnr_db", "pearson_r", "ssim", "std_calibration",
                                     "lon_profile_r", "regions", "hemispheres", "n_observations",
                                     "n_pixels_seen", "n_pixels_scored",
                                     "southernmost_latitude_seen_deg", "light_fraction_lat_30")
               if k in first}
    metrics["uniform_fit"] = {"psnr_db": first["uniform_fit_psnr_db"]}  # as the other kinds'
    if "bands" in first:
        metrics["bands"] = first["bands"]
    metrics.update(
        n_pixels=int(grid.n_pix), n_plausible=int(tr.attrs["n_plausible"]),
        n_rows_A=int(A.shape[0]), coverage_threshold=COVERAGE_RULE,
        prior=exp.reconstruction.prior, strength_method=diags[0][0]["strength_method"],
        phase_correction=exp.target.phase_correction, observations_mode=ob.attrs["mode"],
        profile_latitudes_deg=list(PROFILE_LAT_DEG), seconds=seconds,
        report_key=ctx.keys[ctx.name], **S.provenance(exp))
    if "photometry" in eph.attrs:
        metrics["photometry"] = {**json.loads(eph.attrs["photometry"]),
                                 "n_rows_rejected_by_observability":
                                     int(ob.attrs["n_rows_rejected_by_observability"]),
                                 "rejected_rows": json.loads(ob.attrs.get("rejected_rows",
                                                                          "[]")),
                                 "n_rows_not_sampled": int(ob.attrs["n_rows_not_sampled"]),
                                 "n_suspect": int(ob.attrs["n_suspect"]),
                                 "suspect_rows": json.loads(ob.attrs["suspect_rows"]),
                                 "n_per_band": json.loads(ob.attrs["n_per_band"]),
                                 "effective_psnr_db": json.loads(ob.attrs["effective_psnr_db"])}
    if n_real > 1:
        metrics["realizations"] = n_real
        metrics["spread"] = first["spread"]
        metrics["realization_rule"] = (
            "repeat j >= 1 draws the noise of level k from default_rng([noise.seed, k, j]) and "
            "each random subset from default_rng([sampling.seed, j]); metrics are means over "
            "the repeats, spread: sample std, standard error of the mean, extremes")
    if len(combined) > 1:
        metrics["runs"] = combined
    if len(combined) > 1 or n_real > 1:
        metrics["headline_run"] = S.run_label(combined[0])
    if ident is not None:
        metrics["identifiability"] = ident[1]

    def build(tmp):
        _tables(tmp, combined)
        if exp.output.figures:
            _figures(tmp / "figures", exp, grid, eph, tr, ob, x_true, x_hat_r[shown],
                     x_std_r[shown], [runs[i] for i in shown], combined,
                     [cover[i] for i in shown], single=[results[i] for i in shown])
            if ident is not None:
                from .identifiability import resolution_figure

                resolution_figure(tmp / "figures" / "resolution.png", grid, ident[0],
                                  title=f"{S.run_label(ident[1]['run'])}, {ident[1]['band']}: ")
        S.write_products(tmp, exp, grid, bands,
                         {"x_hat": x_hat_r[0], "x_std": x_std_r[0], "x_true": x_true,
                          "coverage": cover[0][0], "x_hat_runs": x_hat_r, "x_std_runs": x_std_r},
                         runs=json.dumps([d for _, _, d in runs]))
        bar.update()
        seconds["report"] = time.perf_counter() - t_start
        return metrics

    S.publish(ctx.results_dir, build, ctx.exp.name, field=folder_field(ctx.exp))
    bar.close()


def main_band(bands):
    """Index of the band the figures and the identifiability use: V if present."""
    return bands.index("V") if "V" in bands else 0


def identifiability(grid, ob, runs, rows_of, diags, bands, transfer_rows):
    """Resolution matrix of the run with the most observations in the main band (V if
    present), its rows weighted by ``1 / sigma`` as the reconstruction weighted them, at
    the reconstruction's Gaussian strength: ``(resolution, summary)``, or None on grids
    too large for a dense ``R``.  ``transfer_rows(r, rows)``: run ``r``'s rows of ``A``
    (sorted ``rows``)."""
    from .identifiability import MAX_PIXELS, resolution_from_transfer, summary

    if grid.n_pix > MAX_PIXELS:
        return None
    main = main_band(bands)
    picked = []
    for r, (s, k, _) in enumerate(runs):
        y, sig = run_data(ob, s, k, rows_of[s])
        ok = np.isfinite(y[main]) & np.isfinite(sig[main]) & (sig[main] > 0)
        picked.append((int(ok.sum()), -r, r, rows_of[s][ok], sig[main][ok]))
    n, _, r, rows, sig = max(picked, key=lambda p: p[:2])
    if n == 0:
        return None
    order = np.argsort(rows)
    strength = float(np.ravel(diags[r][main]["gaussian_strength"])[0])
    res = resolution_from_transfer(transfer_rows(r, rows[order]), grid, strength,
                                   weights=1.0 / sig[order])
    return res, {**summary(res, grid), "run": runs[r][2], "band": bands[main]}


# --- figures -----------------------------------------------------------------------------

def _spread_text(res, key, band=None):
    sp = res.get("spread", {}).get(key) if band is None or "bands" not in res else None
    return f" +- {sp['std']:.2f}" if sp else ""


def _grey_range(x):
    """``(vmin, vmax)`` of a map's grey scale: the truth's 0.5 and 99.5 percentiles."""
    lo, hi = (float(v) for v in np.percentile(x, [0.5, 99.5]))
    return (lo, hi) if hi > lo else (0.0, hi or 1.0)


def _figures(folder, exp, grid, eph, tr, ob, x_true, x_hat_r, x_std_r, runs, results, cover,
             single=None):
    """Figures of the runs: ``results`` label the row of maps (means over realizations,
    with their spread); the maps and the per-run panels are realization 0's (``single``)."""
    import matplotlib.pyplot as plt

    from . import plots

    single = results if single is None else single
    bands = list(exp.scene.bands)
    main = main_band(bands)
    band = bands[main]
    # The truth's own range (Mars's albedo spans about 0.08-0.32): a scale from 0 would
    # leave half the grey levels unused; the colour bars' arrows mark what it clips.
    vmin, vmax = _grey_range(x_true[main])
    labels = [S.run_label(d) for _, _, d in runs]
    # One row of maps: the truth and every run (the paper's Fig. 8 layout).
    n = len(runs) + 1
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 2.8), constrained_layout=True,
                             squeeze=False)
    plots.map_panel(axes[0, 0], grid, x_true[main], f"truth ({band})", vmin=vmin, vmax=vmax,
                    label="albedo")
    for ax, r, lab in zip(axes[0, 1:], range(len(runs)), labels, strict=True):
        m = results[r]["bands"][band] if "bands" in results[r] else results[r]
        k = results[r].get("realizations", 1)
        plots.map_panel(ax, grid, x_hat_r[r, main], f"{lab}\nPSNR {m['psnr_db']:.1f}"
                        f"{_spread_text(results[r], 'psnr_db', band)} dB, r {m['pearson_r']:.2f}"
                        f"{_spread_text(results[r], 'pearson_r', band)}"
                        + (f"\nmean +- one draw's std over {k} draws; map: draw 0" if k > 1
                           else f", SSIM {m['ssim']:.2f}"),
                        vmin=vmin, vmax=vmax, label="albedo")
    plots.save(fig, folder / "runs.png")
    # Longitude profiles (latitudes -30..30) of the truth and each run.
    fig, ax = plt.subplots(figsize=(8, 3.4), constrained_layout=True)
    lon, p_true = longitude_profile(x_true[main], grid)
    ax.plot(lon, p_true, "k-", lw=2, label="truth")
    for r, lab in enumerate(labels):
        m = results[r]["bands"][band] if "bands" in results[r] else results[r]
        ax.plot(lon, longitude_profile(x_hat_r[r, main], grid)[1], lw=1,
                label=f"{lab} (r = {m['lon_profile_r']:.2f})")
    ax.set_xlabel("longitude (deg E)", fontsize=8)
    ax.set_ylabel(f"mean albedo, lat {PROFILE_LAT_DEG[0]:g}..{PROFILE_LAT_DEG[1]:g}", fontsize=8)
    ax.set_title(f"longitude profiles ({band})", fontsize=9)
    ax.legend(fontsize=7)
    plots.save(fig, folder / "longitude_profiles.png")
    # Per-run full panels for the main band.
    for r, (_, _, d) in enumerate(runs):
        cov, _, seen, _ = cover[r]
        m = single[r]["bands"][band] if "bands" in single[r] else single[r]
        k = results[r].get("realizations", 1)
        plots.maps_figure(folder / f"maps_{_slug(d)}.png", grid, x_true[main], x_hat_r[r, main],
                          x_std_r[r, main], cov, m, band, seen,
                          f"{exp.name}, {labels[r]}: draw 0 of {k} (the means are in runs.png)"
                          if k > 1 else f"{exp.name}, {labels[r]}", vmin=vmin)
    # Fig. 7(a, b): where the light comes from, for the first run.
    cov, frac, seen, rows = cover[0]
    fig, axes = plt.subplots(1, 3, figsize=(16, 3.3), constrained_layout=True)
    plots.map_panel(axes[0], grid, frac, "fraction of observations in which a pixel is lit "
                    "and visible", cmap="inferno", vmin=0, vmax=1, mask=cov > 0,
                    label="fraction")
    per_area = cov / grid.solid_angle
    plots.map_panel(axes[1], grid, per_area / max(per_area.max(), 1e-300),
                    "contribution per unit area (relative)", cmap="inferno", vmin=0, vmax=1,
                    mask=cov > 0, label="relative")
    lat = np.degrees(grid.lat_rad)
    rings, ring = np.unique(np.round(lat, 6), return_inverse=True)  # one bar per latitude row
    share = np.bincount(ring, cov) / max(cov.sum(), 1e-300)
    height = 0.9 * (np.min(np.diff(rings)) if len(rings) > 1 else 10.0)
    axes[2].barh(rings, share * 100, height=height, color="tab:orange")
    axes[2].set_xlabel("share of the light (%)", fontsize=8)
    axes[2].set_ylabel("latitude (deg)", fontsize=8)
    axes[2].set_ylim(-90, 90)
    axes[2].set_title(f"{single[0]['light_fraction_lat_30'] * 100:.0f}% from |lat| <= 30; "
                      f"southernmost seen {single[0]['southernmost_latitude_seen_deg']:.0f} deg",
                      fontsize=9)
    k = results[0].get("realizations", 1)
    fig.suptitle(f"{exp.name}, {labels[0]}" + (f": draw 0 of {k}" if k > 1 else ""),
                 fontsize=10)
    plots.save(fig, folder / "contribution.png")
    # Sub-observer points of the first run's observations over the truth.
    fig, ax = plt.subplots(figsize=(7.5, 3.6), constrained_layout=True)
    plots.map_panel(ax, grid, x_true[main], f"sub-observer points of {labels[0]} "
                    f"({len(rows)} observations)", vmin=vmin, vmax=vmax, label="albedo")
    lon_o = (tr["sub_observer_lon_deg"][:][rows] + 180.0) % 360.0 - 180.0
    ax.plot(lon_o, tr["sub_observer_lat_deg"][:][rows], ".", ms=3, color="tab:red")
    plots.save(fig, folder / "sub_observer_points.png")
    # Light curve of the first run, main band.
    s, k, _ = runs[0]
    y, sig = run_data(ob, s, k, rows)
    ok = np.isfinite(y[main])
    if ok.sum() > 1:
        y_pred = np.asarray(tr["A"][rows[ok]]) @ x_hat_r[0, main]
        utc = eph["utc"][:][tr["time_index"][:][rows[ok]]]
        plots.light_curve_figure(folder / "light_curve.png", utc, y[main][ok], y_pred,
                                 sig[main][ok], unit="W m$^{-2}$", quantity="flux",
                                 title=f"band {band}, run {labels[0]}")
    if len(bands) > 1:
        _band_figures(folder, grid, bands, x_true, x_hat_r[0], single[0])


def _band_figures(folder, grid, bands, x_true, x_hat, res):
    """Per-band maps (truth and reconstruction) and the false-colour image of Fig. 7(d)."""
    import matplotlib.pyplot as plt

    from . import plots

    cols = min(4, len(bands))
    nrow = -(-len(bands) // cols)
    for what, x in (("truth", x_true), ("reconstruction", x_hat)):
        fig, axes = plt.subplots(nrow, cols, figsize=(4.2 * cols, 2.3 * nrow),
                                 constrained_layout=True, squeeze=False)
        for ax in axes.ravel()[len(bands):]:
            ax.axis("off")
        for b, (ax, band) in enumerate(zip(axes.ravel(), bands, strict=False)):
            vmin, vmax = _grey_range(x_true[b])
            m = res["bands"][band]
            title = band if what == "truth" else (f"{band}: r {m['pearson_r']:.2f}, profile r "
                                                  f"{m['lon_profile_r']:.2f}")
            plots.map_panel(ax, grid, x[b], title, vmin=vmin, vmax=vmax, label="albedo")
        plots.save(fig, folder / f"bands_{what}.png")
    if {"730nm", "V", "B"} <= set(bands):
        order = [bands.index(b) for b in ("730nm", "V", "B")]
        scale = max(float(np.percentile(x_true[i], 99.5)) for i in order) or 1.0
        fig, axes = plt.subplots(1, 2, figsize=(14, 3.8), constrained_layout=True)
        for ax, x, title in ((axes[0], x_true, "truth"), (axes[1], x_hat, "reconstruction")):
            img = np.clip(np.moveaxis(grid.to_image(x[order]), 0, -1) / scale, 0, 1)
            ax.imshow(img, extent=grid.extent_deg, origin="upper", aspect="auto",
                      interpolation="nearest")
            plots.degree_axes(ax, f"{title}: false colour (730 nm, V, B) as (R, G, B), one "
                              "common scale" + plots.clipped_note(x[order] / scale, 0.0, 1.0)
                              .replace("values", "relative values"))
        plots.save(fig, folder / "false_colour.png")
