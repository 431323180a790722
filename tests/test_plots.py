"""Figure helpers: what a clipped colour scale tells the reader."""

import numpy as np

from moonshine import plots


def test_clipped_scale_is_announced():
    x = np.array([-77.7, 0.2, 130.6])
    assert plots.clipped_note(x, 0, 0.65) == " (values -77.7 to 131, clipped)"
    assert plots.clipped_note(np.array([0.1, 0.6]), 0, 0.65) == ""
    assert plots._extend(x, 0, 0.65) == "both"
    assert plots._extend(np.array([0.1, 0.9]), 0, 0.65) == "max"
    assert plots._extend(np.ma.masked_invalid([np.nan, -1.0, 0.3]), 0, 1) == "min"
    assert plots._extend(x, None, None) == "neither"
