"""Stage helpers with exact answers."""

import json

import numpy as np
import pytest

from moonshine.grids import LatLonGrid
from moonshine.inference import gaussian_precision
from moonshine.stages import (
    merge_band_diagnostics,
    noise_sigma,
    row_sums,
    sunlit_and_seen_from_moon,
    uniform_fit,
    uniform_fit_levels,
    write_fits_maps,
)


def test_fig4_region_geometry():
    """Sun and Moon over 0 N 0 E (new Moon), Moon at d = 384400 km: a point of the Earth
    (R = 6371 km) sees the Moon's centre above its horizon only within arccos(R / d) =
    89.05 deg of the sub-Moon point, not 90 (a Moon at infinity would light the band
    89.05-90 deg too).  Inside, the weight is cos(theta) * cos(z), with the Moon's zenith
    angle z from the Earth-centre / point / Moon triangle: cos z = (d cos theta - R) /
    sqrt(d^2 + R^2 - 2 d R cos theta).  Cell centres every 0.5 deg, so the band holds
    cells."""
    grid = LatLonGrid(720, 360)
    sun = np.array([1.496e8, 0.0, 0.0])
    d, R = 384400.0, 6371.0
    new = sunlit_and_seen_from_moon(grid, sun, np.array([d, 0.0, 0.0]), np.eye(3))
    full = sunlit_and_seen_from_moon(grid, -sun, np.array([d, 0.0, 0.0]), np.eye(3))
    assert np.all(full == 0)  # the lit side faces away from the Moon
    cos_t = np.cos(grid.lat_rad) * np.cos(grid.lon_rad)
    theta = np.degrees(np.arccos(cos_t))
    horizon = np.degrees(np.arccos(R / d))
    band = (theta > horizon) & (theta < 90.0)
    assert band.sum() > 1000 and np.all(new[band] == 0)
    inside = theta < horizon
    assert np.all(new[inside] > 0) and np.all(new[~inside] == 0)
    cos_z = (d * cos_t - R) / np.sqrt(d**2 + R**2 - 2 * d * R * cos_t)
    np.testing.assert_allclose(new[inside], (cos_t * cos_z)[inside], rtol=0, atol=1e-12)


def test_fig4_regions_outside_the_papers_instants_are_observed_ones():
    """A run that misses the paper's Fig. 4 instants shows three it observed (here the
    observed instants 40-59 of 100 hourly ones in 2011), never a daytime instant."""
    from moonshine.stages import _fig4_regions

    n = 100
    utc = np.datetime64("2011-03-01T00:00:00") + np.arange(n) * np.timedelta64(1, "h")
    eph = {"utc": np.array([f"{u}Z".encode() for u in utc]),
           "sun_km": np.tile([1.496e8, 0.0, 0.0], (n, 1)),
           "moon_km": np.tile([384400.0, 0.0, 0.0], (n, 1)),
           "earth_rot": np.tile(np.eye(3), (n, 1, 1))}
    observed = np.repeat(np.arange(40, 60), 3)  # rows: several points per instant
    rows, labels, title = _fig4_regions(eph, LatLonGrid(12, 6), observed)
    assert labels == [f"{utc[i]}Z" for i in (43, 49, 55)] and "observed" in title


def test_noise_from_psnr():
    y = np.array([[1.0, -4.0, 2.0]])
    assert np.allclose(noise_sigma(y, 60.0), 4.0e-3)


def test_band_diagnostics_merge_like_a_joint_solve():
    """Bands solved one at a time report as a joint solve does: one entry per band."""
    d = [{"strength": np.array([0.5]), "gaussian_strength": 2.0, "iterations": [7],
          "objective": [[3.0, 2.0]], "strength_method": "evidence"},
         {"strength": np.array([0.25]), "gaussian_strength": 4.0, "iterations": [9],
          "objective": [[5.0]], "strength_method": "evidence"}]
    m = merge_band_diagnostics(d)
    assert m == {"strength": [0.5, 0.25], "gaussian_strength": [2.0, 4.0],
                 "iterations": [7, 9], "objective": [[3.0, 2.0], [5.0]],
                 "strength_method": "evidence"}


