"""Experiment files: the shipped configs load; bad input is one line, exit 2, nothing written."""

import json

import pytest
import yaml

from moonshine import config

from .conftest import ROOT, run_cli

GOOD = {"name": "t", "kind": "earthshine", "observer": {"site": "boston"},
        "time": {"start": "2010-02-20T00:00:00Z", "stop": "2010-02-21T00:00:00Z",
                 "step": "30min"},
        "grid": {"kind": "latlon", "n_lon": 12, "n_lat": 6}}


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_configs_load(path, tmp_path):
    exp = config.load(path)
    assert exp.name == path.stem
    # Stage files store the config as JSON, with every default written out; reports
    # validate it again, and a user may load it as an experiment file.
    again = config.Experiment.model_validate(json.loads(exp.canonical_json()))
    assert again.canonical_json() == exp.canonical_json()
    (tmp_path / "configs").mkdir()
    (tmp_path / "data_small").symlink_to(ROOT / "data_small")  # relative input files
    dumped = tmp_path / "configs" / path.name
    dumped.write_text(exp.canonical_json())  # JSON is YAML
    assert config.load(dumped).canonical_json() == exp.canonical_json()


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


def _mars_file(observations=None, **more):
    """An edit making GOOD a Mars experiment fitting a photometry file."""
    return lambda d: d.update(
        kind="planet", target={"body": "mars"},
        observations={"file": "nothere.csv", **(observations or {})},
        scene={"body": "mars", "brdf": {"model": "minnaert"}, "truth": {"uniform": 0.25}},
        **more)


