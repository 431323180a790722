"""Tests of rim reflectance imaging (moonshine.transport.rim, moonshine.stages_rim).

Reference numbers come from outside the code under test: closed-form geometry (the
solid angle of a disk cut by a chord), 1D integrals done here, the single-pixel
earthshine kernel (an independent code path), and the angular size of the Moon.
"""

import json
import math

import numpy as np
import pytest

from moonshine.grids import LatLonGrid
from moonshine.transport import earthshine as es
from moonshine.transport import rim

R_E, R_M = 6371.0, 1737.4
GRID = LatLonGrid(75, 30)


@pytest.fixture(scope="module")
def fig3_instant():
    """Sun, Moon, observer (3,) km and Earth, Moon rotations (3, 3) at the paper's Fig. 3
    instant (Boston, 2010-08-03 06:00 UTC) from the ephemeris module."""
    from moonshine import ephemeris

    t = ephemeris.timescale().utc(2010, 8, 3, 6, 0, [0.0])
    d = ephemeris.compute(t, ephemeris.SITES["boston"])
    return {k: d[k][0] for k in ("sun_km", "moon_km", "observer_km", "earth_rot", "moon_rot")}


def _one_time(geo):
    """The instant's arrays with a leading time axis, for the earthshine module."""
    return [geo[k][None] for k in ("sun_km", "moon_km", "observer_km", "earth_rot", "moon_rot")]


def _samples(geo, **kw):
    return rim.rim_samples(geo["sun_km"], geo["moon_km"], geo["observer_km"],
                           moon_rot=geo["moon_rot"], **kw)


# --- the horizon ramp -------------------------------------------------------------------

def _ramp_by_quadrature(h, a, b, n=20001):
    """The pixel's visible fraction and mean of max(h, 0), integrating over y numerically and
    over x in closed form (for fixed y, h + a x with x ~ U(-1, 1) is uniform)."""
    y = (np.arange(n) + 0.5) / n * 2.0 - 1.0
    c = h + b * y
    if a == 0:
        return np.mean(c > 0), np.mean(np.maximum(c, 0))
    frac = np.clip((c + a) / (2 * a), 0, 1)
    mean = np.where(c >= a, c, np.where(c <= -a, 0.0, (c + a) ** 2 / (4 * a)))
    return frac.mean(), mean.mean()


@pytest.mark.parametrize("a,b", [(3.0, 1.0), (1.0, 3.0), (2.0, 2.0), (2.0, 0.0), (0.0, 1.5),
                                 (5.0, 1e-9)])
def test_horizon_ramp_matches_quadrature(a, b):
    h = np.array([-7.0, -3.5, -2.5, -1.0, -0.2, 0.0, 0.3, 1.1, 2.2, 3.9, 8.0])
    frac, mean = rim.horizon_ramp(h, a, b)
    for k, hk in enumerate(h):
        f_ref, m_ref = _ramp_by_quadrature(hk, a, b)
        assert frac[k] == pytest.approx(f_ref, abs=2e-4)
        assert mean[k] == pytest.approx(m_ref, abs=2e-4 * max(a, b, 1))


def test_horizon_ramp_limits():
    # Wholly above: the exact centre height, as in the single-pixel model.
    assert rim.horizon_ramp(10.0, 3.0, 2.0) == (1.0, 10.0)
    assert rim.horizon_ramp(-10.0, 3.0, 2.0) == (0.0, 0.0)
    # Horizon through the centre: half visible, mean positive height = E[S+] = E|S|/2,
    # with E|U1 + U2| = a/2 + b^2/(6a) for a >= b (triangle/trapezoid moment).
    f, m = rim.horizon_ramp(0.0, 3.0, 2.0)
    assert f == pytest.approx(0.5)
    assert m == pytest.approx(0.5 * (3.0 / 2 + 4.0 / 18))


# --- earthrise geometry -----------------------------------------------------------------

def _segment_fraction(t):
    """Fraction of a disk's area beyond a chord at distance t * radius from its centre."""
    t = min(max(t, -1.0), 1.0)
    return (math.acos(t) - t * math.sqrt(1 - t * t)) / math.pi


def _limb_point(distance_km, tilt_rad=0.0):
    """A lunar point on the limb as seen from the geocentre (horizon through the Earth's
    centre), its normal tilted by ``tilt_rad`` towards the Earth."""
    moon = np.array([distance_km, 0.0, 0.0])
    # Tangent from the geocentre: n . (0 - P) = 0 with P = moon + R n.
    c = -R_M / distance_km
    n0 = np.array([c, 0.0, math.sqrt(1 - c * c)])
    p = moon + R_M * n0
    to_earth = -p / np.linalg.norm(p)
    axis = np.cross(n0, to_earth)
    axis /= np.linalg.norm(axis)
    m = n0 * math.cos(tilt_rad) + np.cross(axis, n0) * math.sin(tilt_rad)
    return moon, p, m, to_earth


