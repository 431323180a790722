"""File inputs fuzzed: photometry CSVs and truth maps never crash, errors name file and line.

Mutations of ``data_small/photometry-example.csv`` (truncation, garbage bytes, NaN,
negative, absurd and overlong values, bands without a solar magnitude, dropped columns)
and of truth-map files (truncated or garbage PNG/HDF5, wrong shapes, NaN) either load or
raise the loader's own one-line error (``PhotometryError`` / ``DataError``) naming the
file; nothing else escapes.
"""

import os

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from moonshine.datasets import DataError, file_map
from moonshine.grids import LatLonGrid
from moonshine.photometry import PhotometryError, read_photometry
from moonshine.scene import band_names

from .conftest import ROOT

EXAMPLE = (ROOT / "data_small" / "photometry-example.csv").read_text()
BANDS = band_names("mars")  # the pipeline's: Mars's bands, then gray and RGB
LINES = EXAMPLE.splitlines()
# ``make fuzz`` raises the case count (MOONSHINE_FUZZ_CASES, as tests/test_fuzz.py).
FUZZ = settings(max_examples=max(150, int(os.environ.get("MOONSHINE_FUZZ_CASES", "0")) // 2),
                deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture])

FIELD_VALUES = st.sampled_from(["nan", "-1", "0", "", "1e999", "2099-01-01T00:00:00Z", "x",
                                "☾", "V", "mars", "-3.2", "1963-02-31T00:00:00Z", "gray", "r",
                                "-1000", "1e308", "9" * 200_000])


@st.composite
def mutated_csv(draw):
    lines = list(LINES)
    how = draw(st.sampled_from(["field", "truncate", "garbage", "drop-column", "dup"]))
    data_rows = [i for i, line in enumerate(lines) if line and not line.startswith(("#", "utc"))]
    i = draw(st.sampled_from(data_rows))
    if how == "field":
        cells = lines[i].split(",")
        cells[draw(st.integers(0, len(cells) - 1))] = draw(FIELD_VALUES)
        lines[i] = ",".join(cells)
    elif how == "truncate":
        text = "\n".join(lines)
        return text[: draw(st.integers(0, len(text)))].encode()
    elif how == "garbage":
        return draw(st.binary(min_size=1, max_size=200)) + "\n".join(lines).encode()
    elif how == "drop-column":
        k = draw(st.integers(0, 5))
        lines = [",".join(c for j, c in enumerate(line.split(",")) if j != k)
                 if not line.startswith("#") else line for line in lines]
    else:
        lines.insert(i, lines[i])
    return "\n".join(lines).encode()


def test_photometry_fuzz(tmp_path):
    outcomes = {"loaded": 0, "refused": 0}

    @FUZZ
    @given(mutated_csv(), st.booleans())
    def case(content, strict):
        f = tmp_path / "p.csv"
        f.write_bytes(content)
        try:
            with np.errstate(over="raise", invalid="raise"):  # no silent inf or NaN flux
                ph = read_photometry(f, BANDS, strict=strict)
            outcomes["loaded"] += 1
            for line, reason in ph.problems:  # every skipped row is reported with its line
                assert isinstance(line, int) and line >= 1 and reason
        except PhotometryError as e:
            outcomes["refused"] += 1
            assert "\n" not in str(e) and str(f) in str(e)

    case()
    assert outcomes["loaded"] and outcomes["refused"]


GRID = LatLonGrid(12, 6)


def _h5(path, data):
    with h5py.File(path, "w") as h:
        h["x"] = data


@pytest.mark.parametrize("kind", ["empty", "garbage-png", "truncated-png", "garbage-h5",
                                  "wrong-shape", "nan", "no-x"])
def test_truth_file_errors_name_the_file(tmp_path, kind):
    from PIL import Image

    good_png = tmp_path / "good.png"
    Image.fromarray(np.full((32, 64, 3), 128, np.uint8)).save(good_png)
    f = tmp_path / ("map.h5" if kind in ("garbage-h5", "wrong-shape", "nan", "no-x")
                    else "map.png")
    if kind == "empty":
        f.write_bytes(b"")
    elif kind == "garbage-png":
        f.write_bytes(b"\x89PNG\r\n garbage" * 10)
    elif kind == "truncated-png":
        f.write_bytes(good_png.read_bytes()[:60])
    elif kind == "garbage-h5":
        f.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(100))
    elif kind == "wrong-shape":
        _h5(f, np.zeros((3, GRID.n_pix + 1)))
    elif kind == "nan":
        _h5(f, np.full(GRID.n_pix, np.nan))
    else:
        with h5py.File(f, "w") as h:
            h["y"] = np.zeros(GRID.n_pix)
    with pytest.raises(DataError) as err:
        file_map(f, GRID, ["gray"])
    assert str(f) in str(err.value) and "\n" not in str(err.value)
    assert file_map(good_png, GRID, ["gray"]).shape == (1, GRID.n_pix)