def test_uniform_fit_is_the_least_squares_constant():
    """Rows s = A 1 = (2, 1) and y = (5, 1): level (2*5 + 1*1) / (4 + 1) = 2.2, scored
    against a truth of 2.0 and 2.6 on a two-pixel grid: rms error sqrt((0.04+0.16)/2)."""
    grid = LatLonGrid(2, 1)
    A = np.array([[1.0, 1.0], [0.0, 1.0]])
    levels = uniform_fit_levels(row_sums(A), np.array([[5.0, 1.0]]))
    assert np.allclose(levels, [2.2])
    fit = uniform_fit(levels, np.array([[2.0, 2.6]]), grid, np.ones(2))
    assert np.isclose(fit["psnr_db"], -10 * np.log10(0.1))


def test_uniform_fit_weights_rows_by_their_sigma_and_skips_gaps():
    """Row sums s = (1, 2, 4), y = (3, 2, NaN), sigma = (1, 2, 1): the weighted fit is
    (1*3/1 + 2*2/4) / (1/1 + 4/4) = 2; the NaN row is a gap."""
    levels = uniform_fit_levels(np.array([1.0, 2.0, 4.0]), np.array([[3.0, 2.0, np.nan]]),
                                np.array([[1.0, 2.0, 1.0]]))
    assert np.allclose(levels, [2.0])


def test_resolution_of_marginalized_normal_equations_is_that_of_the_whitened_system():
    """stages.identifiability on Eq. 3's normal equations equals the resolution of the
    rows whitened by the full block covariance C = blockdiag(A_i Sigma_t A_i^T) + eta^2 I,
    built densely and factored whole (an independent path)."""
    import scipy.linalg as sl

    from moonshine.identifiability import resolution_from_transfer
    from moonshine.inference import exponential_covariance, marginal_normal_equations
    from moonshine.stages import identifiability

    grid = LatLonGrid(8, 4)
    rng = np.random.default_rng(3)
    A = rng.random((30, grid.n_pix))
    bins = np.repeat([0, 1, 2], 10)
    eta = 0.05
    sigma_t = exponential_covariance(grid, 0.1, 30.0)
    ne = marginal_normal_equations(A, np.zeros(30), bins, eta, sigma_t=sigma_t)
    C = sl.block_diag(*(A[bins == b] @ sigma_t @ A[bins == b].T for b in range(3)))
    C += eta**2 * np.eye(30)
    W = sl.solve_triangular(sl.cholesky(C, lower=True), A, lower=True)
    res = identifiability(ne, grid, 0.3)
    ref = resolution_from_transfer(W, grid, 0.3, pixels=res["pixels"])
    np.testing.assert_allclose(res["diag"], ref["diag"], atol=1e-10)
    np.testing.assert_allclose(res["psf"], ref["psf"], atol=1e-10)
    # Clouds cost information: C >= eta^2 I, so at the same absolute prior (alpha) the
    # white-noise rows A / eta resolve more (trace of R rises with A^T C^-1 A).
    Q_trace = np.trace(gaussian_precision(*grid.differences()).toarray())
    white = resolution_from_transfer(A / eta, grid, res["alpha"] * Q_trace
                                     / np.trace((A / eta).T @ (A / eta)))
    assert white["alpha"] == pytest.approx(res["alpha"])
    assert white["dof"] > res["dof"] + 1.0


