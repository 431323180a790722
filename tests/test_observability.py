"""Observability: reason codes, night bins, and a month's count against astropy."""

import numpy as np

from moonshine import ephemeris as E
from moonshine import observability as O


def test_reason_priority_and_counts():
    alt = np.array([10.0, 1.0, 10.0, 10.0, 1.0])
    sun = np.array([-20.0, -20.0, -5.0, -20.0, -5.0])
    frac = np.array([0.5, 0.5, 0.5, 0.9, 0.9])
    reason = O.classify(alt, sun, frac, 2.0, -8.0, 0.85)
    assert reason.tolist() == [0, 1, 2, 3, 1]
    assert O.counts(reason) == {"observable": 1, "target_low": 2, "sun_high": 1,
                                "too_illuminated": 1}
    # The geocentre has no horizon: only the phase limit applies.
    assert O.classify(alt, sun, frac, 2.0, -8.0, 0.85, horizon=False).tolist() == [0, 0, 0, 3, 3]


def test_night_bins_are_runs_of_kept_times():
    jd = np.arange(12) * (3 / 1440)
    mask = np.array([0, 1, 1, 1, 0, 0, 1, 1, 0, 1, 0, 0], bool)
    bins = O.night_bins(jd, mask, 1.5 * 3 / 1440)
    assert bins.tolist() == [-1, 0, 0, 0, -1, -1, 1, 1, -1, 2, -1, -1]


def test_month_count_matches_astropy(astropy_de421):
    """Observable 10-minute instants in 2010-02 from Boston, against astropy altitudes.

    Astropy's AltAz (its own Earth orientation via ERFA, its own light-time and
    aberration) and the illuminated fraction from astropy's DE421 vectors
    (``test_ephemeris.astropy_illumination``) are the independent path.
    """
    import astropy.units as u
    from astropy.coordinates import AltAz, EarthLocation, get_body
    from astropy.time import Time

    from .test_ephemeris import astropy_illumination

    t_astropy = Time("2010-02-01T00:00:00", scale="utc") + np.arange(28 * 144) * 10 * u.min
    lat, lon, h = E.SITES["boston"]
    loc = EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, h * u.m)
    frame = AltAz(obstime=t_astropy, location=loc)
    moon_alt = get_body("moon", t_astropy, loc).transform_to(frame).alt.deg
    sun_alt = get_body("sun", t_astropy, loc).transform_to(frame).alt.deg
    _, frac = astropy_illumination(t_astropy, "moon")
    ref = np.sum((moon_alt >= 2) & (sun_alt <= -8) & (frac <= 0.85))

    out = E.compute(E.timescale().from_astropy(t_astropy), (lat, lon, h))
    ours = np.sum(O.classify(out["target_alt_deg"], out["sun_alt_deg"],
                             out["illuminated_fraction"], 2.0, -8.0, 0.85) == 0)
    assert ref > 500
    assert abs(ours - ref) <= 0.005 * ref  # measured: equal (541)


def test_no_observable_time_is_one_line_naming_the_limits(tmp_path):
    """A daytime window: every time fails the Sun limit; the run stops at the transfer
    with one line that counts the failures per limit (exit 2), no transfer written."""
    import yaml

    from .conftest import ROOT, run_cli

    exp = yaml.safe_load((ROOT / "configs" / "ci-small.yaml").read_text())
    exp["time"] = {"start": "2010-02-20T15:00:00Z", "stop": "2010-02-20T16:00:00Z",
                   "step": "20min"}
    cfg = tmp_path / "day.yaml"
    cfg.write_text(yaml.safe_dump(exp))
    r = run_cli("run", cfg, "--cache-dir", tmp_path / "cache", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert "none of the 3 times" in line and "3 fail max_sun_altitude_deg -8" in line
    assert not list((tmp_path / "cache").glob("transfer/*.h5"))