BAD = [
    ("unknown key", lambda d: d.update(colour="red"), "colour"),
    ("wrong type", lambda d: d["grid"].update(n_lon="many"), "grid.n_lon"),
    ("latitude 95", lambda d: d.update(observer={"lat_deg": 95, "lon_deg": 0}),
     "observer.lat_deg"),
    ("negative step", lambda d: d["time"].update(step="-3min"), "time.step"),
    ("psnr high", lambda d: d.update(noise={"psnr_db": "high"}), "noise.psnr_db"),
    ("stop before start", lambda d: d["time"].update(stop="2010-02-19T00:00:00Z"), "time"),
    ("outside DE421", lambda d: d["time"].update(start="1850-01-01T00:00:00Z"), "time.start"),
    ("out of the calendar", lambda d: d["time"].update(start="0001-01-01T00:30:00+01:00"),
     "time.start"),
    ("an offset of 25 h", lambda d: d["time"].update(start="2010-02-20T00:00:00+25:00"),
     "time.start: '2010-02-20T00:00:00+25:00' must be an ISO 8601 UTC time like "
     "2010-01-01T00:00:00Z (its UTC offset must lie between -23:59 and +23:59)"),
    ("a far-side lunar point", lambda d: d.update(target={"sample_points": [
        {"lat_deg": 10, "lon_deg": 20}, {"lat_deg": 10, "lon_deg": 200}]}),
     "has a far-side point: [1] (lat_deg 10, lon_deg 200) lies 158 deg from the Moon's mean "
     "sub-Earth point (0, 0) and never sees the Earth; give points within 103 deg of it"),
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
    ("output.dir without a folder name", lambda d: d.update(output={"dir": "."}),
     "output.dir"),
    ("numeric sigma_t over the memory budget", lambda d: d.update(
        scene={"clouds": {}}, reconstruction={"memory_budget_gb": 1e-6, "marginalize": {
            "sigma_t": 0.05}}), "reconstruction.marginalize"),
    # A name of only dots would make results/<name> the results folder or its parent.
    ("name ..", lambda d: d.update(name=".."), "name: '..' must not be only dots"),
    ("name with a space", lambda d: d.update(name="my run"),
     "name: 'my run' must be letters, digits, '_', '.' or '-' (it names the results folder"),
    ("name .", lambda d: d.update(name="."), "name: '.' must not be only dots"),
    # Sculpture settings that used to pass validate and fail in the run (through the CLI).
    ("sculpture unknown prior", lambda d: d.update(kind="sculpture", sculpture={
        "priors": ["laplace"]}), "sculpture.priors[0]: 'laplace' must be 'gaussian' or 'sparse'"),
    ("sculpture nside 3", lambda d: d.update(kind="sculpture", sculpture={
        "grid": {"nside": 3}}), "sculpture.grid.nside: 3 must be a power of two"),
    # Input files are looked for before the run, relative to the config file's folder.
    ("missing truth file", lambda d: d.update(scene={"truth": {"file": "nothere.png"}}),
     "scene.truth.file: 'nothere.png' does not exist"),
    ("missing photometry file", _mars_file(),
     "observations.file: 'nothere.csv' does not exist"),
    ("photometry file is a folder", _mars_file({"file": "."}),
     "observations.file: '.' is not a file"),
    ("a site name a file cannot match",
     _mars_file({"sites": {"Pic du Midi": {"lat_deg": 42.9, "lon_deg": 0.1}}}),
     "observations.sites: site name 'Pic du Midi' must be new and written in lower case"),
    ("a site that exists already",
     _mars_file({"sites": {"boston": {"lat_deg": 42.9, "lon_deg": 0.1}}}),
     "observations.sites: site name 'boston' must be new"),
    ("a site at latitude 95",
     _mars_file({"sites": {"pic-du-midi": {"lat_deg": 95, "lon_deg": 0.1}}}),
     "observations.sites.pic-du-midi.lat_deg: 95"),
    ("a planet grid too large for its normal matrix", lambda d: d.update(
        kind="planet", target={"body": "mars"}, grid={"kind": "latlon", "n_lon": 360,
                                                      "n_lat": 180},
        scene={"body": "mars", "brdf": {"model": "minnaert"}, "truth": {"uniform": 0.25}}),
     "grid: the planet kind's solve forms the normal matrix, 33.6 GB for 64800 pixels"),
    ("a strength the matrix-free solver cannot keep", lambda d: d.update(
        reconstruction={"strength": 1e-9, "memory_budget_gb": 1e-6}),
     "reconstruction.strength: 1e-09 is below 1e-06, the smallest the matrix-free solver"),
    ("missing times file", lambda d: d.update(time={"times_file": "nothere.csv"}),
     "time.times_file: 'nothere.csv' does not exist"),
    ("realizations of a photometry file", _mars_file(noise={"realizations": 2}),
     "does not apply to observations.file"),
    # Booleans and quoted numbers are not numbers (pydantic alone would read true as 1).
    ("boolean n_lon", lambda d: d["grid"].update(n_lon=True),
     "grid.n_lon: True must be a whole number"),
    ("quoted n_lon", lambda d: d["grid"].update(n_lon="24"),
     "grid.n_lon: '24' must be a whole number, written without quotes"),
    ("boolean seed", lambda d: d.update(noise={"seed": False}),
     "noise.seed: False must be a whole number"),
    ("boolean latitude", lambda d: d.update(observer={"lat_deg": True, "lon_deg": 0}),
     "observer.lat_deg: True must be a number"),
    ("quoted memory budget", lambda d: d.update(reconstruction={"memory_budget_gb": "4"}),
     "reconstruction.memory_budget_gb: '4' must be a number, written without quotes"),
    ("boolean brdf parameter", lambda d: d.update(scene={"brdf": {"model": "minnaert",
                                                                   "params": {"k": True}}}),
     "scene.brdf.params.k"),
    # Settings that used to pass validate and fail (or crash) in the run.
    ("a billion instants", lambda d: d["time"].update(step="0.001s"),
     "time: step 0.001s from 2010-02-20T00:00:00Z to 2010-02-21T00:00:00Z gives 86,400,000 "
     "instants, more than 10,000,000"),
    ("rim over a span", lambda d: d.update(kind="rim", target={"sample_points": {
        "lines": 3, "points": 3, "resolution_arcsec": 0.4}}), "a rim experiment is a single "
     "shot; give time: {at: <UTC>}"),
    ("huge sigma_t", lambda d: d.update(scene={"clouds": {}}, reconstruction={
        "marginalize": {"sigma_t": 1e300}}), "reconstruction.marginalize.sigma_t: 1e+300"),
    ("healpix supersample 3", lambda d: d.update(grid={"kind": "healpix", "nside": 2,
                                                       "supersample": 3}),
     "grid: supersample 3: a healpix grid splits its pixels in four"),
    ("clouds 10 km", lambda d: d.update(scene={"clouds": {"length_km": 10}}),
     "scene.clouds.length_km: 10 must be >= 25"),
    ("clouds on Mars", lambda d: d.update(
        kind="planet", target={"body": "mars"}, scene={
            "body": "mars", "brdf": {"model": "minnaert"}, "truth": {"uniform": 0.25},
            "clouds": {}}), "scene.clouds (nightly clouds over a campaign) is for kind: "
     "earthshine"),
    ("photometry file at one instant", _mars_file(time={"at": "2010-02-20T00:00:00Z"}),
     "with observations.file, give time: {start, stop, step}"),
    ("earthshine of Mars", lambda d: d.update(scene={"body": "mars"}),
     "scene.body mars: the earthshine kind images the Earth"),
    ("the Earth map on Mars", lambda d: d.update(
        kind="planet", target={"body": "mars"}, scene={"brdf": {"model": "minnaert"}}),
     "scene.body earth: the planet kind maps its target, target.body mars"),
    ("a black truth", lambda d: d.update(scene={"truth": {"uniform": 0}}),
     "scene.truth.uniform: 0 must be > 0"),
    ("a planet inside its star", lambda d: d.update(
        kind="planet", target={"body": "earth", "spin": {"period_h": 24},
                               "orbit": {"period_days": 365, "semi_major_axis_au": 1e-9,
                                         "periastron_time": "2010-01-01T00:00:00Z"}}),
     "passes inside its star (radius 0.00465 AU)"),
    # Settings the kind would silently ignore.
    ("a sculpture with a grid", lambda d: d.update(kind="sculpture"),
     "grid: the sculpture kind does not read it (it reads noise, output, sculpture)"),
    ("a sculpture as FITS", lambda d: [d.pop(k) for k in ("observer", "time", "grid")]
     and d.update(kind="sculpture", output={"fits": True}),
     "output.fits: the sculpture kind writes no maps as FITS"),
    ("a HEALPix map as FITS", lambda d: d.update(grid={"kind": "healpix", "nside": 4},
                                                 output={"fits": True}),
     "output.fits: FITS maps are plate-carree, for grid.kind latlon; a healpix map"),
    ("an exoplanet seen from Boyden", lambda d: d.update(
        kind="planet", observer={"site": "boyden"},
        target={"body": "earth", "spin": {"period_h": 24},
                "orbit": {"period_days": 365, "periastron_time": "2010-01-01T00:00:00Z"}}),
     "observer: an exoplanet (target.orbit) is seen from afar"),
    ("a Minnaert Mars in target", lambda d: d.update(
        kind="planet", target={"body": "mars", "brdf": {"model": "minnaert"}},
        scene={"body": "mars", "brdf": {"model": "minnaert"}, "truth": {"uniform": 0.25}}),
     "target.brdf: the planet kind does not read it (the planet's BRDF is scene.brdf"),
    ("a search for a known spin", lambda d: d.update(
        kind="planet", target={"body": "earth", "spin": {
            "period_h": 24, "search": {"period_range_h": [12, 48]}},
            "orbit": {"period_days": 365, "periastron_time": "2010-01-01T00:00:00Z"}}),
     "target.spin.search: a known spin (target.spin.known: true) is not searched for"),
    ("a uniform sampling twice", lambda d: d.update(
        kind="planet", target={"body": "mars", "sampling": [
            {"kind": "uniform", "n": 10}, {"kind": "uniform", "n": 10, "seed": 5}]},
        scene={"body": "mars", "brdf": {"model": "minnaert"}, "truth": {"uniform": 0.25}}),
     "target: sampling[1] repeats sampling[0]"),
    ("Noise for noise", lambda d: d.update(Noise={"psnr_db": 3}),
     "Noise: is not a known key"),
    ("a hyphen for an underscore", lambda d: d.update(reconstruction={"max-iter": 30}),
     "reconstruction.max-iter: 30 is not a known key"),
    ("a sampling twice", lambda d: d.update(
        kind="planet", target={"body": "mars", "sampling": [{"kind": "all"}, {"kind": "all"}]},
        scene={"body": "mars", "brdf": {"model": "minnaert"}, "truth": {"uniform": 0.25}}),
     "target: sampling[1] repeats sampling[0]; give each run once"),
    ("a scene twice", lambda d: d.update(kind="sculpture", sculpture={
        "scenes": ["sphere", "sphere"]}), "sculpture: scenes[1]: sphere is listed twice"),
    ("one site at two longitudes", lambda d: d.update(observer=[
        {"lat_deg": 10, "lon_deg": 0}, {"lat_deg": 10, "lon_deg": 360}]),
     "observer[1]: 10.000,360.000 is listed twice"),
    ("a bad site in a network", lambda d: d.update(observer=[{"site": "boston"},
                                                            {"site": "paris"}]),
     "observer[1].site: 'paris' must be boston, boyden, le-houga, mauna-loa or geocenter; "
     "for another place give lat_deg, lon_deg"),
]


