"""The ``moonshine`` command line: parse, validate, run the pipeline, print a summary."""

import functools
import logging
import os
import signal
import sys
import threading
import warnings

import click

from . import __version__

# A dask:local worker is a spawned process that imports this module first, as its
# parent's main module.  A terminal's Ctrl-C reaches the whole process group, but the
# parent owns the interrupt: it closes its workers, and they exit when it dies
# (distributed's parent-alive pipe).  The name is executor.WORKER_ENV.
if os.environ.get("MOONSHINE_DASK_WORKER"):
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class _StopCheckedBar:
    """A progress bar whose every update raises the interrupt a swallowing frame ate.

    A signal handler's exception raised inside a garbage-collector callback or a
    ``__del__`` (dask.distributed runs one per collection) is printed and ignored, and
    the run would go on: work that shows progress stops at its next update instead.
    """

    def __init__(self, bar):
        self._bar = bar

    def update(self, n=1):
        if _STOP.is_set():
            raise KeyboardInterrupt
        self._bar.update(n)

    def close(self):
        self._bar.close()


def _progress_factory(quiet):
    """Progress bars on stderr, shown after one second, only on a terminal."""
    if quiet or not sys.stderr.isatty():
        from .pipeline import silent as make
    else:
        from tqdm import tqdm

        def make(desc, total, **kw):
            return tqdm(total=total, desc=desc, delay=1.0, file=sys.stderr, leave=False,
                        dynamic_ncols=True, **kw)
    return lambda desc, total, **kw: _StopCheckedBar(make(desc, total, **kw))


def _fail(message):
    click.echo(f"error: {message}", err=True)
    sys.exit(2)


def _load(path):
    from .config import ConfigError, load

    try:
        return load(path)
    except ConfigError as e:
        _fail(str(e))


def _describe_stage(rec):
    """One summary line of a finished stage, from its file's attributes."""
    import h5py

    name = rec["name"]
    how = "computed" if rec.get("computed") else "cached"
    line = f"{name:<14} {how:<8} {rec['seconds']:7.2f} s"
    if str(rec["path"]).endswith(".json"):
        return f"{line}  {rec['path']}"
    with h5py.File(rec["path"], "r") as f:
        summary = f.attrs.get("summary")
    return f"{line}  {summary}" if summary is not None else line


class _LogFormat(logging.Formatter):
    """``moonshine: message`` for -v's INFO lines, ``warning: message`` above."""

    def format(self, record):
        msg = record.getMessage()
        return f"moonshine: {msg}" if record.levelno < logging.WARNING else \
            f"{record.levelname.lower()}: {msg}"