def test_a_results_folder_with_a_users_files_is_not_replaced(tmp_path):
    from moonshine.stages import check_replaceable, publish

    folder = tmp_path / "results" / "t"
    (folder / "figures").mkdir(parents=True)
    (folder / "metrics.json").write_text("{}")
    check_replaceable(folder, "t")  # an earlier result: replaceable
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"output.dir: .* \(notes.txt\), which publishing"):
        publish(folder, lambda tmp: {"psnr_db": 1.0}, "t")
    assert (folder / "notes.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="is a file"):
        check_replaceable(folder / "notes.txt", "t")
    with pytest.raises(ValueError, match=r"cannot make .*sub: .*notes.txt is a file"):
        check_replaceable(folder / "notes.txt" / "sub", "t")


def test_a_results_folder_is_checked_inside_and_out(tmp_path):
    """A user's file among the figures, a broken link and the cache folder are refused
    (publishing would delete them, fail, or swap the cache away)."""
    from moonshine.stages import check_replaceable

    folder = tmp_path / "results" / "t"
    (folder / "figures" / "sub").mkdir(parents=True)
    (folder / "metrics.json").write_text("{}")
    (folder / "figures" / "maps.png").write_bytes(b"")
    (folder / "figures" / "sculpture_table.md").write_text("| a |")  # the sculpture's
    (folder / "figures" / "my-notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"\(figures/my-notes.txt, figures/sub\), which "):
        check_replaceable(folder, "t")
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "gone")
    with pytest.raises(ValueError, match="output.dir: .*link is a broken symbolic link"):
        check_replaceable(link, "t")
    for cache in (folder, folder.parent, folder / "figures"):
        with pytest.raises(ValueError, match="overlaps the cache folder"):
            check_replaceable(folder, "t", cache_dir=cache)
    check_replaceable(tmp_path / "new", "t", cache_dir=tmp_path / "cache")


def test_another_experiments_result_is_not_replaced(tmp_path):
    from moonshine.stages import check_replaceable, publish

    folder = tmp_path / "shared-dir"
    publish(folder, lambda tmp: {"psnr_db": 1.0, "experiment": "earth-year"}, "earth-year")
    publish(folder, lambda tmp: {"psnr_db": 2.0, "experiment": "earth-year"}, "earth-year")
    with pytest.raises(ValueError, match=r"output.dir: .*shared-dir holds the result of "
                                         r"experiment 'earth-year', not 'mars-sim'"):
        check_replaceable(folder, "mars-sim")
    assert json.loads((folder / "metrics.json").read_text())["psnr_db"] == 2.0
    (folder / "metrics.json").write_text("{not json")  # judged by its entries alone
    check_replaceable(folder, "mars-sim")


def test_a_run_and_a_plan_of_one_experiment_do_not_replace_each_other(tmp_path):
    """Both folders hold metrics.json naming the experiment; what else they hold tells
    a plan (plan.h5, schedule.csv) from a run's result (reconstruction.h5)."""
    from moonshine.stages import PLAN_ENTRIES, check_replaceable, publish

    plan, run = tmp_path / "plan", tmp_path / "run"

    def planned(tmp):
        (tmp / "schedule.csv").write_text("utc\n")
        return {"experiment": "e"}

    def reconstructed(tmp):
        (tmp / "reconstruction.h5").write_bytes(b"")
        return {"experiment": "e"}

    publish(plan, planned, "e", entries=PLAN_ENTRIES)
    publish(run, reconstructed, "e")
    publish(plan, planned, "e", entries=PLAN_ENTRIES)  # each replaces its own kind
    with pytest.raises(ValueError, match=r"output.dir: .*plan holds a plan \(moonshine plan\)"):
        check_replaceable(plan, "e")
    with pytest.raises(ValueError, match=r"output.dir: .*run holds a run's result"):
        publish(run, planned, "e", entries=PLAN_ENTRIES)
    assert (plan / "schedule.csv").exists() and (run / "reconstruction.h5").exists()


def test_a_fixed_strength_too_small_is_a_value_error_naming_the_field():
    from moonshine.config import Reconstruction
    from moonshine.inference import accumulate, row_chunks
    from moonshine.stages import solve

    grid = LatLonGrid(12, 6)
    A = np.random.default_rng(0).random((3, grid.n_pix))  # 3 rows for 72 pixels
    ne = accumulate(row_chunks(A), A @ np.full(grid.n_pix, 0.3), 1e-3)
    with pytest.raises(ValueError, match=r"reconstruction.strength: 1e-30 leaves the "):
        solve(ne, grid, Reconstruction(prior="gaussian", strength=1e-30))


@pytest.mark.parametrize("budget", [4.0, 1e-9])  # the direct and the matrix-free path
def test_observations_that_see_no_pixel_are_a_value_error(budget):
    from moonshine.config import Reconstruction
    from moonshine.stages import _normal_equations, solve

    grid = LatLonGrid(12, 6)
    ne = _normal_equations(np.zeros((5, grid.n_pix)), np.ones((1, 5)), np.ones(1),
                           budget_gb=budget)
    for strength in ("auto", 0.01):
        with pytest.raises(ValueError, match="the observations see no pixel of the map"):
            solve(ne, grid, Reconstruction(strength=strength, memory_budget_gb=budget))


def test_fits_maps_place_each_pixel_at_its_longitude_and_latitude(tmp_path):
    """The FITS cubes' CAR WCS, read by astropy.wcs, puts every pixel centre at the
    grid's own longitude and latitude (a map that stores them as values), in Mars's
    body-fixed frame on its 3389.5 km sphere (IAU 2015 mean radius), not on the sky."""
    from astropy.io import fits
    from astropy.wcs import WCS
    from astropy.wcs.utils import wcs_to_celestial_frame

    grid = LatLonGrid(n_lon=12, n_lat=6)
    lon, lat = np.degrees(grid.lon_rad), np.degrees(grid.lat_rad)
    write_fits_maps(tmp_path, grid, np.stack([lon, lat]), np.ones((2, grid.n_pix)),
                    np.zeros((2, grid.n_pix)), ["lon", "lat"], "mars")
    for name, content, value in (("x_std", "posterior std", 1.0), ("x_true", "truth", 0.0)):
        with fits.open(tmp_path / f"{name}.fits") as f:
            assert f[0].header["CONTENT"] == content and np.all(f[0].data == value)
    with fits.open(tmp_path / "x_hat.fits") as f:
        cube, header = f[0].data, f[0].header
    assert header["BANDS"] == "lon,lat" and header["CONTENT"] == "reconstruction"
    frame = wcs_to_celestial_frame(WCS(header))
    assert frame.name == "Mars"
    assert frame.representation_type._equatorial_radius.to_value("km") == 3389.5
    assert frame.representation_type._flattening == 0
    rows, cols = np.mgrid[:grid.n_lat, :grid.n_lon]
    world_lon, world_lat = WCS(header).celestial.pixel_to_world_values(cols, rows)
    np.testing.assert_allclose((cube[0] - world_lon + 180) % 360 - 180, 0, atol=1e-9)
    np.testing.assert_allclose(cube[1], world_lat, atol=1e-9)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x_hat.fits", "x_std.fits",
                                                         "x_true.fits"]


