"""Cloud model: ISCCP-like statistics, exact latent covariance, AR(1) persistence."""

import json
import time

import h5py
import numpy as np
import pytest
from scipy.stats import multivariate_normal, norm

from moonshine import clouds as C
from moonshine.grids import HealpixGrid, LatLonGrid

GRID = LatLonGrid(75, 30)


@pytest.fixture(scope="module")
def year():
    """A year of daily cover on the paper's 75 x 30 grid, and how long it took."""
    t0 = time.perf_counter()
    cover = C.cloud_cover(GRID, 365)
    return cover, time.perf_counter() - t0


def test_global_mean_cover(year):
    """ISCCP / the paper: about 64% of the Earth is cloud covered on average."""
    cover, seconds = year
    area = GRID.solid_angle / GRID.solid_angle.sum()
    assert cover.mean(axis=0) @ area == pytest.approx(0.64, abs=0.02)
    assert cover.min() >= 0.0 and cover.max() <= 1.0
    assert seconds < 10.0  # a year at 75 x 30 takes ~0.2 s here


def test_expected_cover_mean_is_exact():
    for grid, target in ((GRID, 0.64), (HealpixGrid(8), 0.67), (LatLonGrid(12, 7), 0.5)):
        f = C.expected_cover(grid, target)
        assert np.sum(f * grid.solid_angle) / (4 * np.pi) == pytest.approx(target, abs=1e-12)


def test_zonal_climatology(year):
    """ITCZ (0-10 N) cloudier than the 20-30 N desert belt; storm tracks (50-60) too."""
    cover, _ = year
    lat = np.degrees(GRID.lat_rad)
    band = lambda lo, hi: cover[:, (lat > lo) & (lat < hi)].mean()
    assert band(0, 10) > band(20, 30) + 0.1
    assert band(50, 60) > band(20, 30) + 0.1
    assert band(-60, -50) > band(-30, -20) + 0.1


def test_lag_one_autocorrelation():
    """Day-to-day correlation of the latent field is exp(-1 / lifetime) (AR(1))."""
    grid = LatLonGrid(24, 12)
    for lifetime in (3.0, 1.5):
        z = C.latent_field(grid, 3000, lifetime_days=lifetime, seed=3)
        r1 = np.sum(z[1:] * z[:-1]) / np.sum(z[:-1] ** 2)  # known zero mean
        assert r1 == pytest.approx(np.exp(-1.0 / lifetime), abs=0.02)
        assert np.mean(z**2) == pytest.approx(1.0, abs=0.05)


def test_latent_covariance_is_exact():
    """Synthesis basis B and spectrum C_l give B diag(C_l) B^T = exp(-d^2 / 2L^2) with
    d the chord distance, evaluated directly (the exp(k cos) Bessel expansion)."""
    grid = LatLonGrid(16, 9)
    for length in (1000.0, 2500.0):
        c_l = C.latent_spectrum(length)
        lmax = len(c_l) - 1
        synth = C._Synthesis(grid.lat_rad, grid.lon_rad, lmax)
        cos_mask, sin_mask = synth.mask_cos, synth.mask_sin
        n_coef = cos_mask.sum() + sin_mask.sum()
        a_cos = np.zeros((n_coef, lmax + 1, lmax + 1))
        a_sin = np.zeros_like(a_cos)
        ic, jc = np.nonzero(cos_mask)
        isn, jsn = np.nonzero(sin_mask)
        k = np.arange(n_coef)
        a_cos[k[: len(ic)], ic, jc] = np.sqrt(c_l)[ic]
        a_sin[k[len(ic):], isn, jsn] = np.sqrt(c_l)[isn]
        basis = synth(a_cos, a_sin)  # (n_coef, n_pix), scaled by sqrt(C_l)
        cov = basis.T @ basis
        chord = np.linalg.norm(grid.normals[:, None] - grid.normals[None], axis=-1) * 6371.0
        np.testing.assert_allclose(cov, np.exp(-chord**2 / (2 * length**2)), atol=1e-7)


def test_fractional_cover_expectation():
    """E[Phi((z + mu) / s)] over z ~ N(0, 1) (sampled) equals the target mean cover."""
    z = np.random.default_rng(5).standard_normal(400_000)
    for target, s in ((0.64, 0.5), (0.2, 0.3), (0.9, 1.0)):
        assert C.cover_from_latent(z, target, s).mean() == pytest.approx(target, abs=2e-3)


def test_reproducible_and_seeded():
    grid = LatLonGrid(12, 6)
    a = C.cloud_cover(grid, 100, seed=11)
    np.testing.assert_array_equal(a, C.cloud_cover(grid, 100, seed=11))
    np.testing.assert_array_equal(a[:30], C.cloud_cover(grid, 30, seed=11))  # prefix-stable
    b = C.cloud_cover(grid, 100, seed=12)
    assert np.abs(a - b).mean() > 0.1


