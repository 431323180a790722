"""Image-quality metrics against closed forms and an explicit-loop SSIM (Wang et al. 2004)."""

import numpy as np
import pytest
from scipy.stats import norm, pearsonr

from moonshine.grids import HealpixGrid, LatLonGrid
from moonshine.metrics import (
    coverage_mask,
    hemisphere_metrics,
    longitude_mask,
    map_metrics,
    pearson_r,
    pool_std_calibrations,
    psnr_db,
    ssim,
    ssim_map,
    std_calibration,
)


def test_psnr_closed_form_and_mask():
    truth = np.zeros(10)
    # A uniform error of 0.1 at peak 1: MSE 0.01, PSNR = 10 log10(1 / 0.01) = 20 dB.
    assert np.isclose(psnr_db(truth + 0.1, truth), 20.0)
    est = truth + 0.1
    est[:5] = 5.0  # masked-out pixels do not count
    mask = np.arange(10) >= 5
    assert np.isclose(psnr_db(est, truth, mask), 20.0)
    assert psnr_db(truth, truth) == np.inf


def test_pearson_matches_scipy_and_limits():
    rng = np.random.default_rng(0)
    a, b = rng.random(50), rng.random(50)
    assert np.isclose(pearson_r(a, b), pearsonr(a, b)[0])
    assert np.isclose(pearson_r(a, 3 * a + 1), 1.0)
    assert np.isclose(pearson_r(a, -a), -1.0)


def test_pearson_of_several_bands_is_the_mean_of_the_bands():
    """Three bands at mean levels 0.05, 0.2 and 0.6 with independent structure: r is the
    mean of the bands' scipy r, and a map of the bands' means alone scores 0 (pooled,
    it would score about 0.95)."""
    rng = np.random.default_rng(1)
    truth = np.array([0.05, 0.2, 0.6])[:, None] + 0.02 * rng.standard_normal((3, 200))
    est = truth + 0.02 * rng.standard_normal((3, 200))
    mask = rng.random(200) < 0.7
    expect = np.mean([pearsonr(est[b, mask], truth[b, mask])[0] for b in range(3)])
    assert np.isclose(pearson_r(est, truth, mask), expect)
    means = truth.mean(axis=1, keepdims=True) + 1e-3 * rng.standard_normal((3, 200))
    assert abs(pearson_r(means, truth)) < 0.2
    assert pearsonr(means.ravel(), truth.ravel())[0] > 0.9


def direct_ssim(x, y, sigma=1.5, radius=5, c1=1e-4, c2=9e-4):
    """SSIM by explicit loops: Gaussian weights, latitude mirrored, longitude wrapped."""
    n_lat, n_lon = x.shape
    m = np.arange(-radius, radius + 1)
    k = np.exp(-0.5 * (m / sigma) ** 2)
    k /= k.sum()
    out = np.empty_like(x)
    for i in range(n_lat):
        for j in range(n_lon):
            sx = sy = sxx = syy = sxy = 0.0
            for a, ka in zip(m, k, strict=True):
                r = (i + a) % (2 * n_lat)  # half-sample mirror at the poles
                r = 2 * n_lat - 1 - r if r >= n_lat else r
                for b, kb in zip(m, k, strict=True):
                    c = (j + b) % n_lon
                    wgt = ka * kb
                    sx += wgt * x[r, c]
                    sy += wgt * y[r, c]
                    sxx += wgt * x[r, c] ** 2
                    syy += wgt * y[r, c] ** 2
                    sxy += wgt * x[r, c] * y[r, c]
            vx, vy, cxy = sxx - sx**2, syy - sy**2, sxy - sx * sy
            out[i, j] = ((2 * sx * sy + c1) * (2 * cxy + c2)) / (
                (sx**2 + sy**2 + c1) * (vx + vy + c2)
            )
    return out


def test_ssim_map_equals_explicit_loops():
    rng = np.random.default_rng(1)
    x = rng.random((5, 7))
    y = np.clip(x + 0.2 * rng.normal(size=x.shape), 0, 1)
    np.testing.assert_allclose(ssim_map(x, y), direct_ssim(x, y), rtol=1e-10)