def _configure_logging(verbose):
    """The ``moonshine`` logger on stderr: INFO with -v, else warnings only."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_LogFormat())
    log = logging.getLogger("moonshine")
    log.handlers[:] = [handler]
    log.propagate = False
    log.setLevel(logging.INFO if verbose else logging.WARNING)
    return log


def _until(exp, until, command, default=None):
    """The stage to stop after: ``--until`` if given (checked, and not past ``default``),
    else ``default``."""
    from .pipeline import CHAINS, chain

    names = CHAINS[exp.kind]
    if until is None and default is not None and default not in names:
        _fail(f"{command} does not apply to kind {exp.kind} (its stages: "
              f"{', '.join(names)}); use moonshine run")
    until = until if until is not None else default
    try:
        chain(exp, until)  # checks --until before any work
    except ValueError as e:
        _fail(str(e))
    if default in names and names.index(until) > names.index(default):
        _fail(f"--until {until}: {command} stops at or before {default}; use moonshine run "
              f"--until {until}")
    return until


def _run(config, cache_dir, until, force, quiet, verbose, scheduler="local", command="run",
         default_until=None):
    from .cache import CacheError
    from .executor import SchedulerError, get_executor, parse_spec
    from .pipeline import run

    exp = _load(config)
    until = _until(exp, until, command, default_until)
    try:
        parse_spec(scheduler)
    except SchedulerError as e:
        _fail(f"--scheduler {e.spec!r}: {e.reason}")
    _one_line_warnings()
    log = _configure_logging(verbose)
    # dask.distributed logs every worker start and stop at INFO: only with -v.  Under
    # --quiet nothing: a loaded machine's teardown races log heartbeat ERRORs that
    # change no result (a failure that matters reaches moonshine as an exception).
    dask_level = logging.INFO if verbose else logging.CRITICAL if quiet else logging.WARNING

    def summary(rec):
        if _STOP.is_set():  # an interrupt swallowed during the stage: stop before the next
            raise KeyboardInterrupt
        log.info("%s: %s in %.2f s (key %s) -> %s", rec["name"],
                 "computed" if rec.get("computed") else "cached", rec["seconds"],
                 rec["key"][:16], rec["path"])
        if not quiet:
            click.echo(_describe_stage(rec))

    try:
        with get_executor(scheduler, log_level=dask_level) as executor:
            log.info("executor %s, %d worker(s)", executor.name, executor.n_workers)
            records = run(exp, cache_dir, until=until, force=force,
                          progress=_progress_factory(quiet), summary=summary,
                          executor=executor)
    except SchedulerError as e:
        _fail(f"--scheduler {e.spec!r}: {e.reason}")
    except (CacheError, ValueError) as e:
        _fail(str(e))
    except KeyboardInterrupt:
        _exit_interrupted(silence=scheduler.startswith("dask") and not verbose)
    final = records[-1] if records else None
    if final and str(final["path"]).endswith("metrics.json") and not quiet:
        from .tables import result_summary

        click.echo(result_summary(final["path"]))
    return records


def _one_line_warnings():
    warnings.formatwarning = lambda msg, cat, *a, **k: f"warning: {msg}\n"


def _say_interrupted(text="interrupted"):
    """The interrupt's one line on stderr, once: a second signal may come before or after
    the first one's line."""
    if not _SAID.is_set():
        _SAID.set()
        click.echo(text, err=True)


def _exit_interrupted(silence=False):
    """Exit 130 on Ctrl-C; ``silence``: drop the dask workers' shutdown chatter."""
    _say_interrupted("interrupted: completed stages are kept in the cache")
    if silence:
        _silence_stderr()
    sys.exit(130)


def _cache_dir(ctx, param, value):
    """``--cache-dir``: a folder (made if absent), not a file and not empty text."""
    from pathlib import Path

    if not str(value).strip():
        _fail(f"--cache-dir: {value!r} must name a cache directory, e.g. .cache/moonshine")
    if Path(value).exists() and not Path(value).is_dir():
        _fail(f"--cache-dir: {value!r} is a file, not a cache directory")
    try:
        Path(value).resolve()
    except (RuntimeError, OSError) as e:  # a symbolic link loop: RuntimeError until 3.13
        _fail(f"--cache-dir: {value!r} cannot be followed ({e})")
    return value


def _cache_option():
    return click.option("--cache-dir", default=".cache/moonshine", show_default=True,
                        callback=_cache_dir, help="Where stage files are kept.")


_common = [
    # config.load checks the file, in one line (click's own check would print four).
    click.argument("config", type=click.Path(readable=False)),
    _cache_option(),
    click.option("--force", is_flag=True, help="Recompute the stages even if cached."),
    click.option("--until", default=None, metavar="STAGE", help="Stop after this stage."),
    click.option("--quiet", "-q", is_flag=True, help="No progress bars or summary."),
    click.option("-v", "--verbose", is_flag=True, help="Log what each stage does."),
    click.option("--scheduler", default="local", show_default=True,
                 help="local, local:N, dask:local[:N] (a LocalCluster on 127.0.0.1) or "
                      "tcp://host:port (an existing Dask scheduler)."),
]


def _with_common(fn):
    for dec in reversed(_common):
        fn = dec(fn)
    return fn


