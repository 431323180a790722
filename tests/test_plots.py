"""Figure helpers: what a clipped colour scale tells the reader; the light curve shows
both the data and the prediction."""

import matplotlib.pyplot as plt
import numpy as np
import pytest

from moonshine import plots


def test_clipped_scale_is_announced():
    x = np.array([-77.7, 0.2, 130.6])
    assert plots.clipped_note(x, 0, 0.65) == " (values -77.7 to 131, clipped)"
    assert plots.clipped_note(np.array([0.1, 0.6]), 0, 0.65) == ""
    assert plots._extend(x, 0, 0.65) == "both"
    assert plots._extend(np.array([0.1, 0.9]), 0, 0.65) == "max"
    assert plots._extend(np.ma.masked_invalid([np.nan, -1.0, 0.3]), 0, 1) == "min"
    assert plots._extend(x, None, None) == "neither"


def _drawn(monkeypatch, make):
    """The figure ``make`` draws, kept open instead of saved."""
    figs = []
    monkeypatch.setattr(plots, "save", lambda fig, path: figs.append(fig) or path)
    make()
    return figs[0]


@pytest.mark.parametrize("n", [50, 5000])
def test_light_curve_shows_data_on_top_of_prediction(monkeypatch, n):
    """The observed points are drawn over wider prediction discs (the data were hidden
    under the prediction), at a few points and at thousands, and both are in the legend."""
    utc = [f"2010-01-{1 + i * 28 // n:02d}T{i % 24:02d}:00:00Z" for i in range(n)]
    y = np.linspace(1.0, 2.0, n)
    fig = _drawn(monkeypatch, lambda: plots.light_curve_figure(None, utc, y, y + 0.01, 0.01))
    lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
    obs, pred = lines["observed y"], lines["predicted A x_hat"]
    assert obs.get_zorder() > pred.get_zorder()
    assert pred.get_markersize() >= 2 * obs.get_markersize()
    assert obs.get_linestyle() == pred.get_linestyle() == "None"  # no lines across gaps
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == [
        "observed y", "predicted A x_hat"]
    plt.close(fig)
