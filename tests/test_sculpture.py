"""Sculpture scenes (paper Sec. 2.1, Fig. 1) against closed-form light transport."""

import json

import h5py
import numpy as np
import pytest

from moonshine import sculpture_analysis as sa
from moonshine.grids import HealpixGrid, LatLonGrid
from moonshine.transport import SCULPTURE_SCENES
from moonshine.transport import sculpture as sc

ALBEDO = 0.5


@pytest.fixture(scope="module")
def fine_sphere():
    """Convex sphere on a fine sampling (768 camera normals x 768 lighting pixels), spectrum."""
    scene = sc.sphere_scene(HealpixGrid(8), camera_nside=8, albedo=ALBEDO, supersample=2)
    return scene, sa.singular_values(scene.A)


def test_sphere_energy_in_first_nine(fine_sphere):
    # Ramamoorthi & Hanrahan (2001): the first 9 spherical harmonics hold about 99% of the
    # clamped-cosine (irradiance) kernel; Basri & Jacobs (2003) "Lambertian reflectance and
    # linear subspaces".
    assert sa.energy_fraction(fine_sphere[1], 9) >= 0.99


def test_sphere_spectrum_follows_clamped_cosine_harmonics(fine_sphere):
    # Clamped-cosine coefficients A_l proportional to 1, 2/3, 1/4, 0, -1/24 for l = 0..4
    # (Ramamoorthi & Hanrahan 2001, Eq. 19), each band with multiplicity 2l + 1; the l = 3
    # band vanishes, so sorted singular values run l = 0, 1 (x3), 2 (x5), 4 (x9).
    scene, s = fine_sphere
    r = s / s[0]
    np.testing.assert_allclose(r[1:4], 2 / 3, rtol=0.02)
    np.testing.assert_allclose(r[4:9], 1 / 4, rtol=0.02)
    np.testing.assert_allclose(r[9:18], 1 / 24, rtol=0.02)
    # The eigenvalue itself: uniform lighting is the l = 0 mode, reflected radiance = albedo
    # (int max(cos, 0) dw / pi = 1): every row sums to the albedo.
    np.testing.assert_allclose(scene.A.sum(axis=1), ALBEDO, rtol=1e-3)


def test_pinhole_is_scaled_selection():
    grid = HealpixGrid(4)
    beta = 5.0
    scene = sc.pinhole_scene(grid, pinhole_radius_deg=beta, units_per_direction=2,
                             albedo=ALBEDO)
    A = scene.A
    assert A.shape == (2 * grid.n_pix, grid.n_pix)
    # One lighting pixel per row, each pixel seen by exactly two units.
    assert np.all((A > 0).sum(axis=1) == 1)
    assert np.all((A > 0).sum(axis=0) == 2)
    # Projected solid angle of a cone of half-angle beta is pi sin^2(beta): the light of a
    # pixel is albedo * sin^2(beta).
    np.testing.assert_allclose(A.max(axis=1), ALBEDO * np.sin(np.radians(beta)) ** 2,
                               rtol=1e-12)
    s = sa.singular_values(A)
    assert sa.effective_rank(s) == grid.n_pix
    assert sa.condition_number(s, grid.n_pix) == pytest.approx(1.0, abs=1e-9)


def test_pinhole_aims_at_its_pixel():
    grid = LatLonGrid(12, 6)
    scene = sc.pinhole_scene(grid, pinhole_radius_deg=3.0)
    np.testing.assert_array_equal(np.argmax(scene.A, axis=1), np.arange(grid.n_pix))


def test_coded_full_rank():
    grid = HealpixGrid(4)
    scene = sc.coded_scene(grid, receivers_per_side=12, mask_height=4.0, faces=6, seed=3)
    s = sa.singular_values(scene.A)
    assert np.sum(s > s[0] * max(scene.A.shape) * np.finfo(float).eps) == grid.n_pix
    assert sa.effective_rank(s) == grid.n_pix


def _corner_view_factor(x, y):
    """View factor from a point to a parallel rectangle with one corner above it.

    ``x, y`` are the sides over the height (Howell, "A Catalog of Radiation Heat Transfer
    Configuration Factors", B-3): F = 1/(2 pi) [X/sqrt(1+X^2) atan(Y/sqrt(1+X^2))
    + Y/sqrt(1+Y^2) atan(X/sqrt(1+Y^2))].
    """
    a, b = np.sqrt(1 + x * x), np.sqrt(1 + y * y)
    return (x / a * np.arctan(y / a) + y / b * np.arctan(x / b)) / (2 * np.pi)


def test_coded_open_mask_matches_view_factor():
    # With every cell open, the centre receiver sees the whole square window: its light is
    # albedo * (view factor of the window), a closed form independent of the ray casting.
    h = 4.0
    scene = sc.coded_scene(HealpixGrid(2), receivers_per_side=1, mask_height=h,
                           max_zenith_deg=50.0, open_fraction=1.0, faces=1, albedo=ALBEDO,
                           supersample=64)
    half = scene.info["n_cells"] / 2
    expected = ALBEDO * 4 * _corner_view_factor(half / h, half / h)
    assert scene.A.sum() == pytest.approx(expected, rel=3e-3)


