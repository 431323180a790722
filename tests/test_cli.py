"""The command line's contract: bad input is one line naming the option or file, the value
and what is allowed, exit status 2, no traceback; ``--quiet`` keeps stderr empty."""

import json
import os
import socket
import time

import pytest

from .conftest import ROOT, run_cli

CI = ROOT / "configs" / "ci-small.yaml"
SCULPTURE = ROOT / "configs" / "sculpture.yaml"


def _one_line_error(r):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr and len(lines) == 1, r.stderr
    assert lines[0].startswith("error: ")
    return lines[0]


@pytest.mark.parametrize("spec", ["local:0", "local:-2", "local:abc", "dask:local:0",
                                  "tcp://nohost", "slurm"])
def test_bad_scheduler_is_one_line(spec, tmp_path):
    r = run_cli("simulate", CI, "--until", "ephemeris", "--cache-dir", tmp_path / "c",
                "--scheduler", spec, cwd=tmp_path)
    line = _one_line_error(r)
    assert f"--scheduler {spec!r}" in line
    for form in ("local:N", "dask:local[:N]", "tcp://host:port"):
        assert form in line, line
    assert not (tmp_path / "c").exists()  # refused before any stage ran


def test_unreachable_scheduler_is_one_line_and_fast(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: the connection is refused
    t0 = time.perf_counter()
    r = run_cli("run", CI, "--cache-dir", tmp_path / "c", "--scheduler",
                f"tcp://127.0.0.1:{port}", cwd=tmp_path)
    assert time.perf_counter() - t0 < 15
    line = _one_line_error(r)
    assert f"--scheduler 'tcp://127.0.0.1:{port}'" in line and "cannot connect" in line


@pytest.mark.parametrize("args, command", [(("simulate",), "simulate"),
                                           (("plan", "-k", "5"), "plan")])
def test_command_that_does_not_apply_to_the_kind(args, command, tmp_path):
    """No blame on an --until the user never gave."""
    r = run_cli(args[0], SCULPTURE, *args[1:], "--cache-dir", tmp_path / "c", cwd=tmp_path)
    line = _one_line_error(r)
    assert "--until" not in line
    assert f"{command} does not apply to kind sculpture (its stages: sculpture)" in line
    assert "moonshine run" in line


def test_simulate_stops_at_the_observations(tmp_path):
    r = run_cli("simulate", CI, "--until", "report", "--cache-dir", tmp_path / "c",
                cwd=tmp_path)
    line = _one_line_error(r)
    assert "--until report: simulate stops at or before observe" in line
    assert not (tmp_path / "c").exists() and not (tmp_path / "results").exists()


def test_simulate_of_a_kind_without_observe_runs_the_stage_named():
    from moonshine import cli, config

    assert cli._until(config.load(SCULPTURE), "sculpture", "simulate", "observe") == "sculpture"


def test_plan_does_not_apply_to_a_rim(tmp_path):
    r = run_cli("plan", ROOT / "configs" / "earth-rim-0.4.yaml", "-k", "5", "--cache-dir",
                tmp_path / "c", cwd=tmp_path)
    assert "plan does not apply to kind rim" in _one_line_error(r)


@pytest.mark.parametrize("args, needle", [
    (("validate", "--bogus", "x"), "No such option '--bogus'. (see moonshine validate --help)"),
    (("plan", str(CI), "-k", "abc"), "'abc' is not a valid integer. (see moonshine plan"),
    (("run",), "Missing argument 'CONFIG'. (see moonshine run --help)"),
    (("nosuch",), "No such command 'nosuch'."),
])
def test_usage_errors_are_one_line(args, needle, tmp_path):
    line = _one_line_error(run_cli(*args, cwd=tmp_path))
    assert needle in line and "Usage:" not in line


def test_given_until_is_named(tmp_path):
    r = run_cli("run", SCULPTURE, "--until", "observe", "--cache-dir", tmp_path / "c",
                cwd=tmp_path)
    line = _one_line_error(r)
    assert "--until: 'observe' is not a stage of kind sculpture" in line


@pytest.mark.parametrize("text, runs, needle", [
    ("[1, 2]", False, "an array, not a JSON object"),
    ("[1, 2]", True, "an array, not a JSON object"),
    ("7", True, "a number, not a JSON object"),
    ("{}", False, "none of the table's fields"),
    ("{}", True, "no run with a psnr_db"),
    ('{"runs": 3}', True, "runs must be a list of objects"),
    ('{"runs": [1]}', True, "runs must be a list of objects"),
    ("{oops", False, "not valid JSON"),
    ('{"psnr_db": "high"}', False, 'psnr_db is "high", must be a number'),
    ('{"n_pixels_seen": 3, "n_pixels_scored": true}', False, "n_pixels_scored is true"),
    ('{"uniform_fit": {"psnr_db": [1]}}', False, "uniform_fit.psnr_db is [1]"),
    ('{"runs": [{"psnr_db": 1, "pearson_r": "0.5"}]}', True, 'pearson_r is "0.5"'),
    ('{"runs": [{"psnr_db": 1, "variant": 2}]}', True, "variant is 2, must be a string"),
    ("[" * 100_000 + "]" * 100_000, False, "nested too deeply"),
])
def test_table_refuses_what_is_not_metrics(text, runs, needle, tmp_path):
    d = tmp_path / "exp"
    d.mkdir()
    (d / "metrics.json").write_text(text)
    r = run_cli("table", *(["--runs"] if runs else []), d, cwd=tmp_path)
    line = _one_line_error(r)
    assert str(d / "metrics.json") in line and needle in line, line
    assert r.stdout == ""


def test_table_of_metrics(tmp_path):
    d = tmp_path / "exp"
    d.mkdir()
    (d / "metrics.json").write_text('{"psnr_db": 20.5, "n_observations": 10, '
                                    '"n_pixels_seen": 2000.0, "n_pixels_scored": 1970.5, '
                                    '"uniform_fit": {"psnr_db": 12.25}, '
                                    '"runs": [{"n": 3, "psnr_db": 1.0, "pearson_r": 0.5}]}')
    r = run_cli("table", d, cwd=tmp_path)
    assert r.returncode == 0 and "| exp | 10 |" in r.stdout and "20.50" in r.stdout
    head, _, row = r.stdout.strip().splitlines()
    cells = dict(zip(head.split(" | "), row.split(" | "), strict=True))
    assert cells["PSNR uniform fit (dB)"] == "12.25"
    assert cells["pixels seen / scored"] == "2000 / 1970.5"  # counts averaged over repeats
    r = run_cli("table", "--runs", d, cwd=tmp_path)
    assert r.returncode == 0 and "| 3 | 1.000 | 0.500 |" in r.stdout
    (d / "metrics.json").write_text('{"runs": [{"n": 3, "psnr_db": 1.0, "pearson_r": 0.5, '
                                    '"std_calibration": {"within_1_std": 0.25, '
                                    '"within_2_std": 0.5, "rms_z": 4}}]}')
    r = run_cli("table", "--runs", d, cwd=tmp_path)
    assert r.stdout.splitlines()[::2] == [
        "| n | psnr_db | pearson_r | within_1_std | within_2_std | rms_z |",
        "| 3 | 1.000 | 0.500 | 0.250 | 0.500 | 4 |"]


def test_table_of_runs_of_several_folders_heads_each(tmp_path):
    """Each folder's runs have their own columns: a heading per folder, once each."""
    for name, run in (("a", '{"n": 3, "psnr_db": 1.0, "pearson_r": 0.5}'),
                      ("b", '{"variant": "planned", "psnr_db": 2.0, "pearson_r": 0.25, '
                            '"ssim": 0.125, "mean_posterior_std": 0.5}')):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.json").write_text(f'{{"runs": [{run}]}}')
    r = run_cli("table", "--runs", "a", "b", "a", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    parts = r.stdout.split("\n\n")
    assert [parts[0], parts[2]] == ["### a", "### b"] and len(parts) == 5, r.stdout
    assert parts[3] == ("| variant | psnr_db | pearson_r | ssim | mean_posterior_std |\n"
                        "|---|---|---|---|---|\n| planned | 2.000 | 0.250 | 0.125 | 0.500 |")


def test_quiet_dask_local_keeps_stderr_empty(tmp_path):
    """distributed logs every scheduler, nanny and worker event at INFO."""
    r = run_cli("simulate", CI, "--until", "transfer", "--cache-dir", tmp_path / "c",
                "--scheduler", "dask:local", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stderr == "" and r.stdout == ""


def test_verbose_logs_each_stage(tmp_path):
    r = run_cli("simulate", CI, "--until", "observability", "--cache-dir", tmp_path / "c",
                "-v", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "moonshine: executor local, 1 worker(s)" in r.stderr
    for name in ("ephemeris", "observability"):
        assert f"moonshine: {name}: computed in " in r.stderr, r.stderr
    assert r.stdout == ""
    quiet = run_cli("simulate", CI, "--until", "observability", "--cache-dir", tmp_path / "c",
                    "--quiet", cwd=tmp_path)
    assert quiet.returncode == 0 and quiet.stderr == "" and quiet.stdout == ""


def test_sigterm_unwinds_like_ctrl_c(tmp_path):
    """SIGTERM (``timeout``, batch schedulers) mid-run: exit 130 with the interrupted
    message, completed stages kept, no temporary file or folder left behind."""
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "moonshine.cli", "run", str(CI),
                             "--cache-dir", str(tmp_path / "cache")], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().startswith("ephemeris")  # a stage is complete
    time.sleep(0.3)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err
    assert list((tmp_path / "cache" / "ephemeris").glob("*.h5"))
    assert not [p for p in tmp_path.rglob(".*") if not p.name.endswith(".lock")]


_SWALLOWED_INTERRUPT = """
import os, signal, sys
from moonshine import cli, ephemeris

states = ephemeris.body_states


class Swallower:  # as dask.distributed's garbage-collector callback: exceptions ignored
    def __del__(self):
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(10_000):  # the handler runs in this frame
            pass


def body_states(t):
    Swallower()
    print("the interrupt was swallowed", file=sys.stderr)
    return states(t)


ephemeris.body_states = body_states
cli.main(sys.argv[1:])
"""


def test_an_interrupt_swallowed_by_a_callback_still_stops_the_run(tmp_path):
    """Ctrl-C during a ``__del__`` or gc callback is printed and ignored by Python; the
    run must stop all the same, at its next progress update."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _SWALLOWED_INTERRUPT, "run", str(CI),
                        "--cache-dir", str(tmp_path / "cache")], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.stderr.splitlines() == ["the interrupt was swallowed",  # not printed again
                                     "interrupted: completed stages are kept in the cache"]
    assert r.returncode == 130  # the run stopped anyway, inside the stage:
    assert not list((tmp_path / "cache").rglob("*.h5"))


_INTERRUPTED_IMPORT = """
import os, signal, sys
from moonshine import cli, config


def load(path):
    try:
        os.kill(os.getpid(), signal.SIGINT)
        signal.pause()
    except KeyboardInterrupt as e:  # as a C extension's import turns it into its own error
        raise ImportError("initialization failed") from e


config.load = load
cli.main(sys.argv[1:])
"""


def test_an_interrupt_turned_into_another_error_still_exits_130(tmp_path):
    """Ctrl-C while pydantic or scipy is imported surfaces as their own error."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _INTERRUPTED_IMPORT, "run", str(CI),
                        "--cache-dir", str(tmp_path / "cache")], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert (r.returncode, r.stderr) == (130, "interrupted\n")


@pytest.mark.parametrize("said", [False, True])
def test_a_second_interrupt_exits_130_with_one_line(said):
    """Two signals 1 ms apart: the second exits at once, saying the line if the first
    had not yet."""
    import subprocess
    import sys

    probe = ("import signal; from moonshine import cli\n"
             f"if {said}: cli._say_interrupted()\n"
             "try:\n    cli._interrupted(signal.SIGINT, None)\n"
             "except KeyboardInterrupt:\n"
             "    signal.getsignal(signal.SIGTERM)(signal.SIGTERM, None)")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert (r.returncode, r.stderr) == (130, "interrupted\n")


def test_dask_local_workers_leave_ctrl_c_to_their_parent():
    """A spawned worker imports the command's module first, with WORKER_ENV set."""
    import subprocess
    import sys

    from moonshine.executor import WORKER_ENV

    # The handler before the import is the runner's: a background job starts ignoring it.
    probe = ("import signal; before = signal.getsignal(signal.SIGINT); import moonshine.cli; "
             "after = signal.getsignal(signal.SIGINT); "
             "print(after == signal.SIG_IGN, after == before)")
    for env in ({WORKER_ENV: "1"}, {}):
        r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                           env={k: v for k, v in os.environ.items() if k != WORKER_ENV} | env)
        ignored, unchanged = r.stdout.split()
        assert (ignored if env else unchanged) == "True", r.stderr


def test_another_experiments_results_folder_is_refused_before_any_work(tmp_path):
    import yaml

    cfg = yaml.safe_load(CI.read_text())
    cfg["output"]["dir"] = "shared"
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(cfg))
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "metrics.json").write_text('{"experiment": "earth-year"}')
    for args in (("run", path, "--cache-dir", tmp_path / "c"), ("validate", path)):
        assert _one_line_error(run_cli(*args, cwd=tmp_path)).startswith(
            f"error: {path}: output.dir: shared holds the result of experiment 'earth-year', "
            "not 'ci-small'")
    assert not list((tmp_path / "c").rglob("*.h5"))
    r = run_cli("validate", path, "--cache-dir", tmp_path / "shared" / "cache", cwd=tmp_path)
    assert "overlaps the cache folder" in _one_line_error(r)
    assert not (tmp_path / "results").exists()