def test_cloudy_and_mean_maps():
    grid = LatLonGrid(12, 6)
    x = np.vstack([np.full(grid.n_pix, 0.1), np.linspace(0, 0.8, grid.n_pix)])
    np.testing.assert_allclose(C.cloudy_map(x, np.zeros(grid.n_pix), 0.6), x)
    np.testing.assert_allclose(C.cloudy_map(x, np.ones(grid.n_pix), 0.6), 0.6)
    cover = C.cloud_cover(grid, 3000, seed=1)
    maps = C.cloudy_map(x, cover, 0.6)
    assert maps.shape == (3000, 2, grid.n_pix)
    # The mean cloud map is the expectation over realizations.
    np.testing.assert_allclose(maps.mean(axis=0), C.mean_cloud_map(x, grid, 0.64, 0.6),
                               atol=0.02)


def test_surface_from_mean_map_inverts_the_mean_map():
    grid = LatLonGrid(12, 6)
    x = np.linspace(0.0, 0.9, grid.n_pix)
    mean = C.mean_cloud_map(x[None], grid, 0.64, 0.6)[0]
    np.testing.assert_allclose(C.surface_from_mean_map(mean, grid, 0.64, 0.6), x, atol=1e-12)
    # Brighter than full cloud cover allows: the surface is clipped to albedo 1.
    assert np.all(C.surface_from_mean_map(np.full(grid.n_pix, 2.0), grid) == 1.0)


def test_deviation_covariance_uniform_surface():
    """Uniform surface 0.1 under clouds of albedo 0.6: t = 0.5 (c - E c); per pixel
    Var c = Phi2(h, h; rho) - Phi(h)^2 with h = mu / sqrt(1 + s^2), rho = 1 / (1 + s^2)
    (bivariate normal CDF, scipy.stats), the closed form of the probit cover."""
    grid = LatLonGrid(24, 12)
    x = np.full((1, grid.n_pix), 0.1)
    dv = C.deviation_covariance(grid, x, n_days=2000, seed=4)
    f = C.expected_cover(grid)
    s = C.SOFTNESS
    rho = 1.0 / (1.0 + s**2)
    rings = np.unique(f)
    var = {v: multivariate_normal(mean=[0, 0], cov=[[1, rho], [rho, 1]]).cdf(
        [norm.ppf(v)] * 2) - v**2 for v in rings}
    expected = 0.25 * np.array([var[v] for v in f])
    area = grid.solid_angle / grid.solid_angle.sum()
    assert dv.sigma[0] == pytest.approx(np.sqrt(expected @ area), rel=0.05)
    np.testing.assert_allclose(dv.pixel_sigma[0] ** 2, expected, rtol=0.25)
    # Between pixels: Cov(c_i, c_j) = Phi2(h_i, h_j; r_ij / (1 + s^2)) - E c_i E c_j with
    # r_ij the latent correlation (exp(-chord^2 / 2L^2), 0.25 at the 15-degree spacing of
    # the equatorial ring); F F^T averaged over the ring's neighbours matches it (measured
    # ratio 0.99; against a latent length of 2,000 km it is 0.35, of 500 km 59).
    ring = np.flatnonzero(grid.lat_rad == grid.lat_rad[np.argmin(np.abs(grid.lat_rad))])
    F = dv.factor[0]
    h = norm.ppf(f[ring[0]])
    r = C.latent_covariance(grid.normals[ring[0]] @ grid.normals[ring[1]]) / (1.0 + s**2)
    exact = 0.25 * (multivariate_normal(mean=[0, 0], cov=[[1, r], [r, 1]]).cdf([h, h])
                    - f[ring[0]] ** 2)
    empirical = np.mean(np.sum(F[ring] * F[np.roll(ring, -1)], axis=1))
    assert empirical == pytest.approx(exact, rel=0.15)
    # Correlated over roughly the latent length (1000 km): an e-folding of 5-20 deg.
    assert 5.0 < dv.length_deg[0] < 20.0
    dense = dv.dense(grid)
    np.testing.assert_allclose(np.diag(dense), dv.sigma[0] ** 2)
    assert dv.factor.shape == (1, grid.n_pix, 2000)


@pytest.fixture(scope="module")
def clouds_run(tmp_path_factory):
    """configs/earth-clouds.yaml over four months, Gaussian prior: metrics.json."""
    import yaml

    from moonshine import config, pipeline

    from .conftest import ROOT

    work = tmp_path_factory.mktemp("clouds")
    cfg = yaml.safe_load((ROOT / "configs" / "earth-clouds.yaml").read_text())
    cfg["time"]["stop"] = "2010-05-01T00:00:00Z"
    cfg["reconstruction"]["prior"] = "gaussian"
    cfg["output"] = {"figures": True, "fits": False, "dir": str(work / "results")}
    path = work / "clouds.yaml"
    path.write_text(yaml.safe_dump(cfg))
    pipeline.run(config.load(path), work / "cache")
    return json.loads((work / "results" / "metrics.json").read_text()), work / "results"


