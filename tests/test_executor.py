"""Executors (moonshine.executor): local and a 2-worker Dask LocalCluster agree.

The Dask cluster is the one ``--scheduler dask:local`` starts: two worker processes,
one thread each, every socket on 127.0.0.1.  The problem is the CI experiment's
geometry (configs/ci-small.yaml, computed with moonshine.ephemeris), whose rows are
checked against ``earthshine_matrix`` computed in one call in this process.
"""

import logging
import os
import socket
import threading
import time

import h5py
import numpy as np
import pytest

from moonshine import ephemeris, observability
from moonshine.config import load, time_offsets
from moonshine.executor import (
    GEOMETRY_KEYS,
    EarthshineKernel,
    LocalExecutor,
    SchedulerError,
    get_executor,
    parse_spec,
    transfer_rows,
    worker_pids,
)
from moonshine.inference import (
    accumulate,
    covariance_factor,
    exponential_covariance,
    gaussian_precision,
    marginal_normal_equations,
    row_chunks,
)
from moonshine.inference import operators as op
from moonshine.transport import earthshine as es

from .conftest import ROOT


def test_parse_spec():
    assert parse_spec("local") == ("local", 1)
    assert parse_spec(None) == ("local", 1)
    assert parse_spec("local:3") == ("local", 3)
    assert parse_spec("dask:local") == ("dask-local", 2)
    assert parse_spec("dask:local:4") == ("dask-local", 4)
    assert parse_spec("tcp://10.0.0.5:8786") == ("dask", "tcp://10.0.0.5:8786")
    assert parse_spec(" local:2 ") == ("local", 2)
    assert parse_spec("tcp://[::1]:8786") == ("dask", "tcp://[::1]:8786")
    with pytest.raises(ValueError, match="scheduler"):
        parse_spec("slurm")


@pytest.mark.parametrize("spec", ["local:0", "local:-2", "local:abc", "local:", "local:2:3",
                                  "dask:local:0", "dask:local:-1", "dask:local:x",
                                  "dask:local:99999", "local:100000"])
def test_parse_spec_refuses_bad_counts(spec):
    """1 <= N (dask:local:0 used to start no worker and wait forever) and N at most a few
    per core (dask:local:99999 tried to start that many processes)."""
    with pytest.raises(SchedulerError, match="N must be a whole number from 1 to") as err:
        parse_spec(spec)
    assert err.value.spec == spec and "local:N" in err.value.reason


@pytest.mark.parametrize("spec", ["tcp://nohost", "tcp://host:0", "tcp://host:99999",
                                  "tcp://:8786", "tcp://host:port"])
def test_parse_spec_refuses_bad_addresses(spec):
    with pytest.raises(SchedulerError, match="tcp://host:port") as err:
        parse_spec(spec)
    assert str(err.value).startswith(f"scheduler {spec!r}: ")


def _closed_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # nothing listens there once closed


def test_closed_port_fails_at_once():
    """distributed would retry for 30 s and raise a bare OSError."""
    address = f"tcp://127.0.0.1:{_closed_port()}"
    t0 = time.perf_counter()
    with pytest.raises(SchedulerError, match="cannot connect") as err:
        with get_executor(address):
            pass
    assert time.perf_counter() - t0 < 5
    assert err.value.spec == address


def test_silent_server_times_out():
    """A server that accepts but never sends the Dask handshake: distributed would wait
    without a timeout; the probe gives up after ``connect_timeout``."""
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        address = f"tcp://127.0.0.1:{srv.getsockname()[1]}"
        t0 = time.perf_counter()
        with pytest.raises(SchedulerError, match="no Dask scheduler answered within 1 s"):
            with get_executor(address, connect_timeout=1):
                pass
        assert time.perf_counter() - t0 < 5


def test_log_level_quiets_distributed_and_its_children(monkeypatch):
    """``log_level`` raises distributed's loggers, children with a level of their own
    included, and sets the level the worker processes read when they start."""
    from moonshine import executor as E

    monkeypatch.delenv("DASK_DISTRIBUTED__LOGGING", raising=False)
    names = ("distributed", "distributed.nanny", "distributed.http.proxy", "distributed.gc")
    old = {n: logging.getLogger(n).level for n in names}
    try:
        logging.getLogger("distributed.http.proxy").setLevel(logging.INFO)
        E._set_dask_log_level(logging.ERROR)
        assert all(logging.getLogger(n).getEffectiveLevel() == logging.ERROR for n in names)
        with E._dask_log_env(logging.ERROR):
            assert "'distributed': 'error'" in os.environ["DASK_DISTRIBUTED__LOGGING"]
        assert "DASK_DISTRIBUTED__LOGGING" not in os.environ
    finally:
        for n, level in old.items():
            logging.getLogger(n).setLevel(level)


def test_local_map_keeps_order_and_bounds_tasks_in_flight():
    live, peak, lock = [0], [0], threading.Lock()

    def task(i, *, delay):
        with lock:
            live[0] += 1
            peak[0] = max(peak[0], live[0])
        time.sleep(delay * (1 + i % 3))  # every task lasts: the window fills
        with lock:
            live[0] -= 1
        return i * i

    ex = LocalExecutor(threads=8)  # more threads than the window: the window must bound it
    try:
        out = list(ex.map(task, range(20), window=4, delay=0.05))
    finally:
        ex.close()
    assert out == [i * i for i in range(20)]
    assert peak[0] == 4  # exactly the window: never more, and it is used
    assert list(LocalExecutor().map(task, range(5), delay=0.0)) == [0, 1, 4, 9, 16]


