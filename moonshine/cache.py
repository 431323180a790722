"""Content-addressed HDF5 stage cache.

A stage's output lives in ``<cache_dir>/<stage>/<key[:16]>.h5``.  The key is the
sha256 of the stage name, its version string, the canonical JSON of the config
fields it reads and the keys of its upstream stages, so changing the noise seed
never recomputes ``transfer`` while changing the grid does.

Crash safety: a stage is written to a temporary file in the same folder, the
attribute ``complete = True`` is written last, and the file is moved into place
with ``os.replace`` (atomic on POSIX).  A file that will not open or lacks
``complete`` is reported, removed and recomputed.  An exclusive ``flock`` per
key keeps concurrent runs from computing one stage twice.
"""

import contextlib
import errno
import fcntl
import hashlib
import json
import logging
import os
import secrets
import shutil
import time
from pathlib import Path

import h5py

from . import __version__

log = logging.getLogger("moonshine")


def new_temporary(folder, prefix, suffix="", folder_too=False):
    """Create a new file (or, ``folder_too``, folder) with a random name in ``folder``.

    Unlike ``tempfile``'s, which are private (0600 / 0700), it gets the mode ``open`` or
    ``mkdir`` gives under the umask: cache files and results are renamed into place and
    shared.
    """
    for _ in range(100):
        path = Path(folder) / f"{prefix}{secrets.token_hex(4)}{suffix}"
        try:
            if folder_too:
                path.mkdir(0o777)
            else:
                os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return path
    raise FileExistsError(f"no free temporary name in {folder}")


@contextlib.contextmanager
def folder_lock(folder):
    """Exclusive ``flock`` on a folder itself (no lock file left behind), for the few
    renames that swap a result into it: runs with different caches share no key lock.
    A folder that cannot be opened, or a file system without ``flock`` on a read-only
    descriptor (NFS), gets no lock: publishing then works as it did unlocked.  Not
    re-entrant: a second lock of the same folder in one process waits for the first."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        fd = None
    try:
        if fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        if fd is not None:
            os.close(fd)  # closing the last descriptor releases the lock


class CacheError(OSError):
    """The cache directory cannot be used (read-only, full, not a directory)."""


def check_free_space(path, n_bytes, what):
    """Refuse, as a :class:`CacheError`, to write ``n_bytes`` of ``what`` beside ``path``
    on a file system that cannot hold them (with 5% and 16 MiB to spare)."""
    folder = Path(path)
    while not folder.is_dir() and folder != folder.parent:  # the file system it would be on
        folder = folder.parent
    free = shutil.disk_usage(folder).free
    need = 1.05 * n_bytes + 16 * 2**20
    if free < need:
        raise CacheError(f"{folder}: {free / 1e6:.1f} MB free, {what} needs about "
                         f"{need / 1e6:.1f} MB; free some space or choose another folder")


def file_sha256(path):
    """sha256 hex digest of a file's bytes."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def canonical(obj):
    """Canonical JSON text: sorted keys, no spaces."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def stage_key(stage, version, fields, upstream_keys):
    """sha256 hex digest identifying one stage computation."""
    text = canonical({"stage": stage, "version": version, "config": fields,
                      "upstream": dict(sorted(upstream_keys.items()))})
    return hashlib.sha256(text.encode()).hexdigest()


class Cache:
    """The stage cache under ``root``."""

    def __init__(self, root):
        self.root = Path(root)

    def path(self, stage, key):
        return self.root / stage / f"{key[:16]}.h5"

    def status(self, stage, key):
        """``'hit'``, ``'miss'`` or ``'corrupt'`` for a stage file."""
        p = self.path(stage, key)
        if not p.exists():
            return "miss"
        return "hit" if self._valid(p, key) else "corrupt"

    @staticmethod
    def _valid(path, key):
        try:
            with h5py.File(path, "r") as f:
                return bool(f.attrs.get("complete", False)) and f.attrs.get("key") == key
        except (OSError, KeyError, ValueError):
            return False

    def _folder(self, stage):
        folder = self.root / stage
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise CacheError(f"cache directory {folder}: {e.strerror or e}") from None
        if not os.access(folder, os.W_OK):
            raise CacheError(f"cache directory {folder} is not writable (use --cache-dir)")
        return folder

    @contextlib.contextmanager
    def lock(self, stage, key):
        """Exclusive lock for one key, held while the stage is checked and computed."""
        folder = self._folder(stage)
        with open(folder / f"{key[:16]}.lock", "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def get_or_compute(self, stage, key, meta, compute, force=False):
        """Path of a complete stage file, computing it with ``compute(h5file)`` if needed.

        ``compute`` writes datasets and attributes into an open, temporary HDF5 file
        and returns nothing.  ``meta`` (config JSON, upstream keys) is written as
        attributes.  Returns ``(path, computed)``.
        """
        final = self.path(stage, key)
        with self.lock(stage, key):
            # A killed run's temporary file of this key: whoever writes one holds the lock.
            for stale in final.parent.glob(f".{key[:16]}.*.tmp"):
                stale.unlink(missing_ok=True)
            if not force:
                status = self.status(stage, key)
                if status == "hit":
                    return final, False
                if status == "corrupt":
                    if final.is_dir():
                        raise CacheError(f"{final} is a folder, not a cache file: remove it")
                    log.warning("cache file %s is incomplete or corrupt: recomputing", final)
                    final.unlink(missing_ok=True)
            tmp = new_temporary(final.parent, f".{key[:16]}.", ".tmp")
            try:
                with h5py.File(tmp, "w") as f:
                    f.attrs["stage"] = stage
                    f.attrs["key"] = key
                    f.attrs["config"] = canonical(meta.get("config"))
                    f.attrs["upstream"] = canonical(meta.get("upstream", {}))
                    f.attrs["package_version"] = __version__
                    f.attrs["created"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
                    t0 = time.perf_counter()
                    compute(f)
                    f.attrs["seconds"] = time.perf_counter() - t0
                    f.flush()
                    f.attrs["complete"] = True
                with open(tmp, "rb") as fh:
                    os.fsync(fh.fileno())
                os.replace(tmp, final)
            except (OSError, RuntimeError) as e:
                Path(tmp).unlink(missing_ok=True)
                if isinstance(e, CacheError):  # the stage's own refusal, in its own words
                    raise
                if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EROFS,
                                                          errno.EACCES):
                    raise CacheError(f"cannot write {final}: {e.strerror}") from None
                # HDF5 reports a full disk as a failed file operation, without an errno.
                if getattr(e, "errno", None) is None and \
                        shutil.disk_usage(final.parent).free < 16 * 2**20:
                    raise CacheError(f"cannot write {final}: no space left on the device")\
                        from None
                raise
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
            return final, True
