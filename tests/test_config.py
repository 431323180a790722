"""Experiment files: the shipped configs load; bad input is one line, exit 2, nothing written."""

import pytest
import yaml

from moonshine import config

from .conftest import ROOT, run_cli

GOOD = {"name": "t", "kind": "earthshine", "observer": {"site": "boston"},
        "time": {"start": "2010-02-20T00:00:00Z", "stop": "2010-02-21T00:00:00Z",
                 "step": "30min"},
        "grid": {"kind": "latlon", "n_lon": 12, "n_lat": 6}}


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_configs_load(path):
    exp = config.load(path)
    assert exp.name == path.stem


@pytest.mark.parametrize("text, seconds", [("30s", 30), ("3min", 180), ("1h", 3600),
                                           ("1day", 86400), ("1.5h", 5400)])
def test_durations(text, seconds):
    assert config.parse_duration(text) == seconds


def test_earth_year_has_175200_steps():
    _, offsets = config.time_offsets(config.load(ROOT / "configs/earth-year.yaml"))
    assert len(offsets) == 365 * 480


def _with(path, edit):
    data = yaml.safe_load(yaml.safe_dump(GOOD))
    edit(data)
    return data


BAD = [
    ("unknown key", lambda d: d.update(colour="red"), "colour"),
    ("wrong type", lambda d: d["grid"].update(n_lon="many"), "grid.n_lon"),
    ("latitude 95", lambda d: d.update(observer={"lat_deg": 95, "lon_deg": 0}),
     "observer.lat_deg"),
    ("negative step", lambda d: d["time"].update(step="-3min"), "time.step"),
    ("psnr high", lambda d: d.update(noise={"psnr_db": "high"}), "noise.psnr_db"),
    ("stop before start", lambda d: d["time"].update(stop="2010-02-19T00:00:00Z"), "time"),
    ("outside DE421", lambda d: d["time"].update(start="1850-01-01T00:00:00Z"), "time.start"),
    ("unknown site", lambda d: d.update(observer={"site": "paris"}), "observer.site"),
    ("unknown prior", lambda d: d.update(reconstruction={"prior": "tv"}),
     "reconstruction.prior"),
    ("marginalize without clouds", lambda d: d.update(reconstruction={"marginalize": {}}),
     "reconstruction.marginalize"),
    ("negative persistence", lambda d: d.update(reconstruction={"marginalize": {
        "persistence_days": -1}}), "reconstruction.marginalize.persistence_days"),
    ("persistence over the memory budget", lambda d: d.update(
        scene={"clouds": {}}, reconstruction={"memory_budget_gb": 1e-6, "marginalize": {
            "persistence_days": 3}}), "reconstruction.marginalize"),
    ("numeric sigma_t over the memory budget", lambda d: d.update(
        scene={"clouds": {}}, reconstruction={"memory_budget_gb": 1e-6, "marginalize": {
            "sigma_t": 0.05}}), "reconstruction.marginalize"),
]


@pytest.mark.parametrize("label, edit, field", BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, label, edit, field):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(yaml.safe_dump(_with(cfg, edit)))
    r = run_cli("simulate", cfg, "--cache-dir", tmp_path / "cache", cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert field in lines[0]
    assert not (tmp_path / "cache").exists() and not (tmp_path / "results").exists()


@pytest.mark.parametrize("content, needle", [("name: [", "YAML"), (None, "no such file")])
def test_unreadable_or_missing_file(tmp_path, content, needle):
    cfg = tmp_path / "x.yaml"
    if content is not None:
        cfg.write_text(content)
    r = run_cli("validate", cfg, cwd=tmp_path)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_validate_accepts_good_file(tmp_path):
    cfg = tmp_path / "good.yaml"
    cfg.write_text(yaml.safe_dump(GOOD))
    r = run_cli("validate", cfg, cwd=tmp_path)
    assert r.returncode == 0 and "ephemeris -> observability" in r.stdout


def test_kind_defaults_for_observability():
    exp = config.Experiment.model_validate({**GOOD, "target": {"body": "mars"}})
    lim = exp.resolved_observability()
    assert (lim.min_target_altitude_deg, lim.max_sun_altitude_deg) == (20.0, -12.0)
    assert lim.max_illuminated_fraction is None