def test_nightly_earthshine_variation_matches_bbso(clouds_run):
    """Goode et al. (2001, GRL 28, 1671): BBSO earthshine shows ~5% daily variations of
    the Earth's reflectance from weather; the simulated clouds' night-to-night effect on
    the same signal is of that order (4.9% over the year; a third of it is sampled here)."""
    stats = clouds_run[0]["clouds"]
    assert 0.03 < stats["nightly_variation"] < 0.07
    assert stats["mean_cover"] == pytest.approx(0.64, abs=0.03)
    assert 0.1 < stats["pixel_cover_std"] < 0.3


def test_three_variants_are_scored_against_the_mean_cloud_map(clouds_run):
    """Fig. 6 (d)-(f): baseline, i.i.d. and marginalized runs; marginalizing the nights'
    clouds beats treating them as i.i.d. noise by far more than the 3 dB asked."""
    metrics, results = clouds_run
    by = {r["variant"]: r for r in metrics["runs"]}
    assert set(by) == {"baseline", "iid", "marginalized"}
    assert by["marginalized"]["psnr_db"] > by["iid"]["psnr_db"] + 3.0
    assert by["baseline"]["psnr_db"] > by["marginalized"]["psnr_db"]
    assert (results / "figures" / "clouds.png").stat().st_size > 0
    assert metrics["psnr_db"] == by["marginalized"]["psnr_db"]  # the top level: (f)
    assert metrics["headline_run"].startswith("marginalized, ")


def test_sigma_t_takes_the_surface_from_the_data(clouds_run):
    """``Sigma_t`` scales with the contrast ``albedo - surface`` and the surface is the
    unknown: the reconstruction estimates it (pilot_surface) and never opens the scene."""
    from moonshine.pipeline import STAGES, register_stages

    register_stages()
    for (kind, name), st in STAGES.items():
        if name == "reconstruct":
            assert "scene" not in st.upstream, kind
    (path,) = (clouds_run[1].parent / "cache" / "reconstruct").glob("*.h5")
    with h5py.File(path) as f:
        info = json.loads(f.attrs["sigma_t"])
    assert "estimated from the data" in info[0]["surface"]


def test_persistent_clouds_marginalized_through_the_config(clouds_run):
    """``marginalize.persistence_days: from-clouds``: nights correlated exp(-1/3) per day,
    as the simulated clouds; the solve still beats the i.i.d. treatment by far."""
    import yaml

    from moonshine import config, pipeline

    work = clouds_run[1].parent
    cfg = yaml.safe_load((work / "clouds.yaml").read_text())
    cfg["reconstruction"]["marginalize"]["persistence_days"] = "from-clouds"
    cfg["output"] = {"figures": False, "fits": False, "dir": str(work / "persistent")}
    path = work / "persistent.yaml"
    path.write_text(yaml.safe_dump(cfg))
    records = pipeline.run(config.load(path), work / "cache")
    assert [r["name"] for r in records if r.get("computed")] == ["reconstruct", "report"]
    with h5py.File(next(r["path"] for r in records if r["name"] == "reconstruct")) as f:
        assert json.loads(f.attrs["sigma_t"])[0]["persistence_rho_per_day"] == pytest.approx(
            np.exp(-1.0 / 3.0))
    by = {r["variant"]: r for r in json.loads(
        (work / "persistent" / "metrics.json").read_text())["runs"]}
    assert by["marginalized"]["psnr_db"] > by["iid"]["psnr_db"] + 3.0


@pytest.mark.slow  # ~130 s: CG on a grid the explicit path solves in 30 s
def test_marginalized_solve_goes_matrix_free_over_the_memory_budget(clouds_run):
    """With the normal matrix over ``memory_budget_gb`` the nights are whitened on the
    streamed operator and solved by CG: the same maps as the explicit normal equations
    (Cholesky) within the stochastic strength's scatter."""
    import yaml

    from moonshine import config, pipeline

    work = clouds_run[1].parent
    cfg = yaml.safe_load((work / "clouds.yaml").read_text())
    cfg["reconstruction"]["memory_budget_gb"] = 0.01  # 2,250 pixels need 0.04 GB
    cfg["output"] = {"figures": False, "fits": False, "dir": str(work / "streamed")}
    path = work / "streamed.yaml"
    path.write_text(yaml.safe_dump(cfg))
    records = pipeline.run(config.load(path), work / "cache")
    with h5py.File(next(r["path"] for r in records if r["name"] == "reconstruct")) as f:
        assert all(d[0]["solver"] == "matrix-free CG"
                   for d in json.loads(f.attrs["variant_diagnostics"]))
    new = {r["variant"]: r for r in json.loads(
        (work / "streamed" / "metrics.json").read_text())["runs"]}
    for run in clouds_run[0]["runs"]:
        assert new[run["variant"]]["psnr_db"] == pytest.approx(run["psnr_db"], abs=0.3)
        assert new[run["variant"]]["pearson_r"] == pytest.approx(run["pearson_r"], abs=0.02)