def test_fits_of_an_exoplanet_twin_claim_no_solar_system_frame(tmp_path):
    """An Earth twin spins its own way: its map is a generic WCSLIB longitude-latitude pair
    that astropy maps to no body's frame, not the Earth's."""
    from astropy.io import fits
    from astropy.wcs import WCS
    from astropy.wcs.utils import wcs_to_celestial_frame

    grid = LatLonGrid(n_lon=12, n_lat=6)
    write_fits_maps(tmp_path, grid, *np.ones((3, 1, grid.n_pix)), ["gray"], "earth", twin=True)
    header = fits.getheader(tmp_path / "x_hat.fits")
    assert header["OBJECT"] == "exoplanet twin of Earth"
    w = WCS(header).celestial
    assert (w.wcs.lng, w.wcs.lat) == (0, 1)
    with pytest.raises(ValueError):
        wcs_to_celestial_frame(w)


def test_score_regions_by_hand():
    """On 30-deg columns (centres -165, -135, ..., 165 E) the Americas (-170..-30 E) are the
    five columns -165..-45 and Africa-Eurasia (-20..150 E) the six -15..135.  An error of
    0.1 on the Americas alone (peak 1) scores 20 dB there.  The column -105 E is unseen:
    left out of the seen scores (the west has 4 erring columns of 5 seen, all 11 seen
    columns 4) but not of ``all_pixels`` (5 of 12)."""
    from moonshine.stages import score

    grid = LatLonGrid(12, 6)
    lon = np.degrees(grid.lon_rad)
    truth = np.where(np.arange(grid.n_pix) % 2 == 0, 1.0, 0.0)  # peak 1, not constant
    err = (lon > -170) & (lon < -30)
    est = truth + 0.1 * err
    coverage = np.where(np.isclose(lon, -105), 0.0, 1.0)
    m, seen = score(est, truth, grid, coverage)
    assert seen.sum() == 66
    assert m["regions"]["americas"]["psnr_db"] == pytest.approx(20.0)
    assert m["regions"]["africa_eurasia"]["psnr_db"] == np.inf
    assert m["hemispheres"]["west"]["psnr_db"] == pytest.approx(20.0 + 10 * np.log10(5 / 4))
    assert m["hemispheres"]["east"]["psnr_db"] == np.inf
    assert m["psnr_db"] == pytest.approx(20.0 + 10 * np.log10(11 / 4))
    assert m["all_pixels"]["psnr_db"] == pytest.approx(20.0 + 10 * np.log10(12 / 5))