def test_limb_point_whose_horizon_passes_through_earth_centre_sees_half_the_earth():
    moon, p, m, to_earth = _limb_point(384400.0)
    # The point is on the limb as the geocentre sees it: its normal is perpendicular to
    # the line of sight, and the ray from the geocentre grazes the sphere.
    assert abs(m @ to_earth) < 1e-12
    on, _, _, cos_obs = rim.intersect_moon(p / np.linalg.norm(p), np.zeros(3), moon)
    assert cos_obs < 1e-6
    _, disk = rim.earth_visibility(p[None], m[None], np.eye(3), GRID, per_pixel=False)
    assert disk[0] == pytest.approx(0.5, abs=0.01)  # a plane through both centres halves it


@pytest.mark.parametrize("frac_of_radius", [-0.9, -0.5, -0.2, 0.3, 0.7, 0.95])
def test_earthrise_fraction_matches_disk_segment(frac_of_radius):
    """Horizon tilted so it passes at beta = t * rho from the Earth's centre (rho: the
    Earth's angular radius seen from the point): visible fraction = 1 - segment(t)."""
    d = 384400.0
    rho = math.asin(R_E / math.hypot(d, R_M))
    moon, p, m, to_earth = _limb_point(d, tilt_rad=frac_of_radius * rho)
    rho = math.asin(R_E / np.linalg.norm(p))
    beta = math.asin(m @ to_earth)
    expected = 1.0 - _segment_fraction(beta / rho)
    _, disk = rim.earth_visibility(p[None], m[None], np.eye(3), GRID, per_pixel=False)
    assert disk[0] == pytest.approx(expected, abs=0.01)


def test_pixel_fractions_are_sub_pixel_and_agree_with_a_fine_binary_grid():
    """Per-pixel visible fractions on the 75 x 30 grid equal the share of visible
    centres of a 12x finer grid (binary test, no ramp) to a few percent of a pixel."""
    moon, p, m, _ = _limb_point(384400.0, tilt_rad=0.004)
    frac, _ = rim.earth_visibility(p[None], m[None], np.eye(3), GRID)
    fine, parent = GRID.supersampled(12)
    x = R_E * fine.normals
    facing = np.einsum("ki,ki->k", fine.normals, x - p) < 0
    up = (x - p) @ m > 0
    ref = np.bincount(parent, weights=fine.solid_angle * (facing & up), minlength=GRID.n_pix)
    ref /= np.bincount(parent, weights=fine.solid_angle, minlength=GRID.n_pix)
    cut = (frac[0] > 0.02) & (frac[0] < 0.98) & (ref > 0.02) & (ref < 0.98)
    assert cut.sum() >= 10  # the horizon really crosses pixels
    inner = cut & np.isin(np.arange(GRID.n_pix), parent[facing])  # away from the Earth's limb
    assert np.max(np.abs(frac[0][inner] - ref[inner])) < 0.06
    assert np.mean(np.abs(frac[0][inner] - ref[inner])) < 0.02


# --- sampling ---------------------------------------------------------------------------

def test_sampling_geometry(fig3_instant):
    s = _samples(fig3_instant, lines=9, points=12, resolution_arcsec=0.4, subsamples=4)
    frame = s["frame"]
    # Topocentric angular radius of the Moon: asin(R / distance), about 921" here.
    dist = np.linalg.norm(fig3_instant["moon_km"] - fig3_instant["observer_km"])
    assert frame["radius_rad"] / rim.ARCSEC_RAD == pytest.approx(
        math.degrees(math.asin(R_M / dist)) * 3600, rel=1e-12)
    assert 900 < frame["radius_rad"] / rim.ARCSEC_RAD < 940
    # Consecutive points of a line are one resolution element apart on the sky.
    c = s["center_direction"][s["line"] == 4]
    chord = np.linalg.norm(c[1:] - c[:-1], axis=1)
    assert np.allclose(np.degrees(2 * np.arcsin(chord / 2)) * 3600, 0.4, rtol=1e-6)
    # ... and point 0 lies on the limb: its line of sight grazes the sphere.
    w = fig3_instant["moon_km"] - fig3_instant["observer_km"]
    miss = np.linalg.norm(np.cross(c[0], w))
    assert miss == pytest.approx(R_M, rel=1e-9)
    # Point 0 straddles the limb: half of its 4 x 4 sub-samples are off the disk.
    limb = s["depth"] == 0
    assert np.allclose(s["on_disk"][limb].mean(axis=1), 0.5)
    assert np.all(s["on_disk"][~limb])
    # The dark limb: no sub-sample is sunlit, lines within 80 deg of the anti-Sun point.
    assert np.nanmax(s["sun_sine"]) < 0
    assert np.all(np.abs(s["phi_deg"]) < 80.0)
    assert np.allclose(np.diff(s["phi_deg"]), 160.0 / 9)