class _Group(click.Group):
    """Ctrl-C or SIGTERM anywhere in a command (loading the config too) exits 130; a
    usage error (an unknown option, a bad value) is one line, exit 2."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True,
             **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, **extra)
        try:
            sys.exit(super().main(args, prog_name, complete_var, False, **extra))
        except click.exceptions.NoArgsIsHelpError as e:  # no command: the help, as click
            e.show()
            sys.exit(e.exit_code)
        except click.UsageError as e:
            where = f" (see {e.ctx.command_path} --help)" if e.ctx else ""
            click.echo(f"error: {e.format_message()}{where}", err=True)
            sys.exit(e.exit_code)
        except click.ClickException as e:
            click.echo(f"error: {e.format_message()}", err=True)
            sys.exit(e.exit_code)
        except click.Abort:
            _say_interrupted()
            sys.exit(130)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            _say_interrupted()
            sys.exit(130)
        except Exception:
            # An interrupt during an import can surface as another error (pydantic's
            # SchemaError, "ImportError: initialization failed"): it is still the interrupt.
            if _STOP.is_set():
                _say_interrupted()
                sys.exit(130)
            raise


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="moonshine")
def main():
    """moonshine: diffuse reflectance imaging with the Moon, planets and sculptures."""
    _STOP.clear()  # a library caller may invoke main more than once
    _SAID.clear()
    if getattr(sys.unraisablehook, "func", None) is not _unraisable:
        sys.unraisablehook = functools.partial(_unraisable, default=sys.unraisablehook)
    # `timeout`, `kill` and batch schedulers stop with SIGTERM: unwind as for Ctrl-C, so
    # temporary files are removed and completed stages kept.
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _interrupted)
        signal.signal(signal.SIGTERM, _interrupted)


#: Set by the first Ctrl-C or SIGTERM, for the checks that re-raise a swallowed one.
_STOP = threading.Event()
#: Set once the interrupt's line is written.
_SAID = threading.Event()


def _silence_stderr():
    """Send what is left of stderr to the null device.

    An interrupted dask.distributed start leaves a half-made cluster whose atexit close
    and nanny tasks print tracebacks that change nothing; after the interrupt's message
    nothing else is worth reading.  Only for the command's own stderr (not a caller's
    captured stream: CliRunner, a notebook).
    """
    try:
        if sys.stderr.fileno() != 2:
            return
    except (AttributeError, OSError, ValueError):  # not backed by a file descriptor
        return
    sys.stderr.flush()
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 2)
    os.close(null)


def _unraisable(unraisable, default):
    """After an interrupt, exceptions Python cannot raise (a ``__del__``, a gc callback)
    are the interrupt or what it broke there; :data:`_STOP` re-raises the interrupt.
    Before it, ``default`` (the hook this one wraps) reports them."""
    if not _STOP.is_set():
        default(unraisable)


def _interrupted(signum, frame):
    """The first Ctrl-C or SIGTERM unwinds (cleaning up); a second one while that runs
    exits 130 at once (a temporary file left behind never looks complete)."""
    _STOP.set()
    signal.signal(signal.SIGINT, _interrupted_again)
    signal.signal(signal.SIGTERM, _interrupted_again)
    raise KeyboardInterrupt


def _interrupted_again(signum, frame):
    """A second Ctrl-C or SIGTERM: the line (if the first did not get to it), exit 130.

    Written to file descriptor 2 directly: the main thread may be inside a write to
    ``sys.stderr``, which a handler must not re-enter."""
    try:
        if not _SAID.is_set():
            _SAID.set()
            os.write(2, b"interrupted\n")
    finally:
        os._exit(130)


@main.command()
@click.argument("config", type=click.Path(readable=False))
@_cache_option()
def validate(config, cache_dir):
    """Check an experiment file and print what it will run."""
    from .pipeline import chain, check_inputs, folder_field, results_dir
    from .stages import check_replaceable

    exp = _load(config)
    _one_line_warnings()
    try:
        check_inputs(exp)
        check_replaceable(results_dir(exp), exp.name, cache_dir, exp._path,  # as `run` will
                          field=folder_field(exp))
    except ValueError as e:
        _fail(str(e))
    click.echo(f"{config}: valid {exp.kind} experiment '{exp.name}'; stages: "
               f"{' -> '.join(chain(exp))}")


@main.command()
@_with_common
def simulate(config, cache_dir, force, until, quiet, verbose, scheduler):
    """Run the stages up to the simulated observations."""
    from .pipeline import SIMULATE_UNTIL

    _run(config, cache_dir, until, force, quiet, verbose, scheduler, command="simulate",
         default_until=SIMULATE_UNTIL)


@main.command()
@_with_common
def reconstruct(config, cache_dir, force, until, quiet, verbose, scheduler):
    """Invert the observations (reusing cached stages), write figures and metrics."""
    _run(config, cache_dir, until, force, quiet, verbose, scheduler, command="reconstruct")


@main.command(name="run")
@_with_common
def run_cmd(config, cache_dir, force, until, quiet, verbose, scheduler):
    """Run every stage of the experiment."""
    _run(config, cache_dir, until, force, quiet, verbose, scheduler)


@main.command()
@click.argument("config", type=click.Path(readable=False))
@_cache_option()
def stages(config, cache_dir):
    """Show the stage graph with the cache status and file of each stage."""
    from .cache import Cache
    from .pipeline import get_stage, plan

    exp = _load(config)
    for row in plan(exp, Cache(cache_dir)):
        ups = ", ".join(get_stage(exp.kind, row["name"]).upstream)
        click.echo(f"{row['name']:<14} {row['status']:<10} {row['path']}"
                   + (f"   <- {ups}" if ups else ""))


@main.command(name="plan")
@click.argument("config", type=click.Path(readable=False))
@click.option("--budget", "-k", type=int, default=None, metavar="K",
              help="How many times (or nights) to choose [default: plan.budget].")
@click.option("--nights", is_flag=True, default=None, help="Choose whole nights, not times.")
@_cache_option()
@click.option("--quiet", "-q", is_flag=True, help="No progress bars or summary.")
def plan_cmd(config, budget, nights, cache_dir, quiet):
    """Choose the K times (or nights) that most reduce the map's posterior uncertainty."""
    from .cache import CacheError
    from .planner import comparison_table, run_plan

    exp = _load(config)
    _one_line_warnings()
    try:
        m = run_plan(exp, cache_dir, budget=budget, nights=nights,
                     progress=_progress_factory(quiet))
    except (CacheError, ValueError) as e:
        _fail(str(e))
    except KeyboardInterrupt:
        _exit_interrupted()
    if not quiet:
        from .pipeline import plan_dir

        pool = (f"{m['n_candidate_nights']} candidate nights" if m["unit"] == "nights"
                else f"{m['n_candidates']} candidate times")
        click.echo(f"{m['criterion']}-optimal plan of {m['budget']} {m['unit']} from "
                   f"{pool} in {m['seconds']['plan']:.1f} s "
                   f"-> {plan_dir(exp)}/schedule.csv")
        click.echo(comparison_table(m["runs"]), nl=False)


@main.command()
@click.argument("results", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option("--runs", is_flag=True, help="One row per entry of `runs` instead.")
def table(results, runs):
    """Print a markdown table of finished experiments (folders under results/)."""
    from .tables import TableError, results_table, runs_table

    try:
        results = list(dict.fromkeys(results))  # a folder named twice is one table row
        if runs and len(results) > 1:  # each folder's runs have columns of their own
            text = "\n".join(f"### {r}\n\n{runs_table(r)}" for r in results)
        else:
            text = "".join(runs_table(r) for r in results) if runs else results_table(results)
        click.echo(text)
    except TableError as e:
        _fail(str(e))
    except OSError as e:
        _fail(f"cannot read results: {e}")


if __name__ == "__main__":
    main(prog_name="moonshine")