def test_publish_interrupted_between_its_renames_puts_the_old_result_back(tmp_path,
                                                                           monkeypatch):
    """The previous result is renamed aside before the new one takes its place: a stop
    between the two renames restores it rather than leave no result."""
    from pathlib import Path

    from moonshine.stages import publish

    folder = tmp_path / "results" / "t"
    publish(folder, lambda tmp: {"psnr_db": 1.0}, "t")
    real, calls = Path.rename, []

    def rename(self, target):
        calls.append(target)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, target)

    monkeypatch.setattr(Path, "rename", rename)
    with pytest.raises(KeyboardInterrupt):
        publish(folder, lambda tmp: {"psnr_db": 2.0}, "t")
    monkeypatch.undo()
    assert json.loads((folder / "metrics.json").read_text())["psnr_db"] == 1.0
    assert sorted(p.name for p in folder.parent.iterdir()) == ["t"]


def test_concurrent_publishes_to_one_folder_all_succeed(tmp_path):
    """Runs with different caches share no key lock: four publishers replacing one
    results folder 20 times each all succeed (unlocked, about a third of them failed on a
    folder renamed under them), and the folder holds one whole result."""
    import threading

    from moonshine.stages import publish

    folder, errors = tmp_path / "results" / "t", []

    def publisher(k):
        for _ in range(20):
            try:
                publish(folder, lambda tmp: {"psnr_db": float(k)}, "t")
            except Exception as e:  # any failure is what the test looks for
                errors.append(repr(e))

    threads = [threading.Thread(target=publisher, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert sorted(p.name for p in folder.parent.iterdir()) == ["t"]
    assert json.loads((folder / "metrics.json").read_text())["psnr_db"] in (0, 1, 2, 3)


def test_publish_onto_a_full_disk_is_one_line(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    from moonshine.stages import publish

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9, 10**6))
    with pytest.raises(ValueError, match=r"^output.dir: cannot write .*t: .*1.0 MB free, a "
                                         r"results folder needs about"):
        publish(tmp_path / "results" / "t", lambda tmp: {"psnr_db": 1.0}, "t")
    assert not (tmp_path / "results").exists() or not any((tmp_path / "results").iterdir())