@pytest.mark.parametrize("sun_sine", [0.1, -0.002])  # -0.002: the upper limb (0.27 deg) up
def test_sunlit_samples_are_refused(fig3_instant, sun_sine):
    s = _samples(fig3_instant, lines=2, points=3, resolution_arcsec=0.4, subsamples=1)
    s["sun_sine"] = np.where(s["on_disk"], sun_sine, np.nan)
    with pytest.raises(ValueError, match="sunlit"):
        rim.rim_matrix(s, fig3_instant["sun_km"], fig3_instant["earth_rot"], GRID)


def test_visibility_falls_monotonically_towards_the_limb(fig3_instant):
    s = _samples(fig3_instant, lines=9, points=20, resolution_arcsec=0.07, subsamples=2)
    vis = rim.point_visibility(s, fig3_instant["earth_rot"], GRID).reshape(9, 20)
    # Along every line, from the interior out to the limb point (depth 0), it never rises.
    assert np.all(np.diff(vis, axis=1) >= -1e-9)
    assert np.allclose(vis[:, -1], 1.0)  # deep inside the whole Earth is up
    assert np.min(vis[:, 0]) < 0.5  # earthrise at the limb ...
    assert np.all(vis[:, 0] < 1.0)  # ... on every line


# --- the transfer matrix ----------------------------------------------------------------

def test_deep_rows_equal_the_single_pixel_earthshine_model(fig3_instant):
    """Far inside the limb the whole Earth is above the horizon: a row (one sub-sample)
    equals the single-pixel model of moonshine.transport.earthshine at that lunar point."""
    g = fig3_instant
    s = _samples(g, lines=3, points=30, resolution_arcsec=0.4, subsamples=1)
    A = rim.rim_matrix(s, g["sun_km"], g["earth_rot"], GRID)
    assert np.all(A >= 0)
    vis = rim.point_visibility(s, g["earth_rot"], GRID)
    deep = np.flatnonzero((vis == 1.0) & (s["depth"] >= 10))[::7]
    assert len(deep) >= 5
    for r in deep:
        B, kept, _ = es.earthshine_matrix(*_one_time(g), GRID, [s["lat_deg"][r]],
                                          [s["lon_deg"][r]])
        assert kept.tolist() == [0]
        np.testing.assert_allclose(A[r], B[0], rtol=1e-8, atol=1e-9 * B.max())


def test_rows_with_sub_samples_converge_to_the_earthshine_value(fig3_instant):
    """With 4 x 4 sub-samples, rows converge inwards to the single-pixel value at the
    point centre (the element is tiny), while at the limb the horizon hides most of it."""
    g = fig3_instant
    s = _samples(g, lines=2, points=40, resolution_arcsec=0.4, subsamples=4)
    A = rim.rim_matrix(s, g["sun_km"], g["earth_rot"], GRID)
    assert np.all(A >= 0)
    es_rows = [es.earthshine_matrix(*_one_time(g), GRID, [s["lat_deg"][r]],
                                    [s["lon_deg"][r]])[0][0].sum() for r in (1, 5, 39)]
    rel = [abs(A[r].sum() / e - 1) for r, e in zip((1, 5, 39), es_rows, strict=True)]
    assert rel[2] < 1e-4
    assert rel[1] < 1e-3
    assert rel[2] <= rel[1] <= rel[0]
    assert A[0].sum() < 0.5 * A[39].sum()  # the limb element: half sky, Earth half set


