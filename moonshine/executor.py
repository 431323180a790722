"""Where independent tasks run: this process, or a Dask cluster (DESIGN.md, "Scale").

An executor has ``map(fn, iterable, **const)`` (results in input order, lazily, at most
``window`` tasks in flight so that memory stays bounded), ``scatter(obj)`` (ship a
large read-only object to the workers once; pass the handle in ``const``), ``name`` and
``n_workers``.  Specs accepted by :func:`get_executor`:

``local`` (default)
    this process, tasks one after another; numba and BLAS supply the threads.
``local:N``
    this process, ``N`` >= 1 threads (for tasks that release the GIL: numpy and BLAS).
``dask:local`` / ``dask:local:N``
    a ``distributed.LocalCluster`` of ``N`` >= 1 (default 2) single-threaded worker
    processes bound to 127.0.0.1, started here and closed on exit.
``tcp://host:port``
    an existing Dask scheduler.

Results do not depend on the executor: the callers split work into tasks by rules
that depend only on the problem (never on the number of workers) and reduce the
task results on the client in task order, so the same floating-point operations
happen in the same order everywhere.

:func:`transfer_rows` maps row chunks of the earthshine transfer matrix: each task
receives the geometry of its times (27 floats per row) and computes its rows on
the worker; ``A`` itself is never shipped to a worker.
"""

import logging
import os
import re
import threading
from collections import deque
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

#: Geometry arrays an earthshine task needs per time (see ``transport.earthshine``).
GEOMETRY_KEYS = ("sun_km", "moon_km", "observer_km", "earth_rot", "moon_rot")

#: Default bytes of ``A`` per transfer task (64 MiB: 129 rows of a 1-degree map).
TRANSFER_TASK_BYTES = 2**26

#: One numba kernel launch at a time per process: the kernel is already parallel over
#: times, and numba's workqueue threading layer must not be entered from two threads.
_KERNEL_LOCK = threading.Lock()


class LocalExecutor:
    """Tasks in this process: serially (``threads=1``) or on a thread pool."""

    def __init__(self, threads=1):
        self.threads = max(1, int(threads))
        self.name = "local" if self.threads == 1 else f"local:{self.threads}"
        self._pool = None

    @property
    def n_workers(self):
        return self.threads

    def scatter(self, obj):
        return obj

    def map(self, fn, iterable, *, window=None, **const):
        """``fn(item, **const)`` for each item, in order (a generator)."""
        if self.threads == 1:
            return (fn(item, **const) for item in iterable)
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(self.threads)
        return _windowed(lambda item: self._pool.submit(fn, item, **const), iterable,
                         window or 2 * self.threads, lambda f: f.result(), lambda f: f.cancel())

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


class DaskExecutor:
    """Tasks on a Dask cluster through a ``distributed.Client``."""

    def __init__(self, client, cluster=None, name=None):
        self.client, self.cluster = client, cluster
        self.name = name or client.scheduler.address

    @property
    def n_workers(self):
        return max(1, len(self.client.scheduler_info()["workers"]))

    def scatter(self, obj):
        """A handle to ``obj`` held by every worker (one transfer per worker)."""
        return self.client.scatter(obj, broadcast=True, hash=False)

    def map(self, fn, iterable, *, window=None, **const):
        """``fn(item, **const)`` on the workers, in order, ``window`` tasks in flight."""
        submit = lambda item: self.client.submit(fn, item, pure=False, **const)
        return _windowed(submit, iterable, window or 2 * self.n_workers,
                         lambda f: f.result(), lambda f: f.cancel())

    def close(self):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _windowed(submit, iterable, window, result, cancel):
    """Yield results in input order, keeping at most ``window`` submitted tasks."""
    pending = deque()
    items = iter(iterable)
    try:
        for item in items:
            pending.append(submit(item))
            if len(pending) >= window:
                break
        while pending:
            done = result(pending[0])
            pending.popleft()
            # Refill once the head is done (never more than ``window`` in flight) and before
            # handing it over, so the workers stay busy while the consumer works.
            for item in items:
                pending.append(submit(item))
                break
            yield done
    finally:
        for f in pending:  # the consumer stopped early or a task failed
            cancel(f)


