"""Stage cache: content keys, crash safety, corruption recovery, concurrent runs."""

import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import yaml

from moonshine import config
from moonshine.cache import Cache, CacheError, stage_key
from moonshine.pipeline import plan

from .conftest import ROOT, run_cli


def _exp(**changes):
    data = yaml.safe_load((ROOT / "configs/ci-small.yaml").read_text())
    for dotted, value in changes.items():
        section, key = dotted.split(".")
        data[section][key] = value
    return config.Experiment.model_validate(data)


def _keys(exp, tmp_path):
    from moonshine import stages  # noqa: F401

    return {r["name"]: r["key"] for r in plan(exp, Cache(tmp_path))}


def test_keys_change_exactly_with_inputs(tmp_path):
    base = _keys(_exp(), tmp_path)
    seed = _keys(_exp(**{"noise.seed": 99}), tmp_path)
    grid = _keys(_exp(**{"grid.n_lon": 36}), tmp_path)
    sun = _keys(_exp(**{"observability.max_sun_altitude_deg": -12}), tmp_path)
    assert seed["ephemeris"] == base["ephemeris"] and seed["observability"] == base["observability"]
    for name in ("transfer", "scene"):
        if base.get(name):
            assert seed[name] == base[name]
            assert grid[name] != base[name]
    if base.get("observe"):
        assert seed["observe"] != base["observe"]
    assert grid["ephemeris"] == base["ephemeris"]
    assert sun["ephemeris"] == base["ephemeris"] and sun["observability"] != base["observability"]


def test_key_depends_on_version_and_upstream():
    k = stage_key("s", "1", {"a": 1}, {"u": "x"})
    assert k != stage_key("s", "2", {"a": 1}, {"u": "x"})
    assert k != stage_key("s", "1", {"a": 1}, {"u": "y"})
    assert k == stage_key("s", "1", {"a": 1}, {"u": "x"})


def _write(f):
    f["x"] = np.arange(10.0)


def test_truncated_or_incomplete_file_is_recomputed(tmp_path):
    cache = Cache(tmp_path)
    key = "ab" * 32
    path, computed = cache.get_or_compute("s", key, {}, _write)
    assert computed and cache.status("s", key) == "hit"
    path.write_bytes(path.read_bytes()[:200])  # truncated
    assert cache.status("s", key) == "corrupt"
    path2, computed = cache.get_or_compute("s", key, {}, _write)
    assert computed and path2 == path
    with h5py.File(path, "r") as f:
        assert f["x"][:].tolist() == list(range(10)) and f.attrs["complete"]
    with h5py.File(path, "a") as f:  # a file without the completion mark
        del f.attrs["complete"]
    assert cache.status("s", key) == "corrupt"
    assert cache.get_or_compute("s", key, {}, _write)[1]


def test_a_folder_in_a_cache_files_place_is_a_clear_error(tmp_path):
    """A folder where a stage file belongs is reported (never deleted), not a crash."""
    cache = Cache(tmp_path)
    key = "ef" * 32
    cache.path("s", key).mkdir(parents=True)
    assert cache.status("s", key) == "corrupt"
    with pytest.raises(CacheError, match="is a folder, not a cache file"):
        cache.get_or_compute("s", key, {}, _write)
    assert cache.path("s", key).is_dir()


KILLED = """
import sys, time, pathlib
import numpy as np
from moonshine.cache import Cache
def slow(f):
    f["x"] = np.zeros(1000)
    pathlib.Path(sys.argv[2]).touch()
    time.sleep(60)
Cache(sys.argv[1]).get_or_compute("s", "cd" * 32, {}, slow)
"""


def test_sigkill_mid_write_leaves_nothing_complete(tmp_path):
    flag = tmp_path / "writing"
    p = subprocess.Popen([sys.executable, "-c", KILLED, str(tmp_path / "c"), str(flag)])
    for _ in range(600):
        if flag.exists():
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    cache = Cache(tmp_path / "c")
    assert cache.status("s", "cd" * 32) == "miss"
    for f in (tmp_path / "c" / "s").glob("*.h5"):
        assert Cache._valid(f, "cd" * 32) is False
    path, computed = cache.get_or_compute("s", "cd" * 32, {}, _write)
    assert computed and cache.status("s", "cd" * 32) == "hit"


def test_concurrent_simulate_runs_agree(tmp_path):
    cfg = ROOT / "configs/ci-small.yaml"
    args = [sys.executable, "-m", "moonshine.cli", "simulate", str(cfg), "--cache-dir",
            str(tmp_path / "cache"), "--until", "observability"]
    procs = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              cwd=tmp_path) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    computed = sum(line.split()[1] == "computed" for o, _ in outs for line in o.splitlines()
                   if line.startswith("ephemeris"))
    assert computed == 1  # the second run waited on the lock and reused the file
    files = sorted((tmp_path / "cache" / "ephemeris").glob("*.h5"))
    assert len(files) == 1