def test_coded_gathers_open_cells_times_pinhole():
    # Narrow field (cells within ~6 degrees of the normal, cos^4 falloff < 3%): the coded
    # receiver gathers the light of open_fraction x n_cells pinholes, each the size of a
    # cell seen from below (projected solid angle (1/h)^2 = pi sin^2 beta).
    h, f = 40.0, 0.5
    grid = HealpixGrid(2)
    coded = sc.coded_scene(grid, receivers_per_side=2, mask_height=h, max_zenith_deg=5.0,
                           open_fraction=f, faces=1, albedo=ALBEDO, supersample=128, seed=1)
    n_cells = coded.info["n_cells"] ** 2
    beta = np.degrees(np.arcsin(1 / (h * np.sqrt(np.pi))))
    pinhole = sc.pinhole_scene(grid, pinhole_radius_deg=beta, albedo=ALBEDO)
    ratio = sa.light_per_pixel(coded.A) / sa.light_per_pixel(pinhole.A)
    assert ratio == pytest.approx(f * n_cells, rel=0.10)


def test_ball_shadow_is_a_cone():
    # A ball of radius r at distance d straight above a point hides a cone of half-angle
    # asin(r/d), projected solid angle pi (r/d)^2: the light left is albedo (1 - (r/d)^2).
    r, d = 0.5, 1.5
    fine = HealpixGrid(64)
    up = np.array([[0.0, 0.0, 1.0]])
    blocked = sc.balls_block(np.zeros((1, 3)), fine.normals, [[0.0, 0.0, d]], [r])
    cos = np.maximum(fine.normals @ up[0], 0)
    light = ALBEDO / np.pi * np.sum(~blocked[0] * cos * fine.solid_angle)
    assert light == pytest.approx(ALBEDO * (1 - (r / d) ** 2), rel=1e-3)
    # Rays going away from the ball are never blocked.
    assert not sc.balls_block(np.zeros((1, 3)), -up, [[0.0, 0.0, d]], [r]).any()


def test_complex_scene_is_shadowed_and_richer_than_sphere():
    grid = HealpixGrid(2)
    convex = sc.complex_scene(grid, n_balls=0, n_camera=200, albedo=ALBEDO, supersample=8)
    # No fused balls: a convex sphere, every point sees its whole hemisphere.
    np.testing.assert_allclose(convex.A.sum(axis=1), ALBEDO, rtol=5e-3)
    bumpy = sc.complex_scene(grid, n_balls=12, n_camera=200, albedo=ALBEDO, supersample=8)
    assert bumpy.A.shape == (200, grid.n_pix)
    light = bumpy.A.sum(axis=1)
    assert np.all(light <= ALBEDO * (1 + 5e-3)) and light.min() < 0.5 * ALBEDO
    assert (sa.effective_rank(sa.singular_values(bumpy.A))
            > sa.effective_rank(sa.singular_values(convex.A)))


def test_pixel_of_round_trip():
    for grid in (HealpixGrid(4), LatLonGrid(10, 5)):
        np.testing.assert_array_equal(sc.pixel_of(grid, grid.normals), np.arange(grid.n_pix))


def test_spectral_metrics_exact_case():
    s = np.array([10.0, 3.0, 1.0, 0.001, 0.0])
    assert sa.energy_fraction(s, 1) == pytest.approx(100 / 110.000001)
    assert sa.effective_rank(s) == 3  # 0.001 is not above 1e-3 * 10
    assert sa.condition_number(s[:3]) == pytest.approx(10.0)
    assert sa.condition_number(s[:3], n_light=4) == pytest.approx(1 / np.finfo(float).eps)


SMALL = {
    "grid": {"kind": "healpix", "nside": 2},
    "sphere": {"camera_nside": 4, "supersample": 4},
    "pinhole": {"radius_deg": 8.0, "units_per_direction": 4},
    "coded": {"receivers_per_side": 8, "mask_height": 2.0, "supersample": 8},
    "complex": {"n_balls": 12, "n_camera": 192, "supersample": 4},
}