#: The spec forms :func:`parse_spec` accepts, for error messages.
SPEC_FORMS = "local, local:N, dask:local[:N] or tcp://host:port"

#: Seconds to wait for an existing Dask scheduler to answer (distributed's default is 30).
CONNECT_TIMEOUT = 10.0

_ADDRESS = re.compile(r"(tcp|tls)://(\[[^\]/]+\]|[^:/\[\]\s]+):(\d+)/?")


class SchedulerError(ValueError):
    """A scheduler spec that does not parse, or a scheduler that does not answer.

    ``spec``: the spec as given; ``reason``: what is wrong and what is allowed.
    """

    def __init__(self, spec, reason):
        super().__init__(f"scheduler {spec!r}: {reason}")
        self.spec, self.reason = spec, reason


#: Most workers of a local executor: more than a few per core only thrash (and a huge
#: N would start that many processes).
MAX_LOCAL_WORKERS = max(8, 4 * (os.cpu_count() or 1))


def _count(spec, text):
    if not re.fullmatch(r"\+?\d+", text.strip()) or not 1 <= int(text) <= MAX_LOCAL_WORKERS:
        raise SchedulerError(spec, f"N must be a whole number from 1 to {MAX_LOCAL_WORKERS} "
                                   f"(4 per core here), got {text!r} (allowed: {SPEC_FORMS})")
    return int(text)


def parse_spec(spec):
    """``(kind, argument)`` of an executor spec (see the module docstring).

    Raises :class:`SchedulerError` (a ``ValueError``) naming the spec and the allowed forms.
    """
    text = "local" if spec is None else str(spec).strip()
    if text == "local":
        return "local", 1
    if text.startswith("local:"):
        return "local", _count(spec, text[len("local:"):])
    if text == "dask:local":
        return "dask-local", 2
    if text.startswith("dask:local:"):
        return "dask-local", _count(spec, text[len("dask:local:"):])
    if text.startswith(("tcp://", "tls://")):
        m = _ADDRESS.fullmatch(text)
        if not m or not 1 <= int(m[3]) <= 65535:
            raise SchedulerError(spec, "a Dask scheduler address is tcp://host:port with a "
                                       f"port 1-65535 (allowed: {SPEC_FORMS})")
        return "dask", text.rstrip("/")
    if text.startswith(("ucx://", "inproc://")):
        return "dask", text
    raise SchedulerError(spec, f"expected {SPEC_FORMS} (N from 1 to {MAX_LOCAL_WORKERS})")


def _probe(address, timeout):
    """Fail fast, with a reason, when no Dask scheduler answers at a tcp/tls address.

    distributed retries a refused connection until its timeout and waits without one
    for the handshake of a server that accepts but never speaks.  A Dask scheduler
    writes its handshake first, so on ``tcp://`` the first bytes must come within
    ``timeout``; on ``tls://`` the client speaks first and only the connection is tried.
    """
    import socket

    m = _ADDRESS.fullmatch(address)
    if not m:
        return
    host, port = m[2].strip("[]"), int(m[3])
    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            if m[1] == "tcp" and not sock.recv(1):
                raise SchedulerError(address, "the server there closed the connection: "
                                              "not a Dask scheduler")
    except socket.gaierror:
        raise SchedulerError(address, f"unknown host {host!r}") from None
    except TimeoutError:
        raise SchedulerError(address, f"no Dask scheduler answered within {timeout:g} s")\
            from None
    except OSError as e:
        raise SchedulerError(address, f"cannot connect ({e.strerror or e}); is a Dask "
                                      "scheduler running there?") from None


def _set_dask_log_level(level):
    """``distributed``'s loggers in this process to ``level`` or above (their children
    included: some set a level of their own)."""
    logging.getLogger("distributed").setLevel(level)
    for name, logger in list(logging.root.manager.loggerDict.items()):
        if (name.startswith("distributed.") and isinstance(logger, logging.Logger)
                and logger.level != logging.NOTSET and logger.level < level):
            logger.setLevel(level)


#: Set in the environment of ``dask:local`` workers: the command's main module, which a
#: spawned worker imports first, then leaves Ctrl-C to the parent (``moonshine.cli``).
WORKER_ENV = "MOONSHINE_DASK_WORKER"