def test_stages_command_shows_hits_after_a_run(tmp_path):
    cfg = ROOT / "configs/ci-small.yaml"
    r = run_cli("simulate", cfg, "--cache-dir", tmp_path / "c", "--until", "observability",
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    s = run_cli("stages", cfg, "--cache-dir", tmp_path / "c", cwd=tmp_path)
    rows = {line.split()[0]: line.split()[1] for line in s.stdout.splitlines()}
    assert rows["ephemeris"] == "hit" and rows["observability"] == "hit"


def test_unusable_cache_dir_is_a_clear_error(tmp_path):
    """A cache path that is a file (as root, permission bits would not stop us)."""
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    r = run_cli("simulate", ROOT / "configs/ci-small.yaml", "--cache-dir", blocker,
                "--until", "ephemeris", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "cache directory" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "results").exists()


def test_a_disk_too_full_for_a_stage_is_refused_in_words(tmp_path, monkeypatch):
    """The free space is checked before HDF5 writes into a full disk (which fails with
    tracebacks, or crashes): 1 MB free against 8 MB of transfer matrix and 16 MiB spare."""
    import shutil
    from collections import namedtuple

    from moonshine.cache import check_free_space

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 10**6, 10**6))
    with pytest.raises(CacheError, match=r": 1.0 MB free, the transfer matrix needs about "
                                         r"25.2 MB; free some space"):
        check_free_space(tmp_path, 8 * 10**6, "the transfer matrix")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 0, 10**9))
    check_free_space(tmp_path, 8 * 10**6, "the transfer matrix")


@pytest.mark.parametrize("error", [OSError("Can't synchronously write data (file write "
                                           "failed)"), RuntimeError("Can't decrement id ref")])
def test_a_disk_filling_during_a_stage_write_is_one_line(tmp_path, monkeypatch, error):
    """HDF5 failing on a full disk says so without an errno (an OSError or a RuntimeError):
    with the disk then full it is a CacheError in words and the temporary file is gone;
    with room left the error is HDF5's own."""
    import shutil
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")

    def compute(f):
        f["x"] = [1]
        raise error

    cache = Cache(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 10**6, 10**6))
    with pytest.raises(CacheError, match=r"^cannot write .*: no space left on the device$"):
        cache.get_or_compute("s", "a" * 64, {}, compute)
    assert [p.name for p in (tmp_path / "s").iterdir()] == [f"{'a' * 16}.lock"]
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 0, 10**9))
    with pytest.raises(type(error)) as raised:
        cache.get_or_compute("s", "a" * 64, {}, compute)
    assert not isinstance(raised.value, CacheError)


def test_a_stages_own_errors_keep_their_words_on_a_full_disk(tmp_path, monkeypatch):
    """On a nearly full disk a stage's own refusal (the transfer matrix's free-space
    check) and an unrelated error with an errno are not turned into 'no space left'."""
    import shutil
    from collections import namedtuple

    from moonshine.cache import check_free_space

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 10**6, 10**6))
    cache = Cache(tmp_path)
    with pytest.raises(CacheError, match=r"1.0 MB free, the transfer matrix needs about"):
        cache.get_or_compute("s", "a" * 64, {}, lambda f: check_free_space(
            f.filename, 8 * 10**6, "the transfer matrix"))

    def missing(f):
        raise FileNotFoundError(2, "No such file or directory", "truth.png")

    with pytest.raises(FileNotFoundError):
        cache.get_or_compute("s", "a" * 64, {}, missing)


def test_a_killed_runs_temporary_file_is_removed_by_the_next(tmp_path):
    """A SIGKILL leaves ``.<key>.<hex>.tmp``; the next writer of that key, holding its
    lock, removes it (another key's is left to its own writer)."""
    cache = Cache(tmp_path)
    key, other = "a" * 64, "b" * 64
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / f".{key[:16]}.1234abcd.tmp").write_bytes(b"x" * 100)
    (folder / f".{other[:16]}.1234abcd.tmp").write_bytes(b"x")
    cache.get_or_compute("s", key, {}, lambda f: f.create_dataset("x", data=[1]))
    assert sorted(p.name for p in folder.iterdir()) == [
        f".{other[:16]}.1234abcd.tmp", f"{key[:16]}.h5", f"{key[:16]}.lock"]