def test_an_unreadable_truth_image_is_refused_before_any_work(tmp_path):
    """A truth file that exists but is no image: one line naming the config, the field and
    the file, from `validate` and before `run` computes a stage."""
    import yaml

    cfg = yaml.safe_load(CI.read_text())
    cfg["scene"]["truth"] = {"file": "garbage.png"}
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(cfg))
    (tmp_path / "garbage.png").write_bytes(b"not a picture")
    for args in (("validate", path), ("run", path, "--cache-dir", tmp_path / "c")):
        assert _one_line_error(run_cli(*args, cwd=tmp_path)).startswith(
            f"error: {path}: scene.truth.file: cannot read image {tmp_path / 'garbage.png'}: ")
    assert not list((tmp_path / "c").rglob("*.h5"))


def test_force_recomputes_every_stage_and_no_figures_means_no_folder(tmp_path):
    """A cached rerun computes nothing; ``--force`` computes every stage again, to the same
    numbers.  With ``output.figures: false`` there is no figures folder, and the summary
    names none."""
    import yaml

    cfg = yaml.safe_load(CI.read_text())
    cfg["output"]["figures"] = False
    path = tmp_path / "ci.yaml"
    path.write_text(yaml.safe_dump(cfg))
    cache = ("--cache-dir", tmp_path / "c")

    def statuses(*extra):
        r = run_cli("run", path, *cache, *extra, cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        lines = r.stdout.strip().splitlines()  # a table of the stages, then the summary
        return [ln.split()[1] for ln in lines[:-1]], lines[-1]

    first, _ = statuses()
    metrics = (tmp_path / "results" / "ci-small" / "metrics.json").read_text()
    cached, _ = statuses()
    forced, summary = statuses("--force")
    assert first == forced == ["computed"] * 7 and cached == ["cached"] * 7
    after = json.loads((tmp_path / "results" / "ci-small" / "metrics.json").read_text())
    assert after["psnr_db"] == json.loads(metrics)["psnr_db"]
    assert not (tmp_path / "results" / "ci-small" / "figures").exists()
    assert "figures" not in summary


def test_summary_names_the_uniform_fit(tmp_path):
    from moonshine.tables import result_summary

    path = tmp_path / "metrics.json"
    path.write_text('{"psnr_db": 20.5, "pearson_r": 0.25, "uniform_fit": {"psnr_db": 12.345}}')
    assert "PSNR 20.50 dB, r = 0.250 (a uniform map fitted to the data: 12.35 dB)" in \
        result_summary(path)


def test_earthshine_refuses_a_scene_brdf_its_kernel_ignores(tmp_path):
    """The earthshine kernel's Earth is Lambertian: another scene.brdf would be ignored."""
    import yaml

    cfg = yaml.safe_load(CI.read_text())
    cfg["scene"]["brdf"] = {"model": "minnaert", "params": {"k": 0.72}}
    path = tmp_path / "minnaert.yaml"
    path.write_text(yaml.safe_dump(cfg))
    r = run_cli("simulate", path, "--until", "transfer", "--cache-dir", tmp_path / "c",
                cwd=tmp_path)
    line = _one_line_error(r)
    assert "scene.brdf.model: lambert" in line and "minnaert" in line
    assert not (tmp_path / "c").exists()  # refused on load, before any stage


@pytest.mark.parametrize("value, message", [
    ("", "--cache-dir: '' must name a cache directory"),
    ("afile", "--cache-dir: 'afile' is a file, not a cache directory"),
    ("loop1", "--cache-dir: 'loop1' cannot be followed"),
])
@pytest.mark.parametrize("command", ["run", "stages"])
def test_cache_dir_must_be_a_folder(tmp_path, command, value, message):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "loop1").symlink_to("loop2")
    (tmp_path / "loop2").symlink_to("loop1")
    r = run_cli(command, CI, "--cache-dir", value, cwd=tmp_path)
    assert message in _one_line_error(r)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "loop1", "loop2"]


def test_a_refused_default_results_folder_is_not_called_output_dir(tmp_path):
    """Without output.dir the refusal says where the folder came from, and names
    --cache-dir when that is what overlaps it."""
    r = run_cli("run", CI, "--cache-dir", tmp_path / "results" / "ci-small" / "cache",
                cwd=tmp_path)
    line = _one_line_error(r)
    assert ": results folder (output.dir not given): results/ci-small overlaps the cache " \
           "folder" in line and "(--cache-dir)" in line, line
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize("bad, why", [("2010-02-30T00:00:00Z", "day is out of range for month"),
                                      ("2010-13-01T00:00:00Z", "month must be in 1..12"),
                                      ("2010-02-20T25:00:00Z", "hour must be in 0..23")])
def test_an_impossible_date_names_its_field(tmp_path, bad, why):
    path = tmp_path / "bad.yaml"
    path.write_text(CI.read_text().replace("2010-02-20T00:00:00Z", bad))
    assert bad not in CI.read_text() and bad in path.read_text()
    line = _one_line_error(run_cli("validate", path, cwd=tmp_path))
    assert f"time.start: '{bad}' must be an ISO 8601 UTC time" in line and why in line