def test_ssim_identity_constants_and_wrap():
    grid = LatLonGrid(12, 6)
    x = np.random.default_rng(2).random(grid.n_pix)
    assert np.isclose(ssim(x, x, grid), 1.0)
    # Constant images: no variance, SSIM = (2 k1 k2 + C1) / (k1^2 + k2^2 + C1).
    k1, k2, C1 = 0.3, 0.5, 0.01**2
    ref = (2 * k1 * k2 + C1) / (k1**2 + k2**2 + C1)
    assert np.isclose(ssim(np.full(grid.n_pix, k1), np.full(grid.n_pix, k2), grid), ref)
    # Longitude wraps: rotating both maps in longitude leaves the SSIM unchanged.
    y = np.clip(x + 0.3 * np.random.default_rng(3).normal(size=grid.n_pix), 0, 1)
    roll = lambda v: np.roll(grid.to_image(v), 5, axis=1).ravel()
    assert np.isclose(ssim(roll(x), roll(y), grid), ssim(x, y, grid), rtol=1e-12)


def test_ssim_of_a_healpix_map_sees_its_structure():
    """On a coarse HEALPix map (nside 4, cells of 15 deg) SSIM ranks maps by structure:
    a good reconstruction near 1, the flat map at the mean and a shuffled map near 0
    (resampled to the 1-degree display image, the flat map scored 0.73 on the sculpture's
    sky, above some of its reconstructions)."""
    grid = HealpixGrid(4)
    n = grid.normals
    x = 0.5 + 0.25 * n[:, 2] + 0.4 * n[:, 0] * n[:, 1]
    rng = np.random.default_rng(0)
    assert ssim(x + 0.01 * rng.standard_normal(grid.n_pix), x, grid) > 0.9
    assert ssim(np.full(grid.n_pix, x.mean()), x, grid) < 0.3
    assert abs(ssim(rng.permutation(x), x, grid)) < 0.3


@pytest.mark.parametrize("nside", [1, 2, 4, 8, 16])
def test_ssim_of_a_healpix_map_sees_every_pixel(nside):
    """Noise on any one pixel lowers the SSIM (on a 4 nside x 2 nside image, the 2 nside
    rows missed half the 4 nside - 1 rings: noise on those pixels scored 1.0); a map equal
    to the truth but on the masked-out pixels scores 1 over the mask."""
    grid = HealpixGrid(nside)
    n = grid.normals
    x = 0.5 + 0.25 * n[:, 2] + 0.2 * n[:, 0]
    rng = np.random.default_rng(nside)
    pick = rng.choice(grid.n_pix, size=min(grid.n_pix, 24), replace=False)
    for p in pick:
        y = x.copy()
        y[p] += 0.3
        assert ssim(y, x, grid) < 1.0 - 1e-6, p
    mask = np.ones(grid.n_pix, bool)
    mask[pick[0]] = False
    y = x.copy()
    y[pick[0]] += 0.3
    assert ssim(y, x, grid, mask) < 1.0  # windows span the masked pixel's neighbours
    assert ssim(x, x, grid, mask) == pytest.approx(1.0)


def test_longitude_and_coverage_masks():
    grid = LatLonGrid(4, 2)  # centres at -135, -45, 45, 135 E
    west = longitude_mask(grid, -180, 0)
    np.testing.assert_array_equal(west, [1, 1, 0, 0, 1, 1, 0, 0])
    # 100 E eastward to 100 W (260 E) crosses the antimeridian: 135 E and 135 W.
    np.testing.assert_array_equal(longitude_mask(grid, 100, -100), [1, 0, 0, 1] * 2)
    assert longitude_mask(grid, -180, 180).all()
    np.testing.assert_array_equal(coverage_mask([0.0, 1e-4, 0.5, 1.0]), [0, 0, 1, 1])


def test_map_and_hemisphere_metrics():
    grid = LatLonGrid(12, 6)
    rng = np.random.default_rng(4)
    truth = rng.random(grid.n_pix)
    est = truth + 0.1
    m = map_metrics(est, truth, grid)
    assert set(m) == {"psnr_db", "pearson_r", "ssim"}
    assert np.isclose(m["psnr_db"], 20.0) and np.isclose(m["pearson_r"], 1.0)
    est_w = np.where(longitude_mask(grid, -180, 0), truth, truth + 0.1)
    h = hemisphere_metrics(est_w, truth, grid)
    assert h["west"]["psnr_db"] == np.inf and np.isclose(h["east"]["psnr_db"], 20.0)
    # Multi-band: PSNR pools all bands' masked pixels.
    two = map_metrics(np.stack([truth + 0.1, truth - 0.1]), np.stack([truth, truth]), grid)
    assert np.isclose(two["psnr_db"], 20.0)