def test_map_propagates_task_errors():
    def bad(i):
        if i == 3:
            raise RuntimeError("task 3 failed")
        return i

    with pytest.raises(RuntimeError, match="task 3"):
        list(LocalExecutor(threads=2).map(bad, range(6)))


@pytest.fixture(scope="module")
def ci_geometry():
    """Observable times of configs/ci-small.yaml, their geometry, grid and lunar points."""
    exp = load(ROOT / "configs" / "ci-small.yaml")
    epoch, seconds = time_offsets(exp)
    t = ephemeris.timescale().utc(epoch.year, epoch.month, epoch.day, epoch.hour,
                                  epoch.minute, epoch.second + seconds)
    data = ephemeris.compute(t, exp.observer.coordinates(), target="moon")
    lim = exp.resolved_observability()
    reason = observability.classify(data["target_alt_deg"], data["sun_alt_deg"],
                                    data["illuminated_fraction"], lim.min_target_altitude_deg,
                                    lim.max_sun_altitude_deg, lim.max_illuminated_fraction)
    idx = np.flatnonzero(reason == 0)
    geo = {k: data[k][idx] for k in GEOMETRY_KEYS}
    lat, lon = es.lunar_points("bbso10")
    grid = exp.grid.build()
    A, kept, n_points = es.earthshine_matrix(*(geo[k] for k in GEOMETRY_KEYS), grid, lat, lon)
    return geo, grid, lat, lon, A, kept, n_points


@pytest.fixture(scope="module")
def dask_executor():
    with get_executor("dask:local") as ex:
        yield ex


def _rel(a, b):
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


def test_dask_local_is_two_loopback_processes(dask_executor):
    workers = dask_executor.client.scheduler_info()["workers"]
    assert len(workers) == 2
    assert all(a.startswith("tcp://127.0.0.1:") for a in workers)
    assert dask_executor.client.scheduler.address.startswith("tcp://127.0.0.1:")
    pids = worker_pids(dask_executor)
    assert len(set(pids)) == 2 and os.getpid() not in pids


def test_transfer_rows_agree_across_executors(ci_geometry, dask_executor):
    geo, grid, lat, lon, A_ref, kept_ref, n_ref = ci_geometry
    kernel = EarthshineKernel.create(grid, lat, lon)
    runs = {}
    for name, ex in (("local", LocalExecutor()), ("dask", dask_executor)):
        parts = list(transfer_rows(ex, geo, kernel, rows_per_task=40))
        assert len(parts) == -(-len(kept_ref) // 40)  # several tasks
        runs[name] = [np.concatenate([p[i] for p in parts]) for i in range(3)]
    for t, A, n_points in runs.values():
        np.testing.assert_array_equal(t, kept_ref)
        np.testing.assert_array_equal(n_points, n_ref)
        assert _rel(A, A_ref) < 1e-10
    assert _rel(runs["dask"][1], runs["local"][1]) < 1e-10


def test_normal_equations_and_products_agree_across_executors(ci_geometry, dask_executor,
                                                              tmp_path):
    geo, grid, lat, lon, A, kept, _ = ci_geometry
    rng = np.random.default_rng(0)
    y = A @ (0.3 + 0.05 * rng.standard_normal(grid.n_pix))
    sigma = y.max() / 1e3
    y = y + sigma * rng.standard_normal(len(y))
    path = tmp_path / "transfer.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("A", data=A, chunks=(32, grid.n_pix))
    kernel = EarthshineKernel.create(grid, lat, lon)
    recompute = op.KernelRows({k: v[kept] for k, v in geo.items()}, kernel)
    X = rng.standard_normal((grid.n_pix, 2))
    D, w = grid.differences()
    Q = gaussian_precision(D, w)
    bins = np.arange(len(y)) // 12
    F = covariance_factor(exponential_covariance(grid, 0.05, 20.0), rank=30)
    ref = accumulate(row_chunks(A), y, sigma)
    ref_marg = marginal_normal_equations(A, y, bins, sigma, factor=F)
    out = {}
    with h5py.File(path, "r") as f:
        for name, ex in (("local", LocalExecutor()), ("dask", dask_executor)):
            ne = op.normal_equations(ex, f["A"], y, sigma, rows_per_task=30)
            sne = op.streamed_normal_equations(ex, f["A"], y, sigma, rows_per_task=30)
            rne = op.streamed_normal_equations(ex, recompute, y, sigma, rows_per_task=30)
            mne = op.streamed_normal_equations(ex, f["A"], y, bins=bins, eta=sigma, factor=F,
                                               rows_per_task=30)
            g = op.gaussian_posterior_cg(sne, Q, "auto", rank=60)
            s = op.sparse_map_cg(sne, D, w, "auto", gaussian=g, rank=60, max_iter=5,
                                 search_iter=3)
            gm = op.gaussian_posterior_cg(mne, Q, 1e-2, rank=60)
            out[name] = (ne.AtA, sne.AtA @ X, rne.AtA @ X, mne.AtA @ X, g.mean, g.std,
                         np.array([g.strength]), s.x, s.strength, gm.mean, gm.std)
    for name in out:
        assert _rel(out[name][0], ref.AtA) < 1e-10
        assert _rel(out[name][1], ref.AtA @ X) < 1e-10
        assert _rel(out[name][2], ref.AtA @ X) < 1e-10  # rows recomputed on the workers
        assert _rel(out[name][3], ref_marg.AtA @ X) < 1e-10  # per-bin whitening
    # Iterative solves too (auto strengths, CG stopping, IRLS): the tasks see the same
    # inputs in the same layouts, so the runs match (bitwise on one machine).
    for a, b in zip(out["dask"], out["local"], strict=True):
        assert _rel(a, b) < 1e-10