@contextmanager
def _environ(key, value):
    """``os.environ[key] = value`` inside the block, for the processes started there
    (they inherit the environment at spawn); the old value after it."""
    old = os.environ.get(key)
    os.environ[key] = value
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = old


@contextmanager
def _dask_log_env(level):
    """Worker processes read their log level from the environment when they import
    ``distributed``: set it for the processes started inside the block."""
    if level is None:
        yield
        return
    name = logging.getLevelName(level).lower()
    quieter = logging.getLevelName(max(level, logging.WARNING)).lower()
    # A cancelled task (an interrupt's teardown) is a state-machine WARNING in the worker,
    # which the client's interrupt handler cannot reach: below -v, errors only.
    cancels = logging.getLevelName(level if level <= logging.INFO
                                   else max(level, logging.ERROR)).lower()
    with _environ("DASK_DISTRIBUTED__LOGGING", repr({
            "distributed": name, "distributed.client": quieter, "distributed.gc": quieter,
            "distributed.worker.state_machine": cancels})):
        yield


@contextmanager
def get_executor(spec="local", *, threads_per_worker=1, memory_limit="auto", log_level=None,
                 connect_timeout=CONNECT_TIMEOUT):
    """An executor for ``spec`` (module docstring); closes what it started on exit.

    ``dask:local`` starts worker *processes* (``processes=True``), one thread each by
    default, every socket on 127.0.0.1, no dashboard (the scheduler's HTTP routes on a
    free port).  Workers inherit this
    environment, with ``NUMBA_NUM_THREADS`` set to ``threads_per_worker`` so that
    numba kernels do not oversubscribe the cores (Dask's nanny already sets one BLAS
    thread per worker).  ``log_level`` (e.g. ``logging.WARNING``): the least level
    ``distributed`` logs, here and in the workers (None: distributed's defaults).
    ``tcp://host:port``: :class:`SchedulerError` if nothing answers within
    ``connect_timeout`` seconds (at once if the port is closed).
    """
    kind, arg = parse_spec(spec)
    with ExitStack() as stack:
        if kind == "local":
            ex = LocalExecutor(arg)
        else:
            if kind == "dask":
                _probe(arg, connect_timeout)
            from distributed import Client, LocalCluster

            if log_level is not None:
                _set_dask_log_level(log_level)
            stack.enter_context(_dask_log_env(log_level))  # also for workers restarted later
            if kind == "dask-local":
                stack.enter_context(_environ(WORKER_ENV, "1"))
                cluster = LocalCluster(
                    n_workers=arg, threads_per_worker=threads_per_worker, processes=True,
                    host="127.0.0.1", dashboard_address=None, memory_limit=memory_limit,
                    silence_logs=log_level or logging.WARNING,
                    scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                    env={"NUMBA_NUM_THREADS": str(threads_per_worker)})
                ex = DaskExecutor(Client(cluster), cluster, name=f"dask:local:{arg}")
            else:
                try:
                    client = Client(arg, timeout=connect_timeout)
                except OSError as e:  # TimeoutError included
                    reason = (str(e).strip() or type(e).__name__).splitlines()[0]
                    raise SchedulerError(arg, f"no Dask scheduler answered within "
                                              f"{connect_timeout:g} s ({reason})") from None
                ex = DaskExecutor(client, name=arg)
        stack.callback(ex.close)
        try:
            yield ex
        except KeyboardInterrupt:
            if kind != "local":  # the interrupted tasks' teardown errors change nothing
                _set_dask_log_level(logging.CRITICAL)
                logging.getLogger("asyncio").setLevel(logging.CRITICAL)  # their tasks'
            raise


# --- transfer rows on workers ------------------------------------------------------------