def test_earthrise_rows_match_a_finely_sampled_earthshine_kernel(fig3_instant):
    """Rows whose Earth is partly below the horizon (depths 1-7 at 0.07", one sub-sample)
    against the single-pixel earthshine kernel at the same lunar point with 16 x 16
    sub-pixels: an independent code path that decides the horizon at each sub-pixel centre
    (no analytic ramp) and evaluates r, cos_emit, cos_inc and the BRDF per sub-pixel.

    The rim matrix uses 4 x 4 sub-pixels.  Whole rows agree to 3e-3 (sums) and 5e-3 of the
    row maximum (pixels), but at that resolution the ramp moves a row by less than the
    other sub-pixel errors (a binary horizon test passes both).  So the ramp is checked on
    its own pixels: those the horizon crosses, and neither the terminator nor the Earth's
    limb (decided at pixel centres by both codes), as seen on the 16x grid.  Their sum
    agrees to 1e-2 and without bias; weighting a cut pixel by its visible fraction times
    the centre height, or dropping the ramp, biases it by -1e-2 to -3e-2 on every row.
    Measured: sums 8e-4 (43% visible) and 3e-5 (whole Earth up), pixels 3.5e-3, horizon
    bands 4.9e-3 at most, 1e-3 on average."""
    g = fig3_instant
    s = _samples(g, lines=3, points=8, resolution_arcsec=0.07, subsamples=1)
    A = rim.rim_matrix(s, g["sun_km"], g["earth_rot"], GRID, supersample=4)
    vis = rim.point_visibility(s, g["earth_rot"], GRID)
    fine, parent = GRID.supersampled(16)
    normal = fine.normals @ g["earth_rot"].T
    lit = normal @ g["sun_km"] > 0

    def n_sub(flag):  # per grid pixel, how many of its 256 sub-pixels have the flag
        return np.bincount(parent, weights=flag, minlength=GRID.n_pix)

    rows = np.flatnonzero(s["depth"] >= 1)
    assert np.min(vis[rows]) < 0.5  # the horizon really cuts the Earth
    band_err = []
    for r in rows:
        B, kept, _ = es.earthshine_matrix(*_one_time(g), GRID, [s["lat_deg"][r]],
                                          [s["lon_deg"][r]], supersample=16)
        assert kept.tolist() == [0]
        B = B[0]
        assert A[r].sum() == pytest.approx(B.sum(), rel=3e-3), (r, vis[r])
        assert np.max(np.abs(A[r] - B)) < 5e-3 * B.max(), (r, vis[r])
        p, m = s["position_km"][r, 0], s["normal"][r, 0]
        d = R_E * normal - p
        up = n_sub(d @ m > 0)
        band = (up > 0) & (up < 256) & (n_sub(lit & (np.einsum("ki,ki->k", normal, d) < 0))
                                        == 256)  # cut by the horizon only
        if band.sum() >= 10:
            band_err.append(A[r][band].sum() / B[band].sum() - 1)
    assert len(band_err) >= 8
    assert np.max(np.abs(band_err)) < 1e-2
    assert abs(np.mean(band_err)) < 3e-3


def test_transfer_stage_contract(tmp_path):
    from moonshine.config import Experiment
    from moonshine.pipeline import run

    exp = Experiment.model_validate({
        "name": "rim-test", "kind": "rim", "observer": {"site": "boston"},
        "time": {"at": "2010-08-03T06:00:00Z"}, "grid": {"kind": "latlon", "n_lon": 24,
                                                           "n_lat": 12},
        "target": {"body": "moon", "brdf": {"model": "hapke"},
                   "sample_points": {"lines": 5, "points": 8, "resolution_arcsec": 0.07,
                                     "subsamples": 2}},
        "scene": {"bands": ["gray"]}, "output": {"dir": str(tmp_path / "out")}})
    recs = run(exp, tmp_path / "cache", until="transfer")
    import h5py

    with h5py.File(recs[-1]["path"], "r") as f:
        assert f["A"].shape == (40, 288)
        assert f.attrs["n_rows"] == 40
        assert np.all(f["time_index"][:] == 0) and np.all(f["bin"][:] == 0)
        np.testing.assert_allclose(f["coverage"][:], f["A"][:].sum(axis=0))
        assert np.all(f["A"][:] >= 0)
        assert "summary" in f.attrs
        assert f["depth"][:].tolist() == list(range(8)) * 5
        geo = json.loads(f.attrs["geometry"])[0]
        assert 0 <= geo["bright_limb_pa_deg"] < 360
        assert f.attrs["max_sun_altitude_deg"] < 0


