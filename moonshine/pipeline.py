"""The stage graph: which stages an experiment runs, their cache keys, and the runner.

A stage is a function ``run(ctx, out)`` that reads its config section and its
upstream stages' files (``ctx.inputs``) and writes named datasets and attributes
into ``out``, an open HDF5 file that the cache moves into place once complete.
"""

import json
import logging
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import h5py

from .cache import Cache, file_sha256, stage_key

log = logging.getLogger("moonshine")

#: Stage chain per experiment kind, in run order.
CHAINS = {
    "earthshine": ("ephemeris", "observability", "transfer", "scene", "observe",
                   "reconstruct", "report"),
    "rim": ("ephemeris", "observability", "transfer", "scene", "observe", "reconstruct",
            "report"),
    "planet": ("ephemeris", "observability", "transfer", "scene", "observe", "reconstruct",
               "report"),
    "sculpture": ("sculpture",),
}

#: Stages that write ``results/<name>/`` instead of a cache file.
RESULT_STAGES = ("report", "sculpture")

SIMULATE_UNTIL = "observe"


class NullBar:
    """A progress bar that shows nothing (``--quiet``, no terminal, library calls)."""

    def update(self, n=1):
        pass

    def close(self):
        pass


def silent(desc, total, **kw):
    """Progress factory that shows nothing: the default of :func:`run`."""
    return NullBar()


@dataclass
class Stage:
    """One stage: its version, upstream stages and the config sections it reads."""

    name: str
    version: str
    upstream: tuple
    sections: tuple
    run: object

    def fields(self, exp):
        data = section_fields(exp, self.sections)
        data["kind"] = exp.kind
        data["target_body"] = exp.target.body
        return data


def section_fields(exp, sections):
    """The config ``sections`` a stage key hashes, and the contents of the files they name
    (:func:`input_files_sha256`)."""
    data = {s: exp.section(s) for s in sections}
    files = input_files_sha256(exp, sections)
    if files:  # only then: the keys of stages that read no file stay as they were
        data["files_sha256"] = files
    return data


def input_files_sha256(exp, sections):
    """``{field: sha256}`` of the input files named in the config ``sections``
    (``time.times_file``, ``scene.truth.file``): a stage's key follows their contents, not
    just their names.  ``'unreadable'`` for a file that cannot be read (the stage says
    why)."""
    named = {}
    if "time" in sections and exp.time is not None and exp.time.times_file is not None:
        named["time.times_file"] = exp.time.times_file
    if "scene" in sections and exp.kind != "sculpture" and exp.scene.truth.file is not None:
        named["scene.truth.file"] = exp.scene.truth.file
    digests = {}
    for field, name in named.items():
        try:
            digests[field] = file_sha256(exp._base_dir / name)
        except OSError:
            digests[field] = "unreadable"
    return digests


STAGES = {}


def stage(name, version, upstream=(), sections=(), kinds=None):
    """Register a stage function under ``name``, for every kind or only for ``kinds``.

    A kind-specific registration (e.g. the planet kind's ``observe``, which can read a
    photometry file) takes precedence over the generic one.
    """
    def register(fn):
        st = Stage(name, version, tuple(upstream), tuple(sections), fn)
        for kind in kinds or (None,):
            STAGES[(kind, name)] = st
        return fn
    return register


def extends(name, version):
    """Version of a kind's stage that runs the generic stage ``name`` and adds to it.

    ``"<generic version>.<version>"``: a change to the generic stage changes the key of
    every stage built on it, so no cache made before the change is reused.
    """
    return f"{STAGES[(None, name)].version}.{version}"


def get_stage(kind, name):
    """The stage ``name`` as run by experiments of ``kind``."""
    return STAGES.get((kind, name)) or STAGES[(None, name)]


class Inputs:
    """Read access to upstream stage files, opened on first use."""

    def __init__(self, paths):
        self.paths = paths
        self._open = {}

    def __getitem__(self, name):
        if name not in self._open:
            self._open[name] = h5py.File(self.paths[name], "r")
        return self._open[name]

    def close(self):
        for f in self._open.values():
            f.close()
        self._open.clear()


@dataclass
class Context:
    """What a stage function sees."""

    exp: object
    inputs: Inputs
    progress: object  # progress(desc, total) -> tqdm-like bar
    keys: dict
    results_dir: Path | None = None
    name: str = ""
    executor: object = None  # moonshine.executor: where row chunks and bins are mapped


def chain(exp, until=None):
    """The stage names an experiment runs, up to and including ``until``."""
    names = CHAINS[exp.kind]
    if until is not None:
        if until not in names:
            raise ValueError(f"--until: {until!r} is not a stage of kind {exp.kind} (its "
                             f"stages: {', '.join(names)})")
        names = names[: names.index(until) + 1]
    return names


def register_stages():
    """Import the stage modules: generic first, then the kinds' overrides.

    Order matters: the exoplanet stages wrap the planet kind's, so ``stages_planet``
    must have registered before ``stages_exo`` runs.
    """
    import importlib

    for name in ("stages", "stages_planet", "stages_rim", "stages_exo"):
        importlib.import_module(f"{__package__}.{name}")


