"""Markdown tables and one-line headlines of finished experiments, from their
``results/<name>/metrics.json``."""

import json
from pathlib import Path

COLUMNS = (("experiment", None), ("observations", "n_observations"),
           ("nights", "n_nights"), ("pixels seen / scored", "n_pixels_seen n_pixels_scored"),
           ("PSNR scored (dB)", "psnr_db"), ("r scored", "pearson_r"),
           ("SSIM scored", "ssim"), ("PSNR uniform fit (dB)", "uniform_fit.psnr_db"),
           ("PSNR all (dB)", "all_pixels.psnr_db"),
           ("r all", "all_pixels.pearson_r"))


class TableError(ValueError):
    """A results folder whose ``metrics.json`` is missing, unreadable or not metrics."""


def read_metrics(results_dir):
    """The JSON object in ``<results_dir>/metrics.json``; :class:`TableError` naming the
    file otherwise."""
    path = Path(results_dir) / "metrics.json"
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise TableError(f"{path}: no such file (is {results_dir} a finished run's results "
                         "folder?)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise TableError(f"{path}: cannot read it ({getattr(e, 'strerror', None) or e})") \
            from None
    try:
        m = json.loads(text)
    except ValueError as e:
        raise TableError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise TableError(f"{path}: nested too deeply to be metrics") from None
    if not isinstance(m, dict):
        kind = {list: "an array", str: "a string", bool: "a boolean", int: "a number",
                float: "a number", type(None): "null"}.get(type(m), type(m).__name__)
        raise TableError(f"{path}: {kind}, not a JSON object of metrics ({{...}})")
    return m


#: Fields of ``runs`` that name a run; every other field the tables show is a number.
TEXT_FIELDS = frozenset({"variant", "sampling", "scene", "prior"})


def _is_number(v):
    return isinstance(v, int | float) and not isinstance(v, bool)


def _get(m, dotted):
    """The value at a dotted key, or None."""
    for part in dotted.split("."):
        m = m.get(part) if isinstance(m, dict) else None
    return m


def _cell(m, key, path):
    """The formatted value at ``key`` (keys joined by spaces give ``"a / b"``);
    :class:`TableError` naming the field if its value has the wrong type, since a
    hand-edited file would otherwise print as if it were a score."""
    if " " in key:
        values = [_get(m, k) for k in key.split()]
        return "" if all(v is None for v in values) else \
            " / ".join(_cell(m, k, path) for k in key.split())
    v = _get(m, key)
    if key in TEXT_FIELDS:
        ok, allowed = v is None or isinstance(v, str), "a string"
    else:  # a count may be given per part, e.g. the sculpture's observations per scene
        ok = v is None or _is_number(v) or (
            isinstance(v, dict) and all(_is_number(x) for x in v.values()))
        allowed = "a number (or an object of numbers)"
    if not ok:
        raise TableError(f"{path}: {key} is {json.dumps(v)}, must be {allowed}")
    return _fmt(v, count=key.startswith("n_"))


def _fmt(v, count=False):
    """A score to 3 decimals (2 from 10 on); a count (``count``) as given, a mean over
    repeats to its significant digits (1970.5, not 1970.50)."""
    if isinstance(v, float) and count:
        return f"{v:.6g}"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 10 else f"{v:.2f}"
    if isinstance(v, dict):  # per part, e.g. the sculpture's observations per scene
        return ", ".join(f"{k} {_fmt(x, count)}" for k, x in v.items())
    return "" if v is None else str(v)


def results_table(results_dirs):
    """One row per results folder: counts and the reconstruction's scores.

    "scored" covers the pixels the data see well (coverage above 1e-3 of its maximum;
    "seen": above 0); "all" scores the whole map, the fair comparison between
    experiments; "uniform fit" scores the uniform map fitted to the same data (scored
    pixels), what a reconstruction must beat to have found any structure.
    """
    lines = ["| " + " | ".join(c for c, _ in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for d in results_dirs:
        m = read_metrics(d)
        if all(_get(m, k) is None for _, c in COLUMNS[1:] for k in c.split()):
            hint = "; its runs: moonshine table --runs" if "runs" in m else ""
            raise TableError(f"{Path(d) / 'metrics.json'}: has none of the table's fields ("
                             + ", ".join(k.replace(" ", ", ") for _, k in COLUMNS[1:])
                             + f"){hint}")
        path = Path(d) / "metrics.json"
        cells = [Path(d).name] + [_cell(m, k, path) for _, k in COLUMNS[1:]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def runs_table(results_dir, keys=("variant", "sampling", "n", "noise_psnr_db", "scene",
                                  "prior")):
    """One row per entry of ``runs``: its distinguishing parameters and scores."""
    m = read_metrics(results_dir)
    path = Path(results_dir) / "metrics.json"
    runs = m.get("runs", [m])
    if not isinstance(runs, list) or not all(isinstance(r, dict) for r in runs):
        raise TableError(f"{path}: runs must be a list of objects ({{...}}, one per run)")
    runs = [r for r in runs if "psnr_db" in r]
    if not runs:
        raise TableError(f"{path}: no run with a psnr_db (neither in runs nor at the top "
                         "level)")
    present = [k for k in keys if any(k in r for r in runs)] + ["psnr_db", "pearson_r"]
    present += [k for k in ("ssim", "mean_posterior_std") if any(k in r for r in runs)]
    present += [k for k in ("std_calibration.within_1_std", "std_calibration.within_2_std",
                            "std_calibration.rms_z")
                if any(_get(r, k) is not None for r in runs)]
    head = [k.rpartition(".")[2] for k in present]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in runs:
        lines.append("| " + " | ".join(_cell(r, k, path) for k in present) + " |")
    return "\n".join(lines) + "\n"


def result_summary(path):
    """The one-line headline of a finished experiment (``moonshine run``'s last line),
    from its ``metrics.json`` at ``path``."""

    def num(v, fmt):  # a score is null where it is undefined (e.g. a constant map)
        return "undefined" if v is None else format(v, fmt)

    m = json.loads(Path(path).read_text())
    head = f"{Path(path).parent}: "
    if "psnr_db" in m and "pearson_r" in m:
        head += f"PSNR {num(m['psnr_db'], '.2f')} dB, r = {num(m['pearson_r'], '.3f')}"
        head += _band_means(m, Path(path).parent / "reconstruction.h5")
        if "n_pixels_scored" in m:
            # means over realizations may be fractional
            head += (f" over the {m['n_pixels_scored']:g} pixels scored ({m['n_pixels_seen']:g} "
                     f"of {m['n_pixels']} seen)")
        if "uniform_fit" in m:
            head += (" (a uniform map fitted to the data: "
                     f"{num(m['uniform_fit']['psnr_db'], '.2f')} dB)")
    if "headline_run" in m:
        head += f" for {m['headline_run']}"
    n_suspect = m.get("photometry", {}).get("n_suspect")
    if n_suspect:
        head += f"; {n_suspect} suspect measurement(s) in photometry.suspect_rows"
    runs = len(m.get("runs", []))
    figures = Path(path).parent / "figures"
    return head + (f"; {runs} runs in metrics.json" if runs else "") + (
        f"; figures in {figures}" if figures.is_dir() else "")


def _band_means(metrics, h5_path):
    """`` (r the mean of N bands', a to b)`` for a result of several bands; else ``''``.
    The bands are those of ``reconstruction.h5``; the per-band r, ``metrics['bands']``."""
    import h5py

    try:
        with h5py.File(h5_path, "r") as f:
            n = len(f.attrs["bands"])
    except (OSError, KeyError):
        return ""
    if n < 2:
        return ""
    per_band = metrics.get("bands") if isinstance(metrics.get("bands"), dict) else {}
    r = [b["pearson_r"] for b in per_band.values()
         if isinstance(b, dict) and b.get("pearson_r") is not None]
    return f" (r the mean of {n} bands'" + (f", {min(r):.3f} to {max(r):.3f})" if r else ")")