def test_site_names_forgive_case_spaces_and_underscores():
    """As in a photometry file's observatory column; the canonical config (and so every
    cache key) holds the name itself."""
    from moonshine.photometry import OBSERVATORIES

    assert set(config.SITE_NAMES) == set(OBSERVATORIES)  # a photometry file's sites too
    for given, name in (("Boston", "boston"), ("Mauna Loa", "mauna-loa"),
                        ("le_houga", "le-houga")):
        exp = config.Experiment.model_validate({**GOOD, "observer": {"site": given}})
        assert exp.observer.site == name
        assert json.loads(exp.canonical_json())["observer"]["site"] == name


def _assert_refused(tmp_path, cfg, field):
    """The CLI's answer to a bad config: one line naming ``field``, exit 2, nothing written."""
    r = run_cli("simulate", cfg, "--cache-dir", tmp_path / "cache", cwd=tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert field in lines[0], lines[0]
    assert not (tmp_path / "cache").exists() and not (tmp_path / "results").exists()
    return lines[0]


@pytest.mark.parametrize("label, edit, field", BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, label, edit, field):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(yaml.safe_dump(_with(cfg, edit)))
    _assert_refused(tmp_path, cfg, field)


GOOD_TEXT = """name: t
kind: earthshine
observer: {site: boston}
time: {start: "2010-02-20T00:00:00Z", stop: 2010-02-21T00:00:00Z, step: 30min}
grid: {kind: latlon, n_lon: 12, n_lat: 6}
"""


@pytest.mark.parametrize("text, line, key, first", [
    ("noise: {psnr_db: 50}\nnoise: {psnr_db: 40}\n", 7, "noise", 6),
    ("noise:\n  psnr_db: 50\n  psnr_db: 40\n", 8, "psnr_db", 7),
    ("grid: {kind: latlon, n_lon: 24, n_lat: 12}\n", 6, "grid", 5),
    ("noise: {seed: 1, seed: 2}\n", 6, "seed", 6),
])
def test_duplicate_keys_are_refused_with_their_line(tmp_path, text, line, key, first):
    """YAML 1.1 lets the last of two equal keys win silently; the config refuses them."""
    cfg = tmp_path / "dup.yaml"
    cfg.write_text(GOOD_TEXT + text)
    _assert_refused(tmp_path, cfg, f"dup.yaml: line {line}: not valid YAML (duplicate key "
                                   f"{key!r}, first given on line {first}")


@pytest.mark.parametrize("text, section, value", [
    ("reconstruction: {strength: 1e-5}", "reconstruction.strength", 1e-5),
    ("reconstruction: {strength: 1E-5, tol: 5e-3}", "reconstruction.tol", 5e-3),
    ("noise: {psnr_db: 6e1}", "noise.psnr_db", 60.0),
    ("noise: {psnr_db: [2e1, 4.0e1, 6E+1]}", "noise.psnr_db", [20.0, 40.0, 60.0]),
    ("reconstruction: {memory_budget_gb: 1e1}", "reconstruction.memory_budget_gb", 10.0),
    ("observability: {max_illuminated_fraction: 8.5e-1}",
     "observability.max_illuminated_fraction", 0.85),
    ("scene: {clouds: {length_km: 1.5e3, seed: 3}}", "scene.clouds.length_km", 1500.0),
])
def test_scientific_notation_is_a_number(tmp_path, text, section, value):
    """YAML 1.2 floats (``1e-5``, ``6e1``) are numbers, not the strings of YAML 1.1."""
    cfg = tmp_path / "sci.yaml"
    cfg.write_text(GOOD_TEXT + text + "\n")
    exp = config.load(cfg)
    got = exp
    for part in section.split("."):
        got = getattr(got, part)
    assert got == pytest.approx(value) and not isinstance(got, str)
    r = run_cli("validate", cfg, cwd=tmp_path)
    assert r.returncode == 0, r.stderr


def test_yaml_loader_leaves_strings_alone():
    data = config.read_yaml("""
a: 2010-02-20T00:00:00Z
b: 3min
c: auto
d: earth-rim-0.4
e: "1e-5"
f: 1e-5min
g: 315nm
h: -2E+3
i: 1.5
j: 7
""")
    assert data["a"].isoformat() == "2010-02-20T00:00:00+00:00"
    assert [data[k] for k in "bcdefg"] == ["3min", "auto", "earth-rim-0.4", "1e-5", "1e-5min",
                                          "315nm"]
    assert (data["h"], data["i"], data["j"]) == (-2000.0, 1.5, 7)
    assert isinstance(data["j"], int)


@pytest.mark.parametrize("text", ["n_lon: 030", "max_sun_altitude_deg: -8:30", "x: 1:30:00",
                                  "x: 00"])
def test_yaml_1_1_octal_and_base_60_numbers_are_refused(text):
    """YAML 1.1 reads 030 as 24 and -8:30 as -510; YAML 1.2 and a reader do not."""
    with pytest.raises(yaml.YAMLError, match="is not a plain number .*write 30, 0.5 or -8.5"):
        config.read_yaml(text)
    assert config.read_yaml("a: 0\nb: 0.5\nc: 1_000\nd: -0.0") == {"a": 0, "b": 0.5,
                                                                   "c": 1000, "d": -0.0}


def test_merge_keys_may_be_overridden():
    data = config.read_yaml("base: &b {n_lon: 12, n_lat: 6}\ngrid: {<<: *b, n_lon: 24}\n")
    assert data["grid"] == {"n_lon": 24, "n_lat": 6}


def test_input_files_resolve_from_the_config_folder(tmp_path):
    """Relative truth, photometry and times files are found beside the config (as the run
    finds them), whatever the working directory."""
    folder = tmp_path / "exp"
    folder.mkdir()
    from PIL import Image

    Image.new("L", (8, 4), 128).save(folder / "map.png")  # validate reads it onto the grid
    cfg = folder / "t.yaml"
    cfg.write_text(yaml.safe_dump(_with(cfg, lambda d: d.update(
        scene={"truth": {"file": "map.png"}}))))
    assert config.load(cfg).scene.truth.file == "map.png"
    assert run_cli("validate", cfg, cwd=tmp_path).returncode == 0
    cfg.write_text(yaml.safe_dump(_with(cfg, lambda d: d.update(
        scene={"truth": {"file": str(folder / "map.png")}}))))
    assert run_cli("validate", cfg, cwd=tmp_path).returncode == 0
    (tmp_path / "elsewhere.png").write_bytes(b"")
    cfg.write_text(yaml.safe_dump(_with(cfg, lambda d: d.update(
        scene={"truth": {"file": "elsewhere.png"}}))))
    with pytest.raises(config.ConfigError, match="scene.truth.file: 'elsewhere.png' does not "
                                                 "exist .looked for .*exp.elsewhere.png"):
        config.load(cfg)


def test_whole_numbers_may_be_written_as_floats():
    exp = config.Experiment.model_validate({**GOOD, "grid": {"kind": "latlon", "n_lon": 12.0,
                                                            "n_lat": 6}})
    assert exp.grid.n_lon == 12 and isinstance(exp.grid.n_lon, int)
    with pytest.raises(config.ValidationError):
        config.Experiment.model_validate({**GOOD, "grid": {"kind": "latlon", "n_lon": 12.5,
                                                          "n_lat": 6}})


@pytest.mark.parametrize("content, needle", [("name: [", "YAML"), (None, "no such file")])
def test_unreadable_or_missing_file(tmp_path, content, needle):
    cfg = tmp_path / "x.yaml"
    if content is not None:
        cfg.write_text(content)
    r = run_cli("validate", cfg, cwd=tmp_path)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_folder_for_a_config_is_one_line(tmp_path):
    (tmp_path / "cfg").mkdir()
    r = run_cli("validate", tmp_path / "cfg", cwd=tmp_path)
    assert r.returncode == 2 and "Is a directory" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_validate_accepts_good_file(tmp_path):
    cfg = tmp_path / "good.yaml"
    cfg.write_text(yaml.safe_dump(GOOD))
    r = run_cli("validate", cfg, cwd=tmp_path)
    assert r.returncode == 0 and "ephemeris -> observability" in r.stdout


def test_kind_defaults_for_observability():
    exp = config.Experiment.model_validate({
        **GOOD, "kind": "planet", "target": {"body": "mars"},
        "scene": {"body": "mars", "brdf": {"model": "minnaert"}, "truth": {"uniform": 0.25}}})
    lim = exp.resolved_observability()
    assert (lim.min_target_altitude_deg, lim.max_sun_altitude_deg) == (20.0, -12.0)
    assert lim.max_illuminated_fraction is None


def test_mars_defaults_to_minnaert_and_its_band_truth_warns_under_another_brdf():
    """Issue #8: Mars is Minnaert k = 0.72 unless the scene says otherwise; its band truth
    maps are calibrated for that law, which another BRDF is told."""
    import warnings

    def scene(**kw):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            exp = config.Experiment.model_validate({
                **GOOD, "kind": "planet", "target": {"body": "mars"},
                "scene": {"body": "mars", **kw}})
        return exp.scene, [str(w.message) for w in caught]

    from moonshine.brdf import MINNAERT_K_MARS

    assert config.MARS_BRDF["params"]["k"] == MINNAERT_K_MARS
    s, said = scene(bands=["V"])
    assert (s.brdf.model, s.brdf.params) == ("minnaert", {"k": 0.72}) and not said
    _, said = scene(bands=["V"], brdf={"model": "lambert"})
    assert len(said) == 1 and said[0].startswith("scene.brdf: the truth maps of the Mars "
                                                 "bands (V, ...)") and "lambert" in said[0]
    assert not scene(bands=["gray"], brdf={"model": "lambert"})[1]  # a gray map: no scale
    assert not scene(bands=["V"], brdf={"model": "minnaert"})[1]
    assert config.Experiment.model_validate(GOOD).scene.brdf.model == "lambert"  # Earth


def _sculpture_error(section):
    """The one-line message for an experiment with this sculpture section."""
    with pytest.raises(config.ValidationError) as err:
        config.Experiment.model_validate({"name": "s", "kind": "sculpture",
                                          "sculpture": section})
    return config.format_error(err.value, "s.yaml")[0]


def test_sculpture_section_refuses_unknown_fields():
    assert "sculpture.coded.open_fraktion: 0.3 is not a known key" in _sculpture_error(
        {"coded": {"open_fraktion": 0.3}})
    assert "sculpture.scenes[1]: 'mirror'" in _sculpture_error({"scenes": ["sphere", "mirror"]})
    assert config.Sculpture(albedo=0.3).albedo == 0.3


@pytest.mark.parametrize("section, message", [
    ({"priors": ["laplace"]}, "sculpture.priors[0]: 'laplace' must be 'gaussian' or 'sparse'"),
    ({"priors": []}, "sculpture.priors: [] must have at least 1 item"),
    ({"grid": {"nside": 3}}, "sculpture.grid.nside: 3 must be a power of two"),
    ({"grid": {"nside": True}}, "sculpture.grid.nside: True must be a whole number"),
    ({"grid": {"kind": "latlon"}}, "sculpture.grid.kind"),
    ({"sphere": {"camera_nside": 0}}, "sculpture.sphere.camera_nside"),
    ({"complex": {"supersample": 3}}, "sculpture.complex.supersample"),
    ({"coded": {"faces": 4}}, "sculpture.coded.faces: 4 must be one of 1, 2, 6"),
    ({"coded": {"max_zenith_deg": 90}}, "sculpture.coded.max_zenith_deg"),
    ({"coded": {"open_fraction": 0}}, "sculpture.coded.open_fraction"),
    ({"coded": {"open_fraction": 0.0001}}, "sculpture.coded: open_fraction 0.0001 of the "
     "mask's 676 cells opens none: no light reaches the receivers; give at least 0.0015"),
    ({"grid": {"nside": 64}}, "sculpture.grid.nside: 64 must be <= 32"),
    ({"complex": {"n_camera": 1_000_000, "supersample": 64}}, "sculpture: complex: "
     "1,000,000 camera samples x 786,432 light directions (12 (grid.nside x "
     "complex.supersample)^2) are 7.86e+11 rays, above 1e+08"),
    ({"coded": {"mask_height": float("inf")}}, "sculpture.coded.mask_height"),
    ({"coded": {"mask_height": 1e6}}, "sculpture.coded: the coded mask would be 3.46e+06 cells"),
    ({"complex": {"n_balls": -1}}, "sculpture.complex.n_balls"),
    ({"complex": {"radius_range": [0.2]}}, "sculpture.complex.radius_range: [0.2] must be"),
    ({"complex": {"radius_range": [0.6, 0.2]}}, "sculpture.complex.radius_range"),
    ({"pinhole": {"units_per_direction": 0}}, "sculpture.pinhole.units_per_direction"),
    ({"truth": {"sun_radius_deg": float("nan")}}, "sculpture.truth.sun_radius_deg"),
    ({"truth": {"sun_radiance": float("inf")}}, "sculpture.truth.sun_radiance"),
    ({"scenes": []}, "sculpture.scenes"),
    ({"albedo": 0}, "sculpture.albedo"),
    ({"strength": 0}, "sculpture.strength"),
    ({"max_iter": 0}, "sculpture.max_iter"),
    ({"exponent": 3}, "sculpture.exponent"),
    ({"scene_seed": -1}, "sculpture.scene_seed"),
    ({"coded": 5}, "sculpture.coded: 5 must be a mapping"),
    ({"sphere": {"camera_nside": 6}}, "sculpture.sphere.camera_nside: 6 must be a power of two"),
    ({"coded": {"supersample": 3}}, "sculpture.coded.supersample"),
    ({"strength": "big"}, "sculpture.strength: 'big' must be 'auto' or a number in (0, 1e+06]"),
    ({"strength": 1e300}, "sculpture.strength: 1e+300 must be 'auto' or a number in (0, 1e+06]"),
    ({"coded": {"open_fraction": float("nan")}},
     "sculpture.coded.open_fraction: nan must be a finite number"),
    ({"grid": {"nside": float("inf")}}, "sculpture.grid.nside: inf must be a finite whole number"),
    ({"albedo": 0}, "sculpture.albedo: 0 must be >= 0.001"),
    ({"scene_seed": 1e30}, "sculpture.scene_seed: 1e+30 is too large for a whole number"),
    # A number too large for a float is refused, not an OverflowError, and shown short.
    ({"strength": 10**400}, "sculpture.strength: 1000000"),
    # YAML reads the keys 1 and `on` as an int and true.
    ({1: 2}, "sculpture: 1 is not a known key"),
    ({True: 2}, "sculpture: True is not a known key"),
])
def test_sculpture_section_refuses_values_the_run_cannot_use(section, message):
    """Caught on load (so by `moonshine validate`), not by a crash inside the run."""
    text = _sculpture_error(section)
    assert message in text and "\n" not in text
    assert len(text) < 200


@pytest.mark.parametrize("edit, message", [
    ({"reconstruction": {"strength": 10**400}}, "reconstruction.strength: 1000"),
    ({"noise": {"psnr_db": 10**400}}, "noise.psnr_db: 1000"),
    ({"noise": {"psnr_db": [60, 10**400]}}, "noise.psnr_db: [60, 1000"),
    ({"scene": {"clouds": {}}, "reconstruction": {"marginalize": {"sigma_t": 10**400}}},
     "reconstruction.marginalize.sigma_t: 1000"),
    ({"scene": {"brdf": {"model": "hapke", "params": {1: 0.5}}}},
     "scene.brdf.params: 1 is not a known key"),
    ({"grid": {"kind": "healpix", "nside": 3}}, "grid.nside: 3 must be a power of two"),
    ({"observer": {"lat_deg": float("nan"), "lon_deg": 3.0}},
     "observer.lat_deg: nan must be a finite number"),
    # BRDF parameters are checked on load (names and physical ranges), not in the run.
    ({"target": {"brdf": {"model": "hapke", "params": {"w": 5.0}}}},
     "target.brdf: params.w: 5.0 must be from 1e-06 to 1"),
    ({"scene": {"brdf": {"model": "lambert", "params": {"nonsense": 1.0}}}},
     "scene.brdf: params: 'nonsense' is not a parameter of lambert (it takes none)"),
    ({"target": {"brdf": {"model": "lambert"}}}, "target.brdf.model: hapke"),
    ({"target": {"sample_points": {"lines": 2, "points": 3}}}, "is for kind: rim"),
    # Settings the kind would ignore are refused, not silently dropped.
    ({"target": {"body": "mars"}}, "target.body mars: the earthshine kind observes the Moon"),
    ({"target": {"phase_correction": "mallama-hilton-2018"}}, "is for kind: planet"),
    ({"sculpture": {"albedo": 0.3}}, "the sculpture section is for kind: sculpture"),
    ({"grid": {"kind": "latlon", "n_lon": 12, "n_lat": 6, "nside": 4}},
     "grid: nside is for kind: healpix"),
    ({"observer": {"site": "boston", "elevation_m": 100}},
     "observer: elevation_m is for lat_deg/lon_deg"),
    ({"output": {"fits": "n"}}, "output.fits: 'n' must be true or false, written without quotes"),
    ({"output": {"figures": 1}}, "output.figures: 1 must be true or false"),
    ({"output": {"dir": ""}}, "output.dir: '' must end in a folder name"),
    ({"observer": [{"site": "boston"}, {"site": "boyden"}, {"site": "boston"}]},
     "observer[2]: boston is listed twice"),
    ({"noise": {"psnr_db": "60"}}, "noise.psnr_db: '60' must be a number of dB in (0, 200], "
                                   "or a list of them, written without quotes"),
])
def test_odd_numbers_and_keys_get_one_short_line(edit, message):
    with pytest.raises(config.ValidationError) as err:
        config.Experiment.model_validate({**GOOD, **edit})
    text, _ = config.format_error(err.value, "x.yaml")
    assert message in text and "\n" not in text and len(text) < 200, text


def _message(edit):
    with pytest.raises(config.ValidationError) as err:
        config.Experiment.model_validate({**GOOD, **edit})
    return config.format_error(err.value, "x.yaml")[0]


@pytest.mark.parametrize("edit, message", [
    # The section's keys, and the nearest one, are named; through a union branch too.
    ({"observabilty": {}}, "observabilty: is not a known key (did you mean observability? "
                           "allowed: grid, kind, name, noise, observability, observations, "
                           "observer, output, plan, reconstruction, scene, sculpture, target, "
                           "time)"),
    ({"observer": {"site": "boston", "latitude_deg": 42}},
     "observer.latitude_deg: 42 is not a known key (did you mean lat_deg? allowed: "
     "elevation_m, lat_deg, lon_deg, site)"),
    ({"noise": {"psnrdb": 60}}, "noise.psnrdb: 60 is not a known key (did you mean psnr_db?"),
    ({"noise": {1: 60}}, "noise: 1 is not a known key (allowed: psnr_db, realizations, seed)"),
])
def test_unknown_keys_name_the_keys_allowed(edit, message):
    assert message in _message(edit)


def test_every_wrong_field_is_named_not_counted():
    # The observer's other union branch (a list of sites) is not a second mistake.
    text = _message({"observer": {"site": "bostn"}, "noise": {"psnrdb": 60}, "colour": 1})
    assert text.startswith("x.yaml: observer.site: 'bostn' must be"), text
    assert text.endswith("(also wrong: noise.psnrdb, colour)"), text


def test_a_time_outside_the_ephemeris_is_shown_as_written():
    text = _message({"time": {**GOOD["time"], "start": "2050-06-01T00:00:00Z"}})
    assert ("time.start: '2050-06-01T00:00:00Z' is outside 1900-01-01 to 2050-01-01, the "
            "whole years of the DE421 ephemeris (1899-07-29 to 2053-10-09)") in text, text


def test_sculpture_section_stores_whole_numbers_as_ints():
    cfg = config.Sculpture.model_validate(
        {"grid": {"nside": 2.0}, "coded": {"faces": 2.0}, "strength": 1e-3}).model_dump()
    assert cfg["grid"] == {"kind": "healpix", "nside": 2}
    assert isinstance(cfg["grid"]["nside"], int) and isinstance(cfg["coded"]["faces"], int)
    assert cfg["strength"] == 1e-3


def test_times_file_is_read_in_order(tmp_path):
    cfg = {**GOOD, "time": {"times_file": "times.csv"}}
    (tmp_path / "exp.yaml").write_text(yaml.safe_dump(cfg))
    times = tmp_path / "times.csv"
    times.write_text("\ufeffutc,note\n2010-02-20T01:00:00Z,a  # first\n\n"
                     "2010-02-20T01:03:00Z\n2010-02-21T02:00:00Z\n", encoding="utf-8")
    epoch, seconds = config.time_offsets(config.load(tmp_path / "exp.yaml"))
    assert epoch.isoformat() == "2010-02-20T01:00:00+00:00"
    assert seconds.tolist() == [0.0, 180.0, 90000.0]
    times.write_text("utc\n2010-02-20T01:03:00Z\n2010-02-20T01:00:00Z\n")
    with pytest.raises(config.ConfigError, match=r"times.csv:3: .* not after the time on "
                                                 r"line 2; list the times in increasing"):
        config.time_offsets(config.load(tmp_path / "exp.yaml"))


def test_a_site_is_refused_beside_a_photometry_file(tmp_path):
    """Each row names its observatory: an observer would be silently ignored."""
    import shutil

    shutil.copy(ROOT / "data_small" / "photometry-example.csv", tmp_path / "p.csv")
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(yaml.safe_dump({**GOOD, "kind": "planet", "observer": {"site": "boyden"},
                                   "target": {"body": "mars"},
                                   "observations": {"file": "p.csv"},
                                   "scene": {"body": "mars", "brdf": {"model": "minnaert"},
                                             "truth": {"uniform": 0.25}}}))
    line = _assert_refused(tmp_path, cfg, "observer: each row of observations.file")
    assert line.endswith("remove observer")


def test_a_times_file_that_is_not_text_is_refused_on_load(tmp_path):
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(yaml.safe_dump({**GOOD, "time": {"times_file": "times.bin"}}))
    (tmp_path / "times.bin").write_bytes(b"\xff\xfe\x00\x81 not text")
    line = _assert_refused(tmp_path, cfg, "time.times_file")
    assert "times.bin: cannot read" in line and "UTC times, one per line" in line


def test_brdf_parameter_table_matches_the_models():
    """The ranges checked on load name exactly the parameters moonshine.brdf takes, and
    its literature defaults lie inside them."""
    from moonshine import brdf

    hapke = config.BRDF_PARAMS["hapke"]
    assert set(hapke) == set(brdf.HAPKE_MOON)
    assert all(lo <= brdf.HAPKE_MOON[k] <= hi for k, (lo, hi) in hapke.items())
    lo, hi = config.BRDF_PARAMS["minnaert"]["k"]
    assert lo <= brdf.MINNAERT_K_MARS <= hi and lo < 1.0 <= hi  # k = 1 is Lambert


def test_a_matrix_free_solve_larger_than_the_machine_is_refused(monkeypatch):
    """The rank-400 preconditioner of 1440 x 720 pixels, five 8-byte copies of 1,036,800 x
    400 (16.6 GB), on a machine of 8 GB; 360 x 180 (1.04 GB) runs."""
    monkeypatch.setattr(config, "_physical_memory_bytes", lambda: 8e9)
    message = _message({"grid": {"kind": "latlon", "n_lon": 1440, "n_lat": 720}})
    assert message.endswith("grid: the matrix-free solve of 1036800 pixels needs about 16.6 GB "
                            "(its rank-400 preconditioner), more than this machine's 8 GB; "
                            "use a coarser grid"), message
    config.Experiment.model_validate({**GOOD, "grid": {"kind": "latlon", "n_lon": 360,
                                                       "n_lat": 180}})


def test_cloud_and_star_defaults_are_the_physics_modules_own():
    """The config's defaults are those of the modules that use them (written in config so
    that reading a file does not import scipy): the cloud model's, and the Sun's radius."""
    from moonshine import clouds, constants

    c = config.Clouds()
    assert (c.mean_cover, c.lifetime_days, c.albedo, c.length_km, c.softness) == (
        clouds.MEAN_COVER, clouds.LIFETIME_DAYS, clouds.CLOUD_ALBEDO, clouds.LENGTH_KM,
        clouds.SOFTNESS)
    assert config.SUN_RADIUS_AU == pytest.approx(constants.SUN_RADIUS_KM / constants.AU_KM,
                                                 rel=1e-12)
