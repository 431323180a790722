"""Injected faults and concurrent runs: nothing finished is lost, nothing half-done looks done.

Slow (run by ``make faults`` and ``make test-all``): ``moonshine run`` on
``configs/ci-small.yaml`` is killed with SIGKILL or SIGINT at random instants inside
every stage; after each kill no stage file that looks complete is incomplete, and a
rerun produces outputs identical to an uninterrupted run.  Corrupt cache files are
recomputed; four concurrent runs on one cache compute each stage once.
"""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from moonshine.cache import Cache

from .conftest import ROOT

CONFIG = ROOT / "configs" / "ci-small.yaml"
TRIALS = int(os.environ.get("MOONSHINE_FAULT_TRIALS", "24"))
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1")


def _args(cache):
    return [sys.executable, "-m", "moonshine.cli", "run", str(CONFIG), "--cache-dir", str(cache)]


def _digest(work):
    """Contents of every stage file and of the results (timings and timestamps left out)."""
    out = {}
    for f in sorted((work / "cache").rglob("*.h5")):
        with h5py.File(f, "r") as h:
            out[f.parent.name] = {k: np.asarray(h[k]).tobytes() for k in h}
    with h5py.File(work / "results" / "ci-small" / "reconstruction.h5", "r") as h:
        out["results"] = {k: np.asarray(h[k]).tobytes() for k in h}
    m = json.loads((work / "results" / "ci-small" / "metrics.json").read_text())
    m.pop("seconds")
    out["metrics"] = m
    return out


def _no_false_complete(cache):
    """Every file at a final stage path is complete; temporary files are never final."""
    for f in cache.rglob("*.h5"):
        assert not f.name.startswith(".")
        with h5py.File(f, "r") as h:
            assert h.attrs["complete"] and h.attrs["key"].startswith(f.stem)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    work = tmp_path_factory.mktemp("ref")
    t0 = time.perf_counter()
    subprocess.run(_args(work / "cache"), cwd=work, env=ENV, check=True, capture_output=True)
    total = time.perf_counter() - t0
    m = json.loads((work / "results" / "ci-small" / "metrics.json").read_text())
    return _digest(work), total, m["seconds"]


@pytest.mark.slow
def test_killed_runs_recover_bit_identical(reference, tmp_path):
    ref, total, seconds = reference
    rng = np.random.default_rng(2026)
    # Kill instants spread over the run, so every stage's window is hit (startup included).
    instants = np.sort(rng.uniform(0.3, total, TRIALS))
    outcomes = []
    for k, when in enumerate(instants):
        work = tmp_path / f"t{k}"
        work.mkdir()
        sig = signal.SIGKILL if k % 2 == 0 else signal.SIGINT
        p = subprocess.Popen(_args(work / "cache"), cwd=work, env=ENV,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        time.sleep(when)
        p.send_signal(sig)
        p.communicate(timeout=300)
        if (work / "cache").exists():
            _no_false_complete(work / "cache")
        r = subprocess.run(_args(work / "cache"), cwd=work, env=ENV, capture_output=True)
        assert r.returncode == 0, r.stderr
        assert _digest(work) == ref, f"trial {k}: outputs differ after {sig.name} at {when:.2f}s"
        outcomes.append((sig.name, round(float(when), 2), p.returncode))
    print(f"\n{len(outcomes)} faults injected, 0 losses: {outcomes}")


def _dask_run(cache, *extra):
    """``moonshine run`` on ``dask:local:2`` in its own process group, as from a terminal."""
    return subprocess.Popen(_args(cache) + ["--scheduler", "dask:local:2", *extra],
                            cwd=cache.parent, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


@pytest.mark.slow
def test_ctrl_c_under_dask_local_prints_no_traceback(tmp_path):
    """Ctrl-C, which a terminal sends to the whole process group, under ``dask:local``:
    exit 130 and the interrupt's message, and none of distributed's atexit and nanny
    tracebacks.  Once the cluster runs, the workers leave the interrupt to their parent:
    under ``--quiet`` the message alone.  (A worker caught inside its interpreter's start,
    before it reads WORKER_ENV, may print its own.)"""
    message = "interrupted: completed stages are kept in the cache"
    for k, when in enumerate(np.linspace(0.0, 1.5, 6)):
        cache = tmp_path / f"running{k}"
        p = _dask_run(cache, "--quiet")
        while not list(cache.glob("ephemeris/*.h5")):  # the cluster is up
            assert p.poll() is None, p.communicate()
            time.sleep(0.05)
        time.sleep(when)
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=120)
        # CPython may end an interrupted dask run by re-raising SIGINT: a shell's 130 too.
        assert p.returncode in (130, -signal.SIGINT), f"+{when:.1f} s: {err}"
        assert err.splitlines() == [message], f"+{when:.1f} s: {err}"
    for k, when in enumerate(np.linspace(0.8, 2.4, 5)):
        p = _dask_run(tmp_path / f"starting{k}")
        time.sleep(when)
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=120)
        assert p.returncode in (130, -signal.SIGINT), f"at {when:.1f} s: {err}"
        assert message in err.splitlines() and "Exception ignored" not in err, err
        assert "atexit" not in err and "Nanny failed" not in err, err


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["truncate", "zero", "wrong-key"])
def test_corrupt_cache_files_are_recomputed(reference, tmp_path, damage):
    ref, _, _ = reference
    subprocess.run(_args(tmp_path / "cache"), cwd=tmp_path, env=ENV, check=True,
                   capture_output=True)
    target = next((tmp_path / "cache" / "transfer").glob("*.h5"))
    if damage == "truncate":
        target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
    elif damage == "zero":
        target.write_bytes(bytes(target.stat().st_size))
    else:
        with h5py.File(target, "a") as h:
            h.attrs["key"] = "0" * 64
    r = subprocess.run(_args(tmp_path / "cache") + ["-v"], cwd=tmp_path, env=ENV,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "corrupt" in r.stderr
    assert Cache._valid(target, h5py.File(target, "r").attrs["key"])
    assert _digest(tmp_path) == ref


@pytest.mark.slow
def test_four_concurrent_runs_compute_each_stage_once(reference, tmp_path):
    ref, _, _ = reference
    procs = [subprocess.Popen(_args(tmp_path / "cache"), cwd=tmp_path, env=ENV,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(4)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    for stage in ("ephemeris", "observability", "transfer", "scene", "observe", "reconstruct",
                  "report"):
        computed = sum(line.split()[:2] == [stage, "computed"] for o, _ in outs
                       for line in o.splitlines())
        assert computed == 1, (stage, computed)
    assert _digest(tmp_path) == ref
