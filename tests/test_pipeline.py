"""End to end: configs/ci-small.yaml through the CLI, against the recorded baseline.

``data_small/baseline-metrics.json`` holds the metrics of a reviewed run; a physics or
solver change that moves them fails here with the old and the new number.  Refresh it
deliberately with ``python -m tests.test_pipeline --update``.
"""

import json
import shutil
import sys

import h5py
import numpy as np
import pytest

from .conftest import ROOT, counting_bars, run_cli

BASELINE = ROOT / "data_small" / "baseline-metrics.json"
CONFIG = ROOT / "configs" / "ci-small.yaml"
#: Exact counts, and tolerances on the scores (the solver's stopping rule moves them a little).
EXACT = ("n_observations", "n_pixels", "n_pixels_seen", "n_nights")
TOLERANCE = {"psnr_db": 0.3, "pearson_r": 0.01, "ssim": 0.01}


@pytest.fixture(scope="module")
def ci_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("ci")
    first = run_cli("run", CONFIG, "--cache-dir", work / "cache", cwd=work)
    second = run_cli("run", CONFIG, "--cache-dir", work / "cache", cwd=work)
    return work, first, second


def test_run_succeeds_and_writes_results(ci_run):
    work, first, _ = ci_run
    assert first.returncode == 0, first.stderr
    out = work / "results" / "ci-small"
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("psnr_db", "pearson_r", "ssim", "n_observations", "n_pixels", "n_pixels_seen",
                "seconds"):
        assert key in metrics
    assert metrics["experiment"] == "ci-small"
    assert set(metrics["seconds"]) >= {"ephemeris", "transfer", "reconstruct", "report"}
    with h5py.File(out / "reconstruction.h5", "r") as f:
        assert {"x_hat", "x_std", "x_true", "coverage"} <= set(f)
        assert f["x_hat"].shape == f["x_true"].shape == (1, metrics["n_pixels"])
        z = np.abs(f["x_hat"][0] - f["x_true"][0]) / f["x_std"][0]
        z = z[f["coverage"][:] > 1e-3 * f["coverage"][:].max()]
        assert json.loads(f.attrs["config"])["name"] == "ci-small"
    cal = metrics["std_calibration"]  # the stated std against the actual error
    assert cal["n"] == metrics["n_pixels_scored"] == z.size
    assert cal["within_1_std"] == pytest.approx(np.mean(z <= 1))
    assert cal["rms_z"] == pytest.approx(np.sqrt(np.mean(z**2)))
    for fig in ("maps", "truth", "reconstruction", "error", "posterior_std", "coverage",
                "light_curve", "visible_regions"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 10_000


def test_resolution_is_that_of_the_transfer_matrix(ci_run):
    """The reconstruct stage keeps the resolution of the normal equations it solved; the
    same R from the transfer file's rows (an independent accumulation) at the strength
    metrics.json reports, and the report's summary of it."""
    from moonshine.config import load
    from moonshine.identifiability import resolution_from_transfer

    work, first, _ = ci_run
    assert first.returncode == 0, first.stderr
    m = json.loads((work / "results" / "ci-small" / "metrics.json").read_text())
    (rec,), (tr,) = ((work / "cache" / s).glob("*.h5") for s in ("reconstruct", "transfer"))
    with h5py.File(rec, "r") as f, h5py.File(tr, "r") as t:
        stored = {k: f[f"resolution_{k}"][:] for k in ("diag", "psf", "pixels")}
        strength = json.loads(f.attrs["resolution"])["strength"]
        solved = json.loads(f.attrs["diagnostics"])[0]["gaussian_strength"]
        ref = resolution_from_transfer(t["A"][:], load(CONFIG).grid.build(), strength,
                                       pixels=stored["pixels"])
    assert np.allclose(stored["diag"], ref["diag"], atol=1e-9)
    assert np.allclose(stored["psf"], ref["psf"], atol=1e-9)
    assert m["identifiability"]["dof"] == pytest.approx(ref["dof"], rel=1e-9)
    assert strength == pytest.approx(float(np.ravel(solved)[0]), rel=1e-12)


def test_posterior_std_is_that_of_the_dense_posterior(ci_run):
    """The published ``x_std`` against ``sigma sqrt(diag((A^T A + alpha Q')^-1))`` inverted
    densely by numpy from the transfer file's rows, at the Gaussian strength metrics.json
    reports (``alpha = strength tr(A^T A) / tr(Q)``, ``Q' = Q + 1e-6 mean(diag Q) I``, the
    module docstring of :mod:`moonshine.inference.gaussian`)."""
    from moonshine.config import load

    work, first, _ = ci_run
    assert first.returncode == 0, first.stderr
    (rec,), (tr,), (ob,) = ((work / "cache" / s).glob("*.h5")
                            for s in ("reconstruct", "transfer", "observe"))
    out = work / "results" / "ci-small" / "reconstruction.h5"
    with h5py.File(rec, "r") as f, h5py.File(tr, "r") as t, h5py.File(ob, "r") as o, \
            h5py.File(out, "r") as r:
        strength = float(np.ravel(json.loads(f.attrs["diagnostics"])[0]["gaussian_strength"])[0])
        A, sigma, x_std = t["A"][:], float(o["sigma_levels"][0, 0]), r["x_std"][0]
    D, w = load(CONFIG).grid.build().differences()
    Q = (D.T @ (w[:, None] * D.toarray()))
    H = A.T @ A
    alpha = strength * np.trace(H) / np.trace(Q)
    Qp = Q + 1e-6 * np.mean(np.diag(Q)) * np.eye(len(Q))
    ref = sigma * np.sqrt(np.diag(np.linalg.inv(H + alpha * Qp)))
    assert np.allclose(x_std, ref, rtol=1e-7, atol=0)


def test_observations_are_the_transfer_of_the_truth_plus_the_stated_noise(ci_run):
    """``y_clean = A x_true`` (the transfer file's rows, the scene's map); the noise level is
    the peak signal over 10^(PSNR/20) (DESIGN.md), and the drawn noise has that std."""
    work, first, _ = ci_run
    assert first.returncode == 0, first.stderr
    (tr,), (ob,), (sc,) = ((work / "cache" / s).glob("*.h5")
                           for s in ("transfer", "observe", "scene"))
    with h5py.File(tr, "r") as t, h5py.File(ob, "r") as o, h5py.File(sc, "r") as c:
        A, x_true = t["A"][:], c["x_true"][0]
        y_clean, y, sigma = o["y_clean"][0], o["y_levels"][0, 0], float(o["sigma_levels"][0, 0])
    assert np.allclose(y_clean, A @ x_true, rtol=1e-12, atol=0)
    assert sigma == pytest.approx(np.max(np.abs(A @ x_true)) / 1000.0, rel=1e-12)  # 60 dB
    e = (y - y_clean) / sigma
    n = len(e)  # the sample std of n standard normals: 1 +- 1/sqrt(2n); 5 of those allowed
    assert abs(np.std(e) - 1.0) < 5 / np.sqrt(2 * n) and abs(np.mean(e)) < 5 / np.sqrt(n)


def test_uniform_fit_is_the_least_squares_level_of_the_observations(ci_run):
    """metrics.json ``uniform_fit`` (from the normal equations) against ``s.y / s.s`` with
    ``s = A 1`` from the transfer file and ``y`` from the observe file."""

    work, first, _ = ci_run
    assert first.returncode == 0, first.stderr
    m = json.loads((work / "results" / "ci-small" / "metrics.json").read_text())
    (tr,), (ob,) = ((work / "cache" / s).glob("*.h5") for s in ("transfer", "observe"))
    with h5py.File(tr, "r") as t, h5py.File(ob, "r") as o:
        s, y = t["A"][:].sum(axis=1), o["y_levels"][0]
    assert m["uniform_fit"]["albedo"] == pytest.approx((y @ s / (s @ s)).tolist(), rel=1e-9)
    assert m["uniform_fit"]["psnr_db"] < m["psnr_db"]  # a week of data finds structure


def test_results_and_cache_files_follow_the_umask(ci_run):
    """Published results and cache files get the modes ``mkdir`` and ``open`` would give
    (temporary folders and files are private until renamed into place)."""
    import os

    work, first, _ = ci_run
    assert first.returncode == 0, first.stderr
    mask = os.umask(0o022)  # the subprocess's, inherited from this one
    os.umask(mask)
    assert (work / "results" / "ci-small").stat().st_mode & 0o777 == 0o777 & ~mask
    for path in (work / "cache").glob("*/*.h5"):
        assert path.stat().st_mode & 0o777 == 0o666 & ~mask, path


def test_an_output_dir_holding_other_files_is_refused_before_any_work(tmp_path):
    """Publishing swaps the whole results folder: a folder of the user's own files is
    refused (one line, exit 2) before any stage runs, and left as it was."""
    import yaml

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.txt").write_text("years of work")
    exp = yaml.safe_load(CONFIG.read_text())
    exp["output"] = {"dir": str(mine)}
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(exp))
    r = run_cli("run", cfg, "--cache-dir", tmp_path / "cache", cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "output.dir" in r.stderr and "Traceback" not in r.stderr
    assert [p.name for p in mine.iterdir()] == ["thesis.txt"]
    assert not list((tmp_path / "cache").glob("*/*.h5"))


@pytest.mark.parametrize("sparse_auto", ["matched", "discrepancy"])
def test_every_progress_bar_ends_at_its_total(tmp_path, monkeypatch, sparse_auto):
    """Each stage's bar counts to exactly its total (the reconstruction's in Gaussian and
    IRLS steps, converged bands counting the iterations they did not need, and the
    discrepancy rule's strength search counting the trials it did not need)."""
    import yaml

    from moonshine import config, pipeline
    from moonshine.inference.sparse import search_steps

    Bar, bars = counting_bars()
    exp = yaml.safe_load(CONFIG.read_text())
    exp["reconstruction"]["sparse_auto"] = sparse_auto
    cfg = tmp_path / "ci-small.yaml"
    cfg.write_text(yaml.safe_dump(exp))
    monkeypatch.chdir(tmp_path)  # the report publishes to ./results
    pipeline.run(config.load(cfg), tmp_path / "cache", progress=Bar)
    assert {b.desc for b in bars} >= {"ephemeris", "transfer", "reconstruct", "report"}
    assert [(b.desc, b.n) for b in bars] == [(b.desc, b.total) for b in bars]
    (rec,) = [b for b in bars if b.desc == "reconstruct"]
    # One band: the Gaussian step, the search if any, then max_iter IRLS steps.
    assert rec.total == 1 + (search_steps() if sparse_auto == "discrepancy" else 0) + 30


def test_second_run_is_all_cache_hits(ci_run):
    _, _, second = ci_run
    assert second.returncode == 0, second.stderr
    *stages, summary = second.stdout.splitlines()
    assert len(stages) == 7 and all(line.split()[1] == "cached" for line in stages)
    assert summary.startswith("results/ci-small: PSNR") and "figures in" in summary


def test_metrics_match_baseline(ci_run):
    """A regression tripwire, not a correctness check: the baseline numbers were written
    by moonshine itself (``--update``), so this catches change, not error.  The count of
    observations is checked independently in test_observation_count_matches_astropy."""
    work, first, _ = ci_run
    assert first.returncode == 0, first.stderr
    new = json.loads((work / "results" / "ci-small" / "metrics.json").read_text())
    old = json.loads(BASELINE.read_text())
    for key in EXACT:
        assert new[key] == old[key], f"{key}: baseline {old[key]}, now {new[key]}"
    for key, tol in TOLERANCE.items():
        assert abs(new[key] - old[key]) <= tol, f"{key}: baseline {old[key]:.4f}, " \
                                               f"now {new[key]:.4f} (tolerance {tol})"


def test_observation_count_matches_astropy(ci_run, astropy_de421):
    """ci-small's n_observations against astropy: instants of its grid (2010-02-20 to
    02-27, every 20 min) with the Moon at or above 2 deg and the Sun at or below -8 deg at
    Boston (astropy's AltAz) and the illuminated fraction at most 0.85 (astropy's DE421
    vectors, ``test_ephemeris.astropy_illumination``).  Every such instant has a usable
    lunar point, so all become rows.  The nearest instant to a limit is 0.07 deg (Moon
    altitude) or 2.6e-4 (fraction) away; the two paths agree to 1e-3 deg and 1e-9."""
    import astropy.units as u
    import yaml
    from astropy.coordinates import AltAz, EarthLocation, get_body
    from astropy.time import Time

    from moonshine.ephemeris import SITES

    from .test_ephemeris import astropy_illumination

    work, first, _ = ci_run
    assert first.returncode == 0, first.stderr
    exp = yaml.safe_load(CONFIG.read_text())
    assert (exp["observer"], exp["time"]["step"], exp["observability"]) == (
        {"site": "boston"}, "20min", {"min_target_altitude_deg": 2,
                                      "max_sun_altitude_deg": -8,
                                      "max_illuminated_fraction": 0.85})
    start, stop = exp["time"]["start"], exp["time"]["stop"]  # datetimes (YAML timestamps)
    n = int((stop - start).total_seconds() // 1200)  # stop excluded: 504 instants
    t = Time(start.replace(tzinfo=None), scale="utc") + np.arange(n) * 20 * u.min
    lat, lon, h = SITES["boston"]
    loc = EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, h * u.m)
    frame = AltAz(obstime=t, location=loc)
    moon_alt, sun_alt = (get_body(b, t, loc).transform_to(frame).alt.deg for b in ("moon", "sun"))
    _, frac = astropy_illumination(t, "moon")
    expected = int(np.sum((moon_alt >= 2) & (sun_alt <= -8) & (frac <= 0.85)))
    m = json.loads((work / "results" / "ci-small" / "metrics.json").read_text())
    assert m["n_observations"] == expected


def test_dask_executor_gives_the_same_results(ci_run, tmp_path):
    """Row chunks on a 2-worker LocalCluster (127.0.0.1) reproduce the local run."""
    work, first, _ = ci_run
    assert first.returncode == 0, first.stderr
    r = run_cli("run", CONFIG, "--cache-dir", tmp_path / "cache", "--scheduler", "dask:local",
                "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    with h5py.File(work / "results" / "ci-small" / "reconstruction.h5", "r") as a, \
            h5py.File(tmp_path / "results" / "ci-small" / "reconstruction.h5", "r") as b:
        for key in ("x_hat", "x_std", "coverage"):
            ref = a[key][:]
            assert abs(b[key][:] - ref).max() <= 1e-10 * abs(ref).max(), key


@pytest.mark.parametrize("sparse_auto", ["matched", "variance"])
def test_matrix_free_path_reproduces_the_normal_equations(ci_run, tmp_path, sparse_auto):
    """A memory budget below ci-small's normal matrix sends the reconstruction down the
    matrix-free path (CG, evidence fixed point); it follows ``sparse_auto`` and scores
    as the explicit normal equations do (the ``variance`` run against a dense run of
    its own)."""
    import yaml

    work, first, _ = ci_run
    assert first.returncode == 0, first.stderr
    exp = yaml.safe_load(CONFIG.read_text())
    exp["reconstruction"]["sparse_auto"] = sparse_auto
    scores = {}
    for path, budget in (("normal", 4.0), ("matrix-free", 1e-4)):
        if path == "normal" and sparse_auto == "matched":
            scores[path] = json.loads((work / "results" / "ci-small" / "metrics.json")
                                      .read_text())
            continue
        exp["reconstruction"]["memory_budget_gb"] = budget
        cfg = tmp_path / f"{path}.yaml"
        cfg.write_text(yaml.safe_dump(exp))
        r = run_cli("run", cfg, "--cache-dir", work / "cache", "--quiet", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        scores[path] = json.loads((tmp_path / "results" / "ci-small" / "metrics.json")
                                  .read_text())
    assert scores["matrix-free"]["strength_method"] == scores["normal"]["strength_method"]
    assert sparse_auto in scores["matrix-free"]["strength_method"]
    for key, tol in TOLERANCE.items():
        assert abs(scores["matrix-free"][key] - scores["normal"][key]) <= tol, key


if __name__ == "__main__" and "--update" in sys.argv:
    import subprocess
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        subprocess.run([sys.executable, "-m", "moonshine.cli", "run", str(CONFIG), "--quiet",
                        "--cache-dir", f"{d}/cache"], cwd=d, check=True)
        m = json.loads((Path(d) / "results" / "ci-small" / "metrics.json").read_text())
    BASELINE.write_text(json.dumps({k: m[k] for k in EXACT + tuple(TOLERANCE)}, indent=2) + "\n")
    print(f"wrote {BASELINE}")


def test_a_damaged_results_folder_is_rebuilt_not_reported_finished(ci_run, tmp_path):
    """metrics.json names the report's key, but a truncated reconstruction.h5, one figure
    removed, or the figures folder removed make the folder 'corrupt' (by its
    outputs_sha256): the next run rebuilds it, saying so."""
    work, first, _ = ci_run
    assert first.returncode == 0, first.stderr
    run = lambda *a: run_cli(*a, CONFIG, "--cache-dir", work / "cache", cwd=tmp_path)  # noqa: E731
    assert run("run", "--quiet").returncode == 0  # the cached stages, a report of its own
    h5 = tmp_path / "results" / "ci-small" / "reconstruction.h5"
    expected = json.loads(h5.with_name("metrics.json").read_text())
    h5.write_bytes(h5.read_bytes()[: h5.stat().st_size // 2])
    report_line = next(x for x in run("stages").stdout.splitlines() if x.startswith("report"))
    assert report_line.split()[1] == "corrupt", report_line
    r = run("run")
    assert r.returncode == 0 and "is damaged (reconstruction.h5 changed since" in r.stderr
    h5py.File(h5, "r").close()
    again = json.loads(h5.with_name("metrics.json").read_text())
    assert again["psnr_db"] == expected["psnr_db"]
    assert "figures/maps.png" in again["outputs_sha256"]
    (h5.parent / "figures" / "maps.png").unlink()
    assert "is damaged (figures/maps.png is missing)" in run("run").stderr
    assert (h5.parent / "figures" / "maps.png").stat().st_size > 0
    shutil.rmtree(h5.with_name("figures"))
    assert "is damaged" in run("run").stderr and h5.with_name("figures").is_dir()


def test_stage_keys_follow_the_contents_of_the_files_a_config_names(tmp_path):
    """Editing a times file or a truth image under the same name is a new experiment:
    the stages that read it (ephemeris, scene) and those downstream get new keys, the
    others keep theirs."""
    import yaml
    from PIL import Image

    from moonshine.cache import Cache
    from moonshine.config import load
    from moonshine.pipeline import plan

    (tmp_path / "times.txt").write_text("2010-02-20T01:00:00Z\n2010-02-20T02:00:00Z\n")
    Image.new("L", (24, 12), 80).save(tmp_path / "truth.png")
    (tmp_path / "exp.yaml").write_text(yaml.safe_dump({
        "name": "t", "kind": "earthshine", "observer": {"site": "boston"},
        "time": {"times_file": "times.txt"}, "grid": {"kind": "latlon", "n_lon": 12, "n_lat": 6},
        "scene": {"truth": {"file": "truth.png"}}}))

    def keys():
        return {r["name"]: r["key"] for r in plan(load(tmp_path / "exp.yaml"), Cache(tmp_path))}

    first = keys()
    assert keys() == first
    Image.new("L", (24, 12), 200).save(tmp_path / "truth.png")
    second = keys()
    assert [s for s in first if first[s] != second[s]] == ["scene", "observe", "reconstruct",
                                                          "report"]
    (tmp_path / "times.txt").write_text("2010-02-20T01:00:00Z\n")
    third = keys()
    assert all(third[s] != second[s] for s in first)


def test_one_duration_written_three_ways_is_one_experiment(tmp_path):
    """``time.step`` 20min, ``20 min`` and 1200s are the same step: the same keys, so a
    respelt step reuses the cache; 21min is another experiment."""
    import yaml

    from moonshine.cache import Cache
    from moonshine.config import load
    from moonshine.pipeline import plan

    def keys(step):
        cfg = yaml.safe_load(open(ROOT / "configs" / "ci-small.yaml"))
        cfg["time"]["step"] = step
        (tmp_path / "exp.yaml").write_text(yaml.safe_dump(cfg))
        return [r["key"] for r in plan(load(tmp_path / "exp.yaml"), Cache(tmp_path))]

    assert keys("20min") == keys("20 min") == keys("1200s") == keys("1200 sec")
    assert keys("21min")[0] != keys("20min")[0]