def test_std_calibration_exact_case_and_gaussian_fractions():
    truth = np.zeros(4)
    # Errors of 0.5, 1.5 and 3 posterior stds; the fourth pixel is masked out.
    est, std = np.array([0.05, -0.3, 3.0, 9.0]), np.array([0.1, 0.2, 1.0, 1.0])
    c = std_calibration(est, std, truth, np.array([True, True, True, False]))
    assert c == pytest.approx({"within_1_std": 1 / 3, "within_2_std": 2 / 3,
                               "rms_z": np.sqrt((0.25 + 2.25 + 9.0) / 3), "n": 3})
    # A zero or non-finite std says nothing and is left out; none left: None.
    c = std_calibration(est, np.array([0.1, 0.0, np.nan, 1.0]), truth)
    assert c["n"] == 2 and c["within_1_std"] == 0.5
    assert std_calibration(est, np.zeros(4), truth)["rms_z"] is None
    # Errors drawn from the stated std: the normal distribution's 68.3% and 95.4%.
    rng = np.random.default_rng(2)
    std = rng.uniform(0.01, 0.2, (3, 20_000))
    est = std * rng.standard_normal(std.shape)
    c = std_calibration(est, std, np.zeros_like(est))
    assert abs(c["within_1_std"] - (norm.cdf(1) - norm.cdf(-1))) < 0.005
    assert abs(c["within_2_std"] - (norm.cdf(2) - norm.cdf(-2))) < 0.003
    assert abs(c["rms_z"] - 1.0) < 0.01 and c["n"] == 60_000
    # Pooled from parts (repeats of one experiment): as computed on all values at once.
    parts = [std_calibration(est[b], std[b] * (1 + b), np.zeros(20_000)) for b in range(3)]
    whole = std_calibration(est, std * np.arange(1, 4)[:, None], np.zeros_like(est))
    assert pool_std_calibrations(parts + [{"n": 0}]) == pytest.approx(whole)
    # One std map for every band: as if repeated per band.
    one = std_calibration(est, std[0], np.zeros_like(est))
    assert one == std_calibration(est, np.broadcast_to(std[0], est.shape), np.zeros_like(est))


def test_summarize_realizations_means_and_spread():
    """Means of nested numbers and equal-length lists; std with ddof=1 and its standard error
    (hand-computed for 1, 2, 6: mean 3, std sqrt(7), sem sqrt(7/3)); other values from the
    first realization; shared integer counts stay integers."""
    import math

    import pytest

    from moonshine.metrics import summarize_realizations

    per = [{"psnr_db": v, "n": 10, "regions": {"a": {"r": 2 * v}}, "strength": [v, 1.0],
            "label": f"x{v}"} for v in (1.0, 2.0, 6.0)]
    mean, spread = summarize_realizations(per, ("psnr_db", "missing"))
    assert mean == {"psnr_db": 3.0, "n": 10, "regions": {"a": {"r": 6.0}},
                    "strength": [3.0, 1.0], "label": "x1.0"}
    assert isinstance(mean["n"], int)
    assert set(spread) == {"psnr_db"}
    assert spread["psnr_db"]["std"] == pytest.approx(math.sqrt(7.0))
    assert spread["psnr_db"]["sem"] == pytest.approx(math.sqrt(7.0 / 3.0))
    assert (spread["psnr_db"]["min"], spread["psnr_db"]["max"], spread["psnr_db"]["n"]) == (
        1.0, 6.0, 3)
    single, sp1 = summarize_realizations(per[:1])
    assert single["psnr_db"] == 1.0 and sp1["psnr_db"]["std"] == 0.0


def test_coverage_rule_states_the_threshold():
    from moonshine.metrics import COVERAGE_RULE, DEFAULT_COVERAGE_THRESHOLD

    assert float(COVERAGE_RULE.split()[2]) == DEFAULT_COVERAGE_THRESHOLD
