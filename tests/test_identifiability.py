"""Resolution matrix: against an explicit inverse, the identity R = I - alpha M^-1 Q',
closed-form limits, exact symmetry, and a marked pixel the data never see."""

import json

import numpy as np
import pytest

from moonshine.grids import LatLonGrid
from moonshine.identifiability import (
    nearest_pixels,
    resolution,
    resolution_figure,
    resolution_from_transfer,
    summary,
)
from moonshine.inference import accumulate, gaussian_precision
from moonshine.inference.gaussian import prior_precision, strength_scale

GRID = LatLonGrid(12, 6)


def _ne(A, y=None):
    y = np.zeros(A.shape[0]) if y is None else y
    return accumulate([(slice(None), A)], y)


def _Q(grid=GRID):
    D, w = grid.differences()
    return gaussian_precision(D, w)


def test_resolution_equals_explicit_inverse_and_identity():
    """R = (AtA + alpha Q')^-1 AtA by numpy.linalg.inv; also R = I - alpha M^-1 Q'."""
    rng = np.random.default_rng(0)
    A = rng.uniform(0, 1, (30, GRID.n_pix)) * (rng.uniform(size=GRID.n_pix) > 0.3)
    Q = _Q()
    ne = _ne(A)
    res = resolution(ne, Q, 0.01, grid=GRID, pixels=[3, 40])
    Qp, _ = prior_precision(Q)
    alpha = 0.01 * strength_scale(ne, Q)
    Minv = np.linalg.inv(A.T @ A + alpha * Qp)
    R = Minv @ (A.T @ A)
    assert res["diag"] == pytest.approx(np.diag(R), abs=1e-9)
    assert res["diag"] == pytest.approx(1.0 - alpha * np.diag(Minv @ Qp), abs=1e-9)
    assert res["psf"] == pytest.approx(R[:, [3, 40]].T, abs=1e-9)
    assert res["dof"] == pytest.approx(np.trace(R), rel=1e-9)
    assert res["dof"] <= np.linalg.matrix_rank(A) + 1e-9  # at most the rank of A


def test_limits_full_data_and_no_data():
    """A = I with a weak prior: every pixel resolved (R -> I); a pixel no row sees has a
    zero column in AtA, so its point-spread is zero and its diagonal 0."""
    A = np.eye(GRID.n_pix)
    res = resolution(_ne(A), _Q(), 1e-9, grid=GRID, pixels=[0, 17])
    assert res["diag"] == pytest.approx(1.0, abs=1e-6)
    assert res["spread_deg"] == pytest.approx(0.0, abs=1e-2)
    A[:, 17] = 0.0
    res = resolution(_ne(A), _Q(), 1e-2, grid=GRID, pixels=[17])
    assert res["diag"][17] == pytest.approx(0.0, abs=1e-12)
    assert np.abs(res["psf"][0]).max() < 1e-12


def test_symmetric_data_give_mirror_point_spreads():
    """Rows symmetric under a north-south flip: the columns of R of a pixel and of its
    mirror are identical, and at most half the modes are resolved."""
    r, c = np.divmod(np.arange(GRID.n_pix), GRID.n_lon)
    m = (GRID.n_lat - 1 - r) * GRID.n_lon + c
    rng = np.random.default_rng(1)
    A = rng.uniform(size=(50, GRID.n_pix))
    A = A + A[:, m]
    res = resolution_from_transfer(A, GRID, 1e-4, pixels=[5, m[5]])
    assert res["psf"][0] == pytest.approx(res["psf"][1], abs=1e-10)
    assert res["dof"] <= GRID.n_pix / 2 + 1e-6


def test_auto_strength_and_weights_and_summary(tmp_path):
    """'auto' uses the evidence; per-row weights equal pre-scaled rows; the summary names
    the points; the figure is written."""
    rng = np.random.default_rng(2)
    A = rng.uniform(size=(40, GRID.n_pix))
    y = A @ rng.uniform(size=GRID.n_pix) + 0.01 * rng.standard_normal(40)
    res = resolution(_ne(A, y), _Q(), "auto", grid=GRID)
    assert res["strength"] > 0
    wts = rng.uniform(0.5, 2.0, 40)
    r1 = resolution_from_transfer(A, GRID, 0.1, weights=wts)
    r2 = resolution_from_transfer(A * wts[:, None], GRID, 0.1)
    assert r1["diag"] == pytest.approx(r2["diag"], abs=1e-12)
    s = summary(res, GRID)
    assert len(s["points"]) == len(res["pixels"]) == 6
    assert nearest_pixels(GRID, [(0.0, 0.0)])[0] in (2 * 12 + 6, 3 * 12 + 6)
    resolution_figure(tmp_path / "r.png", GRID, res)
    assert (tmp_path / "r.png").stat().st_size > 10_000


def test_a_pixel_never_seen_is_reported_as_such(tmp_path, monkeypatch):
    """A marked pixel no row sees has a zero point-spread: the summary keeps its keys but
    says ``seen: false`` with null spread and peak offset (not 0 and a meaningless
    offset), and the figure labels it "never seen" instead of leaving it blank."""
    import matplotlib.pyplot as plt

    from moonshine import plots

    rng = np.random.default_rng(3)
    A = rng.uniform(size=(40, GRID.n_pix))
    A[:, 17] = 0.0
    res = resolution(_ne(A), _Q(), 0.1, grid=GRID, pixels=[5, 17])
    pts = json.loads(json.dumps(summary(res, GRID)))["points"]
    assert [p["seen"] for p in pts] == [True, False]
    assert set(pts[1]) == {"lat_deg", "lon_deg", "diag", "spread_deg", "peak_offset_deg",
                           "seen"}
    assert pts[1]["diag"] == 0.0 and pts[1]["spread_deg"] is None
    assert pts[1]["peak_offset_deg"] is None
    assert pts[0]["spread_deg"] > 0 and pts[0]["peak_offset_deg"] is not None
    figs = []
    monkeypatch.setattr(plots, "save", lambda fig, path: figs.append(fig) or path)
    resolution_figure(tmp_path / "r.png", GRID, res)
    psf_panel = figs[0].axes[1]  # the maps come before their colour bars
    assert [t.get_text() for t in psf_panel.texts] == ["never seen"]
    assert "1 never seen" in psf_panel.get_title()
    plt.close(figs[0])