def plan(exp, cache):
    """Keys, paths and cache status for every stage of the experiment's chain.

    Returns a list of dicts with ``name``, ``key``, ``path``, ``status`` (``hit``,
    ``miss`` or ``corrupt``).
    """
    register_stages()
    keys, rows = {}, []
    for name in CHAINS[exp.kind]:
        st = get_stage(exp.kind, name)
        key = stage_key(name, st.version, st.fields(exp), {u: keys[u] for u in st.upstream})
        keys[name] = key
        if name in RESULT_STAGES:
            status = report_status(exp, key)[0]
            path = results_dir(exp) / "metrics.json"
        else:
            status, path = cache.status(name, key), cache.path(name, key)
        rows.append({"name": name, "key": key, "path": path, "status": status})
    return rows


def results_dir(exp):
    return Path(exp.output.dir) if exp.output.dir else Path("results") / exp.name


def folder_field(exp, plan=False):
    """What a refusal calls the results (or plan) folder: the key the user gave, or
    where the folder comes from when they gave none."""
    if plan:
        return "plan folder (the results folder's name + '-plan')"
    return "output.dir" if exp.output.dir else "results folder (output.dir not given)"


def plan_dir(exp):
    """Where ``moonshine plan`` publishes: beside the run's results, never over them."""
    folder = results_dir(exp)
    return folder.with_name(f"{folder.name}-plan")


def report_status(exp, key):
    """``('hit' | 'corrupt' | 'miss', why)``: ``'hit'`` if the results folder holds this
    key's report, ``'corrupt'`` if it does but is damaged (``why``, from
    :func:`damaged_output`; it is rebuilt, not reported finished), else ``'miss'``."""
    folder = results_dir(exp)
    try:
        data = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return "miss", None
    if not (isinstance(data, dict) and data.get("report_key") == key):
        return "miss", None
    why = damaged_output(folder, data)
    return ("corrupt" if why else "hit"), why


def damaged_output(folder, metrics):
    """The first file of a results folder that is gone or changed since its ``metrics``
    listed it in ``outputs_sha256``, in words, or None."""
    sums = metrics.get("outputs_sha256")
    if not isinstance(sums, dict):
        return "metrics.json lists no outputs_sha256"
    for name, digest in sums.items():
        try:
            if file_sha256(folder / name) != digest:
                return f"{name} changed since it was written"
        except OSError:
            return f"{name} is missing"
    return None


def check_inputs(exp):
    """Refuse a bad input file before any stage runs, cached or not (``ValueError``): the
    planet kind's photometry file is read whole, its skipped rows reported once; a truth
    image's header and chunks are checked, an HDF5 map read (the config and field named)."""
    if exp.kind == "planet" and exp.observations is not None:
        from .stages_planet import load_observations

        load_observations(exp)
    if exp.kind != "sculpture" and exp.scene.truth.file is not None:
        from .datasets import DataError, check_map_file
        from .scene import truth_path

        try:
            check_map_file(truth_path(exp.scene.truth.file, exp._base_dir), exp.grid.build(),
                           exp.scene.bands)
        except DataError as e:
            raise ValueError(f"{exp._path}: scene.truth.file: {e}") from None


def run(exp, cache_dir, until=None, force=False, progress=None, summary=None, executor=None):
    """Run the experiment's stages up to ``until``; return per-stage records.

    Each record: name, status before running (hit/miss/...), seconds, path.
    ``summary(record)`` is called after each stage (for the CLI's report).
    """
    from .executor import LocalExecutor
    from .inference.operators import close_files

    executor = executor or LocalExecutor()
    progress = progress or silent
    cache = Cache(cache_dir)
    names = chain(exp, until)
    if set(RESULT_STAGES) & set(names):
        from .stages import check_replaceable

        check_replaceable(results_dir(exp), exp.name, cache_dir,  # before the work
                          exp._path, field=folder_field(exp))
    check_inputs(exp)
    rows = [r for r in plan(exp, cache) if r["name"] in names]
    keys = {r["name"]: r["key"] for r in rows}
    paths, records = {}, []
    for row in rows:
        name = row["name"]
        st = get_stage(exp.kind, name)
        log.info("%s: %s (key %s)%s", name, row["status"], row["key"][:16],
                 ", --force" if force else "")
        inputs = Inputs({u: paths[u] for u in st.upstream})
        ctx = Context(exp, inputs, progress, keys, results_dir(exp), name, executor)
        t0 = time.perf_counter()
        try:
            if name in RESULT_STAGES:
                # The key's lock also serializes concurrent runs writing one results folder.
                with cache.lock(name, row["key"]):
                    status, why = report_status(exp, row["key"])
                    if status == "corrupt" and not force:
                        warnings.warn(f"{results_dir(exp)} is damaged ({why}): rebuilding it",
                                      stacklevel=2)
                    computed = force or status != "hit"
                    if computed:
                        st.run(ctx, None)
                path = row["path"]
            else:
                meta = {"config": st.fields(exp), "upstream": {u: keys[u] for u in st.upstream}}
                path, computed = cache.get_or_compute(
                    name, row["key"], meta, lambda out, st=st, ctx=ctx: st.run(ctx, out),
                    force=force)
        finally:
            inputs.close()
            close_files()  # HDF5 files the row sources opened in this process
        paths[name] = path
        rec = {**row, "path": path, "computed": computed, "seconds": time.perf_counter() - t0}
        records.append(rec)
        if summary:
            summary(rec)
    return records
