"""The paper's findings on the single-pixel Earth (Sec. 4.1, Fig. 5), as numbers.

Fast: the shipped night/week/month/year configs on a coarse 24 x 12 grid at 15-minute
steps keep the paper's ordering.  Slow: the configs as shipped (75 x 30, 3 minutes).
"""

import json

import pytest
import yaml

from moonshine import config, pipeline
from moonshine.metrics import longitude_mask

from .conftest import ROOT

PERIODS = ("night", "week", "month", "year")


def _run(name, tmp_path, coarse, grid=(24, 12)):
    data = yaml.safe_load((ROOT / "configs" / f"earth-{name}.yaml").read_text())
    if coarse:
        data["grid"] = {"kind": "latlon", "n_lon": grid[0], "n_lat": grid[1]}
        data["time"]["step"] = "15min"
    data["output"] = {"figures": False, "dir": str(tmp_path / "results" / name)}
    exp = config.Experiment.model_validate(data)
    pipeline.run(exp, tmp_path / "cache")
    return json.loads((tmp_path / "results" / name / "metrics.json").read_text())


def _check_ordering(results):
    """Scores over the whole map: each period's own seen pixels would differ in kind."""
    psnr = [results[p]["all_pixels"]["psnr_db"] for p in PERIODS]
    r = [results[p]["all_pixels"]["pearson_r"] for p in PERIODS]
    assert psnr == sorted(psnr), dict(zip(PERIODS, psnr, strict=True))
    assert r == sorted(r), dict(zip(PERIODS, r, strict=True))


def test_longer_records_reconstruct_better_coarse(tmp_path):
    _check_ordering({p: _run(p, tmp_path, coarse=True) for p in PERIODS})


@pytest.mark.slow
def test_fig5_findings_full_resolution(tmp_path):
    res = {p: _run(p, tmp_path, coarse=False) for p in PERIODS}
    _check_ordering(res)
    year = res["year"]
    assert year["pearson_r"] >= 0.85
    am, af = year["regions"]["americas"], year["regions"]["africa_eurasia"]
    assert am["pearson_r"] < af["pearson_r"] and am["psnr_db"] < af["psnr_db"]


def test_never_seen_pixels_are_boston_and_its_antipode(tmp_path):
    """The observer never sees earthshine from itself or its antipode (paper, Sec. 4.1)."""
    import h5py
    import numpy as np

    _run("year", tmp_path, coarse=True, grid=(75, 30))
    with h5py.File(tmp_path / "results" / "year" / "reconstruction.h5") as f:
        coverage = f["coverage"][:]
    grid = config.Grid(kind="latlon", n_lon=75, n_lat=30).build()
    lat = np.degrees(grid.lat_rad)
    unseen = coverage == 0
    assert unseen.any()
    near_boston = (np.abs(lat - 42.4) < 20) & longitude_mask(grid, -71 - 25, -71 + 25)
    near_antipode = (np.abs(lat + 42.4) < 20) & longitude_mask(grid, 109 - 25, 109 + 25)
    assert np.all(near_boston[unseen] | near_antipode[unseen])
    assert unseen[near_boston].any() and unseen[near_antipode].any()
