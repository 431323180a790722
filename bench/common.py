"""Small helpers shared by the benchmark scripts: timing and peak memory."""

import resource
import sys
import time
import tracemalloc
from pathlib import Path

#: The repository, on sys.path so that the benches share the tests' synthetic geometries.
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


class Peak:
    """Wall seconds and peak traced (numpy) memory above the start, MiB.

    Needs ``tracemalloc.start()`` to have been called once by the script.
    """

    def __enter__(self):
        tracemalloc.reset_peak()
        self.base = tracemalloc.get_traced_memory()[0]
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0
        self.peak_mb = (tracemalloc.get_traced_memory()[1] - self.base) / 2**20


def max_rss_mb():
    """Peak resident memory of this process so far, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def line(label, value, unit=""):
    print(f"  {label:<44} {value}{(' ' + unit) if unit else ''}", file=sys.stdout, flush=True)