@dataclass(frozen=True)
class EarthshineKernel:
    """What a worker needs, besides the geometry, to compute earthshine rows.

    Small and picklable: the grid travels as its description (``grid.describe()``),
    rebuilt once per worker process.
    """

    grid: tuple
    points_lat_deg: tuple
    points_lon_deg: tuple
    hapke_params: tuple = ()
    supersample: int = 1

    @classmethod
    def create(cls, grid, points_lat_deg, points_lon_deg, hapke_params=None, supersample=1):
        return cls(tuple(sorted(grid.describe().items())),
                   tuple(map(float, np.atleast_1d(points_lat_deg))),
                   tuple(map(float, np.atleast_1d(points_lon_deg))),
                   tuple(sorted((hapke_params or {}).items())), int(supersample))

    @property
    def n_pix(self):
        return _grid(self.grid).n_pix

    def rows(self, geometry):
        """Rows of ``A`` ``(n, n_pix)`` float64 and usable points ``(n,)`` for times that
        all have at least one usable lunar point (``geometry``: :data:`GEOMETRY_KEYS`)."""
        from .transport import earthshine

        with _KERNEL_LOCK:
            A, kept, n_points = earthshine.earthshine_matrix(
                *(geometry[k] for k in GEOMETRY_KEYS), _grid(self.grid),
                np.array(self.points_lat_deg), np.array(self.points_lon_deg),
                hapke_params=dict(self.hapke_params) or None, supersample=self.supersample,
                chunk=max(1, len(geometry["sun_km"])))
        if len(kept) != len(geometry["sun_km"]):
            raise ValueError("EarthshineKernel.rows: some times have no usable lunar point; "
                             "select them with earthshine.usable_times first")
        return A, n_points


@lru_cache(maxsize=8)
def _grid(description):
    from .grids import make_grid

    return make_grid(**dict(description))


def _transfer_task(geometry, *, kernel):
    return kernel.rows(geometry)


def default_task_rows(n_pix, task_bytes=TRANSFER_TASK_BYTES):
    """Rows per task so that one task's rows of ``A`` (float64) take ``task_bytes``."""
    return max(1, int(task_bytes) // (8 * max(1, int(n_pix))))


def transfer_rows(executor, geometry, kernel, kept=None, rows_per_task=None):
    """Earthshine rows of ``A``, computed as independent tasks, yielded in time order.

    ``geometry``: dict of :data:`GEOMETRY_KEYS` arrays over the candidate times
    (geocentric GCRS km, ``(N, 3)``; rotations ``(N, 3, 3)``); ``kernel``: an
    :class:`EarthshineKernel`; ``kept``: the times with a usable lunar point
    (computed with :func:`moonshine.transport.earthshine.usable_times` if None).
    Each task gets only its times' geometry.  Yields ``(time_index, rows,
    n_points)``: indices into the candidate times, rows of ``A`` and the number of usable
    points averaged in each row, with at most ``2 * n_workers`` tasks' rows alive at once.
    """
    from .transport import earthshine

    if kept is None:
        kept, _ = earthshine.usable_times(geometry["sun_km"], geometry["moon_km"],
                                          geometry["observer_km"], geometry["moon_rot"],
                                          np.array(kernel.points_lat_deg),
                                          np.array(kernel.points_lon_deg))
    kept = np.asarray(kept)
    step = rows_per_task or default_task_rows(kernel.n_pix)
    slices = [slice(lo, min(lo + step, len(kept))) for lo in range(0, len(kept), step)]
    tasks = ({k: np.ascontiguousarray(geometry[k][kept[s]]) for k in GEOMETRY_KEYS}
             for s in slices)
    for s, (rows, n_points) in zip(slices, executor.map(_transfer_task, tasks, kernel=kernel),
                                   strict=True):
        yield kept[s], rows, n_points


def worker_memory_mb(executor, reset=False):
    """``(resident, peak resident)`` memory of each worker process, MiB, from
    ``/proc/self/status`` (this process for a local executor).  ``reset=True`` first
    restarts the peak counters (``/proc/self/clear_refs``), so that the next call
    reports the peak of the work in between."""
    fn = _reset_memory if reset else _memory
    if isinstance(executor, DaskExecutor):
        return [v for _, v in sorted(executor.client.run(fn).items())]
    return [fn()]


def _memory():
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmRSS:", "VmHWM:")):
                key, value = line.split(":")
                out[key] = int(value.split()[0]) / 1024.0
    return out["VmRSS"], out["VmHWM"]


def _reset_memory():
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset the peak RSS (Linux >= 4.0, proc(5))
    return _memory()


def worker_pids(executor):
    """Process ids of the workers (for tests that check they are separate processes)."""
    if isinstance(executor, DaskExecutor):
        return sorted(executor.client.run(os.getpid).values())
    return [os.getpid()]
