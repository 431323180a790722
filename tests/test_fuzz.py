"""Config fuzzing: every field of every shipped config, mutated, gets a one-line answer.

Each case mutates one field of a shipped config (wrong type, out of range, NaN, huge,
unicode, empty list, removed, or an extra key) and loads it.  The load either succeeds
(the mutation happened to be valid) or raises :class:`ConfigError` with a one-line
message that names the mutated field; any other exception is a failure.  ``make fuzz``
runs many more cases (``MOONSHINE_FUZZ_CASES``).
"""

import math
import os

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from moonshine import config

from .conftest import ROOT, run_cli

CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))
CASES = int(os.environ.get("MOONSHINE_FUZZ_CASES", "300"))

BAD_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-10**12, 10**12),
    st.floats(allow_nan=True, allow_infinity=True), st.just(math.nan), st.just(1e308),
    st.text(max_size=12), st.just("ünïcødé ☾"), st.just([]), st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


def _paths(data, prefix=()):
    """Every key path of a nested config (dicts and list items)."""
    if isinstance(data, dict):
        for k, v in data.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


def _mutate(data, path, how, value):
    """Apply one mutation; returns the name the error message must contain."""
    parent = data
    for p in path[:-1]:
        parent = parent[p]
    key = path[-1]
    if how == "remove" and isinstance(parent, dict):
        del parent[key]
    elif how == "extra" and isinstance(parent, dict):
        parent["unexpected_key"] = value
        return "unexpected_key"
    else:
        parent[key] = value
    return str(path[0])


def _inputs_absolute(data, folder):
    """Input files named relative to a shipped config, made absolute for its copy elsewhere
    (the loader checks that they exist, relative to the config file's folder)."""
    for section, key in (("observations", "file"), ("time", "times_file")):
        part = data.get(section)
        if isinstance(part, dict) and isinstance(part.get(key), str):
            part[key] = str(folder / part[key])
    truth = (data.get("scene") or {}).get("truth")
    if isinstance(truth, dict) and isinstance(truth.get("file"), str):
        truth["file"] = str(folder / truth["file"])
    return data


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_fuzzed_configs_fail_cleanly(path, tmp_path):
    base = yaml.safe_load(path.read_text())
    paths = list(_paths(base))
    outcomes = {"accepted": 0, "rejected": 0}

    @settings(max_examples=max(20, CASES // len(CONFIGS)), deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.sampled_from(paths), st.sampled_from(["replace", "remove", "extra"]), BAD_VALUES)
    def case(field, how, value):
        data = _inputs_absolute(yaml.safe_load(path.read_text()), path.parent)
        named = _mutate(data, field, how, value)
        f = tmp_path / path.name
        f.write_text(yaml.safe_dump(data, allow_unicode=True))
        try:
            config.load(f)
            outcomes["accepted"] += 1
        except config.ConfigError as e:
            msg = str(e)
            outcomes["rejected"] += 1
            assert "\n" not in msg and msg.startswith(str(f))
            assert named in msg, msg

    case()
    assert outcomes["rejected"] > 0


@pytest.mark.parametrize("value", ["nan", "1e999", "'☾'", "[]", "{}"])
def test_cli_answers_bad_values_with_exit_2(tmp_path, value):
    data = yaml.safe_load((ROOT / "configs/ci-small.yaml").read_text())
    text = yaml.safe_dump(data).replace("psnr_db: 60", f"psnr_db: {value}")
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    r = run_cli("run", cfg, "--cache-dir", tmp_path / "cache", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "noise.psnr_db" in r.stderr
    assert not (tmp_path / "cache").exists() and not (tmp_path / "results").exists()