@pytest.mark.slow
def test_small_rim_experiment_end_to_end(tmp_path):
    """A coarse rim experiment through the report, then the two-run panel (Fig. 3d-i)."""
    from moonshine.config import Experiment
    from moonshine.pipeline import run
    from moonshine.stages_rim import rim_panel

    dirs = []
    for res in (0.4, 0.07):
        out = tmp_path / f"rim-{res}"
        exp = Experiment.model_validate({
            "name": f"rim-{res}", "kind": "rim", "observer": {"site": "boston"},
            "time": {"at": "2010-08-03T06:00:00Z"},
            "grid": {"kind": "latlon", "n_lon": 24, "n_lat": 12},
            "target": {"sample_points": {"lines": 9, "points": 15, "resolution_arcsec": res,
                                         "subsamples": 2}},
            "scene": {"bands": ["r", "g", "b"]}, "noise": {"psnr_db": [40, 80]},
            "output": {"dir": str(out)}})
        run(exp, tmp_path / "cache")
        met = json.loads((out / "metrics.json").read_text())
        assert [r["noise_psnr_db"] for r in met["runs"]] == [40.0, 80.0]
        assert met["n_observations"] == 135
        assert (out / "figures" / "fig3.png").exists()
        assert not (out / "figures" / "light_curve.png").exists()
        dirs.append(out)
    path = rim_panel(dirs, tmp_path / "panel.png")
    assert path.stat().st_size > 10_000


def test_realizations_average_independent_noise_draws(tmp_path):
    """noise.realizations: 3 noisy photos of one geometry.  Each noise level reports the mean
    of its three reconstructions' scores (recomputed here) and their spread; repeat 0 is the
    single-realization experiment."""
    from moonshine.config import Experiment
    from moonshine.pipeline import run

    def experiment(name, noise):
        return Experiment.model_validate({
            "name": name, "kind": "rim", "observer": {"site": "boston"},
            "time": {"at": "2010-08-03T06:00:00Z"},
            "grid": {"kind": "latlon", "n_lon": 24, "n_lat": 12},
            "target": {"sample_points": {"lines": 5, "points": 8, "resolution_arcsec": 0.07,
                                         "subsamples": 2}},
            "scene": {"bands": ["r", "g", "b"]}, "noise": noise,
            "output": {"dir": str(tmp_path / name), "figures": False}})

    for name, noise in (("one", {"psnr_db": [40, 80]}),
                        ("three", {"psnr_db": [40, 80], "realizations": 3})):
        run(experiment(name, noise), tmp_path / "cache")
    m1 = json.loads((tmp_path / "one" / "metrics.json").read_text())
    m3 = json.loads((tmp_path / "three" / "metrics.json").read_text())
    assert "realizations" not in m1 and m3["realizations"] == 3
    for r1, r3 in zip(m1["runs"], m3["runs"], strict=True):
        assert r3["noise_psnr_db"] == r1["noise_psnr_db"] and r3["realizations"] == 3
        values = np.array([p["psnr_db"] for p in r3["per_realization"]])
        assert values[0] == pytest.approx(r1["psnr_db"], abs=1e-12)
        assert r3["psnr_db"] == pytest.approx(values.mean(), abs=1e-12)
        assert r3["spread"]["psnr_db"]["std"] == pytest.approx(values.std(ddof=1), abs=1e-12)
        assert len(set(np.round(values, 9))) == 3
    assert m3["psnr_db"] == m3["runs"][0]["psnr_db"]
    # r and SSIM of several bands: the means of the bands', with the repeats the means of
    # the repeats' (the summary's "r the mean of 3 bands'" holds for both)
    for m in (m1, m3):
        for key in ("pearson_r", "ssim"):
            assert m[key] == pytest.approx(np.mean([m["bands"][b][key] for b in "rgb"]),
                                           abs=1e-12)
    assert all(m3["bands"][b]["psnr_db"] != m1["bands"][b]["psnr_db"] for b in "rgb")
    assert (m1["headline_run"], m3["headline_run"]) == ("40 dB",
                                                        "40 dB, the mean of 3 realizations")


def test_rim_stages_built_on_generic_ones_carry_their_versions(monkeypatch):
    """A new version of a generic stage changes the key of the rim stage that runs it."""
    from moonshine import pipeline

    pipeline.register_stages()
    for name in ("observe", "reconstruct", "report"):
        generic = pipeline.get_stage(None, name).version
        rim = pipeline.get_stage("rim", name).version
        assert rim.startswith(generic + ".") and rim != generic
    monkeypatch.setitem(pipeline.STAGES, (None, "observe"),
                        pipeline.Stage("observe", "99", (), (), None))
    assert pipeline.extends("observe", "2") == "99.2"


def test_lines_deeper_than_the_moons_radius_are_refused_by_name(fig3_instant):
    """55 points of 30" reach 1,650" in from the limb: past the centre of a Moon whose
    apparent radius at the Fig. 3 instant is 15-17' (900-1,000"; the Moon spans 29-34')."""
    with pytest.raises(ValueError, match=r'target.sample_points: 55 points x 30" reach 1650" '
                                         r"inside the limb, past the Moon's centre \(its "
                                         r'apparent radius is 9\d\d" then\)'):
        _samples(fig3_instant, lines=4, points=55, resolution_arcsec=30.0)
