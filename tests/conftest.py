"""Shared fixtures: an offline astropy set up on the DE421 file that moonshine uses."""

import os

# One BLAS thread per process: tests run CLI subprocesses side by side on 2 cores, where
# OpenBLAS's spinning threads would oversubscribe the machine many times over.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def astropy_de421():
    """Astropy's solar-system ephemeris pointed at skyfield-data's de421.bsp, no downloads."""
    from astropy.coordinates import solar_system_ephemeris
    from astropy.utils import iers

    from moonshine.ephemeris import _data_dir

    iers.conf.auto_download = False
    iers.conf.auto_max_age = None
    solar_system_ephemeris.set(str(_data_dir() / "de421.bsp"))
    return solar_system_ephemeris


def run_cli(*args, cwd=None, env=None):
    """Run ``moonshine`` in a subprocess; return the CompletedProcess."""
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "moonshine.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, env=full_env, timeout=600)


def counting_bars():
    """``(factory, bars)``: a progress-bar factory for ``pipeline.run`` whose bars count
    their updates, and the list of the bars it has made."""
    bars = []

    class Bar:
        def __init__(self, desc, total, **kw):
            self.desc, self.total, self.n = desc, total, 0
            bars.append(self)

        def update(self, n=1):
            self.n += n

        def close(self):
            pass

    return Bar, bars