def test_run_small(tmp_path):
    levels = [30.0, 70.0]
    # The pinhole's dim 30 dB image makes the evidence want the smoothest map: the
    # warning says which run.
    with pytest.warns(UserWarning, match=r"^sculpture pinhole at 30 dB: evidence maximum"):
        m = sa.run(SMALL, levels, seed=2, figures_dir=tmp_path, results_dir=tmp_path)
    json.dumps(m)  # JSON-ready
    spec = [r for r in m["runs"] if "energy_first9" in r]
    rec = [r for r in m["runs"] if "noise_psnr_db" in r]
    assert [r["scene"] for r in spec] == list(SCULPTURE_SCENES)
    assert len(rec) == 4 * len(levels) * 2
    for r in spec:
        assert {"energy_first9", "effective_rank", "condition_number", "light_per_pixel"} <= set(r)
    # The top-level scores (`moonshine table`) say which of the runs they are.
    for key in ("psnr_db", "pearson_r", "ssim", "n_pixels_seen", "n_pixels_scored"):
        assert m[key] == rec[0][key]
    assert all(0 < r["n_pixels_seen"] <= m["n_pixels"] for r in rec)
    # reconstruction.h5 holds the maps scored: PSNR by hand, 20 log10(peak / rms error).
    with h5py.File(tmp_path / "reconstruction.h5") as f:
        x_hat, x_std, x_true = f["x_hat"][:], f["x_std"][:], f["x_true"][:]
        names = json.loads(f.attrs["runs"])
    assert [(n["scene"], n["noise_psnr_db"], n["prior"]) for n in names] == [
        (r["scene"], r["noise_psnr_db"], r["prior"]) for r in rec]
    rms = np.sqrt(np.mean((x_hat - x_true) ** 2, axis=1))
    np.testing.assert_allclose(20 * np.log10(x_true.max() / rms), [r["psnr_db"] for r in rec],
                               rtol=1e-10)
    # Less noise, less posterior std; the convex sphere's rank-9 blur keeps its std at
    # 70 dB ten times the occluding scenes'.
    std = {(r["scene"], r["noise_psnr_db"]): np.median(x_std[i]) for i, r in enumerate(rec)}
    for name in SCULPTURE_SCENES:
        assert std[name, 70.0] < std[name, 30.0]
    assert std["sphere", 70.0] > 10 * max(std["pinhole", 70.0], std["coded", 70.0])
    # SSIM ranks by structure: every 70 dB map above the flat map at the truth's mean.
    from moonshine.metrics import ssim

    flat = ssim(np.full_like(x_true, x_true.mean()), x_true, HealpixGrid(SMALL["grid"]["nside"]),
                data_range=x_true.max())
    assert all(r["ssim"] > flat + 0.3 for r in rec if r["noise_psnr_db"] == 70.0)
    assert m["headline_run"].startswith(f"sphere, 30 dB, gaussian prior: the first of {len(rec)}")
    # Same absolute sigma for every scene at a noise level (referenced to the sphere).
    for lv in levels:
        assert len({r["sigma"] for r in rec if r["noise_psnr_db"] == lv}) == 1
    for name in ("sculpture.png", "sculpture_maps.png", "sculpture_table.md"):
        assert (tmp_path / name).stat().st_size > 0
    # At high SNR the occluding scenes beat the convex sphere's rank-9 blur.
    best = {r["scene"]: r["psnr_db"] for r in rec if r["noise_psnr_db"] == 70.0
            and r["prior"] == "gaussian"}
    assert best["pinhole"] > best["sphere"] + 5 and best["coded"] > best["sphere"] + 5


@pytest.mark.slow
def test_acceptance_defaults():
    """Defaults, the mean of 8 noise draws (one draw of the 20 dB pinhole scatters by
    2 dB: the single draw of seed 1 had put coded 8 dB above it, 11 of 20 seeds under
    5): occluders beat the sphere at equal noise; coded beats pinholes at low SNR
    (measured +5.3 +- 0.8 dB at 20 dB, +7.9 at 40 dB)."""
    m = sa.run({}, [20.0, 40.0, 60.0, 80.0], seed=1, realizations=8)
    psnr = {(r["scene"], r["noise_psnr_db"], r["prior"]): r["psnr_db"]
            for r in m["runs"] if "noise_psnr_db" in r}
    assert all(r["realizations"] == 8 for r in m["runs"] if "noise_psnr_db" in r)
    best = {k[:2]: max(psnr[k[:2] + (p,)] for p in ("gaussian", "sparse")) for k in psnr}
    for lv in (40.0, 60.0, 80.0):
        assert best["coded", lv] > best["sphere", lv] + 5
    for lv in (60.0, 80.0):
        assert best["pinhole", lv] > best["sphere", lv] + 10
    for lv in (20.0, 40.0):
        assert best["coded", lv] > best["pinhole", lv] + 3


def test_leaving_a_scene_out_keeps_the_others_noise():
    """The noise of a scene is drawn from its place among all scenes, not in the config's
    list: the pinhole scores the same alone and after the sphere (one noise reference,
    the sphere's image, in both)."""
    def pinhole(scenes):
        m = sa.run({**SMALL, "scenes": scenes, "priors": ["gaussian"]}, [60.0], seed=3)
        return [r["psnr_db"] for r in m["runs"] if r.get("scene") == "pinhole"
                and "noise_psnr_db" in r]

    assert pinhole(["sphere", "pinhole"]) == pinhole(["pinhole"])
