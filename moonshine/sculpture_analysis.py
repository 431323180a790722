"""Sculpture design experiment (paper Sec. 2, Fig. 1): spectra and reconstructions vs noise.

For each scene of :mod:`moonshine.transport.sculpture` this measures how well its transfer
matrix ``A`` (camera pixels x lighting directions) codes the lighting:

- the singular-value spectrum, the fraction of its energy (sum of squared singular values)
  in the first 9 (about 99% for a convex Lambertian object: Ramamoorthi & Hanrahan 2001;
  Basri & Jacobs 2003), the effective rank (singular values above ``1e-3`` of the largest)
  and the condition number;
- the light gathered per pixel, the mean row sum of ``A`` (the pixel's radiance under
  uniform unit lighting): what pinholes pay in SNR;
- reconstructions of a synthetic sky at several noise levels with the Gaussian and the
  sparse derivative priors of :mod:`moonshine.inference`.

Noise. DESIGN.md sets ``sigma = max(y) / 10**(psnr_db / 20)``. Applied per scene that would
hide the point of the comparison: a pinhole gathers ~``sin^2(beta)`` of the light of an open
surface, and a per-scene PSNR would raise its sensor's sensitivity to compensate. Here, by
default (``noise_reference: sphere``), one absolute noise level is shared by all scenes: the
``sigma`` that gives the stated PSNR on the convex sphere's image under the same lighting
(the same sensor and exposure looking at every scene). ``noise_reference: self`` restores the
per-scene convention. Each reconstruction run also reports ``snr_db``, the PSNR of its own
image at that ``sigma``.
"""

import time
import warnings
from pathlib import Path

import numpy as np

from moonshine.config import Sculpture
from moonshine.grids import coarsen, make_grid, unit_vectors
from moonshine.inference import accumulate, gaussian_posterior, gaussian_precision, row_chunks
from moonshine.inference import sparse_map as _sparse_map
from moonshine.metrics import pearson_r, psnr_db, realization_entry, ssim
from moonshine.transport import SCULPTURE_SCENES
from moonshine.transport import sculpture as sc

#: Scores whose spread over noise realizations is reported.
SPREAD_KEYS = ("psnr_db", "pearson_r", "ssim")

# --- spectra ---------------------------------------------------------------------------


def singular_values(A):
    """Singular values of ``A``, descending."""
    return np.linalg.svd(np.asarray(A, float), compute_uv=False)


def energy_fraction(s, k=9):
    """Fraction of ``sum s**2`` in the ``k`` largest singular values."""
    s2 = np.sort(np.asarray(s, float))[::-1] ** 2
    return float(s2[:k].sum() / s2.sum())


def effective_rank(s, rtol=1e-3):
    """Number of singular values above ``rtol`` times the largest."""
    s = np.asarray(s, float)
    return int(np.sum(s > rtol * s.max()))


def condition_number(s, n_light=None):
    """``s_max / s_min`` over ``n_light`` values (missing ones count as 0), capped at 1/eps.

    The cap keeps the number finite (JSON) where ``A`` is singular to working precision.
    """
    s = np.asarray(s, float)
    smin = s.min() if n_light is None or len(s) >= n_light else 0.0
    return float(s.max() / max(smin, s.max() * np.finfo(float).eps))


def light_per_pixel(A):
    """Mean row sum of ``A``: a camera pixel's radiance under uniform unit incident
    radiance, a ratio of radiances (the albedo for a bare Lambertian surface, which sees
    the whole sky)."""
    return float(np.asarray(A).sum(axis=1).mean())


def spectrum_metrics(scene):
    """Spectral metrics of one :class:`~moonshine.transport.sculpture.Scene`."""
    s = singular_values(scene.A)
    return s, {
        "scene": scene.name,
        "n_camera": int(scene.A.shape[0]),
        "n_light": int(scene.A.shape[1]),
        "energy_first9": energy_fraction(s, 9),
        "effective_rank": effective_rank(s),
        "condition_number": condition_number(s, scene.A.shape[1]),
        "light_per_pixel": light_per_pixel(scene.A),
    }


# --- the test lighting -----------------------------------------------------------------


def sky_lighting(grid, sun_lat_deg=35.0, sun_lon_deg=40.0, sun_radius_deg=8.0,
                 sun_radiance=3.0, supersample=4):
    """Synthetic environment map (radiance, arbitrary units), z up, averaged over each pixel.

    Sky brightening from 0.35 at the zenith to 0.8 at the horizon; a sun disk; two dark
    buildings on the horizon; ground of alternating fields (0.25 / 0.1) in azimuth. Sharp
    edges (sun, skyline, fields) and smooth parts, so both priors have work to do.
    """
    fine, parent = grid.supersampled(supersample)
    w, lon = fine.normals, np.degrees(fine.lon_rad)
    z = w[:, 2]
    val = np.where(z >= 0, 0.35 + 0.45 * (1 - z), np.where(np.sin(np.radians(3 * lon)) > 0,
                                                             0.25, 0.1))
    elev = np.degrees(np.arcsin(np.clip(z, -1, 1)))
    building = ((lon > -150) & (lon < -105) & (elev < 20)) | ((lon > -70) & (lon < -50)
                                                               & (elev < 35))
    val = np.where((z >= 0) & building, 0.15, val)
    sun = unit_vectors(np.radians(sun_lat_deg), np.radians(sun_lon_deg))
    val = np.where(w @ sun > np.cos(np.radians(sun_radius_deg)), sun_radiance, val)
    return coarsen(val * fine.solid_angle, parent, grid.n_pix) / grid.solid_angle


# --- the experiment --------------------------------------------------------------------


def build_scenes(cfg, grid):
    """The scenes named in ``cfg['scenes']`` (dict name -> Scene), with seconds per build."""
    albedo, seed = float(cfg["albedo"]), int(cfg["scene_seed"])
    makers = {
        "sphere": lambda p: sc.sphere_scene(grid, p["camera_nside"], albedo, p["supersample"]),
        "pinhole": lambda p: sc.pinhole_scene(grid, p["radius_deg"], p["units_per_direction"],
                                              albedo),
        "coded": lambda p: sc.coded_scene(grid, p["receivers_per_side"], p["mask_height"],
                                          p["max_zenith_deg"], p["open_fraction"], p["faces"],
                                          albedo, p["supersample"], seed),
        "complex": lambda p: sc.complex_scene(grid, p["n_balls"], tuple(p["radius_range"]),
                                              p["embed"], p["n_camera"], albedo,
                                              p["supersample"], seed),
    }
    scenes, seconds = {}, {}
    for name in cfg["scenes"]:
        t0 = time.perf_counter()
        scenes[name] = makers[name](cfg[name])
        seconds[name] = time.perf_counter() - t0
    return scenes, seconds


def reconstruct(A, y, sigma, D, w, priors=("gaussian", "sparse"), strength="auto",
                exponent=0.8, max_iter=40):
    """Reconstructions ``{prior: (x_hat, info)}`` from one image ``y`` with white noise
    ``sigma``, and the Gaussian posterior std (the sparse MAP's too, as in
    :func:`moonshine.stages.solve`: its posterior has no closed form)."""
    ne = accumulate(row_chunks(A), y, sigma)
    g = gaussian_posterior(ne, gaussian_precision(D, w), strength)
    out = {"gaussian": (g.mean[0], {"strength": g.strength})}
    if "sparse" in priors:
        s = _sparse_map(ne, D, w, strength, p=exponent, gaussian=g, tol=1e-4,
                        max_iter=max_iter, auto_rule="matched")
        out["sparse"] = (s.x[0], {"strength": float(s.strength[0]),
                                  "iterations": int(s.iterations[0])})
    return {k: v for k, v in out.items() if k in priors}, g.std[0]


def evaluate(section, psnr_db_list, seed, realizations=1):
    """Run the experiment; returns ``(metrics, arrays)`` (see :func:`run` for ``metrics``).

    ``arrays``: ``x_true`` (n_light,), ``spectra`` {scene: s}, ``x_hat`` and ``x_std``
    {(scene, psnr, prior): map}, ``coverage`` {scene: column sums of A}, ``scenes``
    {name: Scene}, ``grid``.
    """
    t_start = time.perf_counter()
    cfg = Sculpture.model_validate(section or {}).model_dump(mode="json")
    grid = make_grid(**cfg["grid"])
    scenes, build_s = build_scenes(cfg, grid)
    x_true = sky_lighting(grid, **cfg["truth"])
    D, w = grid.differences()

    runs, recon, spectra = [], [], {}
    for name, scene in scenes.items():
        s, m = spectrum_metrics(scene)
        spectra[name] = s
        m["seconds"] = build_s[name]
        runs.append(m)

    clean = {name: scene.A @ x_true for name, scene in scenes.items()}
    if cfg["noise_reference"] == "sphere":
        ref = clean["sphere"] if "sphere" in clean else sc.sphere_scene(
            grid, cfg["sphere"]["camera_nside"], float(cfg["albedo"]),
            cfg["sphere"]["supersample"]).A @ x_true
        peak = {name: float(ref.max()) for name in scenes}
    else:
        peak = {name: float(y.max()) for name, y in clean.items()}

    x_hat, x_std = {}, {}
    # Light each direction sends into the camera (column sums of A): zero is never seen.
    coverage = {name: np.abs(np.asarray(scene.A)).sum(axis=0) for name, scene in scenes.items()}
    for name in scenes:
        # The scene's place in SCULPTURE_SCENES, not in the config's list: leaving a scene
        # out does not redraw the others' noise.
        k = SCULPTURE_SCENES.index(name)
        for m, level in enumerate(psnr_db_list):
            sigma = peak[name] / 10 ** (float(level) / 20)
            per, said = {}, {}  # prior -> one entry per repeat; warning -> repeats
            for j in range(realizations):
                # Repeat 0 is the single-realization experiment's draw.
                rng = np.random.default_rng([int(seed), k, m] + ([j] if j else []))
                y = clean[name] + sigma * rng.standard_normal(clean[name].shape)
                t0 = time.perf_counter()
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    sols, std = reconstruct(scenes[name].A, y, sigma, D, w, cfg["priors"],
                                            cfg["strength"], cfg["exponent"], cfg["max_iter"])
                for c in dict.fromkeys(str(c.message) for c in caught):
                    said[c] = said.get(c, 0) + 1
                dt = (time.perf_counter() - t0) / len(sols)
                for prior, (xh, info) in sols.items():
                    if j == 0:  # the maps kept are repeat 0's
                        x_hat[(name, float(level), prior)] = xh
                        x_std[(name, float(level), prior)] = std
                    per.setdefault(prior, []).append({
                        "scene": name, "noise_psnr_db": float(level), "prior": prior,
                        "psnr_db": psnr_db(xh, x_true, peak=np.max(x_true)),
                        "pearson_r": pearson_r(xh, x_true),
                        "ssim": ssim(xh, x_true, grid, data_range=float(np.max(x_true))),
                        "n_pixels_seen": int(np.count_nonzero(coverage[name])),
                        "n_pixels_scored": int(grid.n_pix),  # every direction, seen or not
                        "snr_db": float(20 * np.log10(clean[name].max() / sigma)),
                        "sigma": float(sigma), **info, "seconds": dt,
                    })
            for c, n in said.items():  # once, saying which run
                warnings.warn(f"sculpture {name} at {float(level):g} dB: {c}"
                              + (f" (in {n} of {realizations} noise draws)"
                                 if realizations > 1 else ""), stacklevel=2)
            for entries in per.values():
                if realizations == 1:
                    recon.append(entries[0])
                    continue
                recon.append(realization_entry(entries, SPREAD_KEYS))
    metrics = {
        "runs": runs + recon,
        "noise_reference": cfg["noise_reference"],
        "n_pixels": int(grid.n_pix),
        "n_observations": {n: int(s.A.shape[0]) for n, s in scenes.items()},
        "settings": cfg,
    }
    if recon:  # the top-level scores (moonshine table) are the first reconstruction's
        first = recon[0]
        for key in ("psnr_db", "pearson_r", "ssim", "n_pixels_seen", "n_pixels_scored"):
            metrics[key] = first[key]
        metrics["headline_run"] = (f"{first['scene']}, {first['noise_psnr_db']:g} dB, "
                                   f"{first['prior']} prior"
                                   + (f", the mean of {realizations} realizations"
                                      if realizations > 1 else "")
                                   + f": the first of {len(recon)} reconstructions (all in "
                                   "figures/sculpture_table.md)")
    if realizations > 1:
        metrics["realizations"] = realizations
        metrics["realization_rule"] = (
            "repeat j >= 1 draws the noise of scene k (its place in sphere, pinhole, coded, "
            "complex) at level m from "
            "default_rng([noise.seed, k, m, j]), repeat 0 from default_rng([noise.seed, k, "
            "m]); metrics are means over the repeats, spread: sample std, standard error "
            "of the mean, extremes; maps and figures are of repeat 0")
    metrics["seconds"] = time.perf_counter() - t_start
    arrays = {"x_true": x_true, "spectra": spectra, "x_hat": x_hat, "x_std": x_std,
              "coverage": coverage, "scenes": scenes, "grid": grid}
    return metrics, arrays


def write_reconstructions(path, arrays, config_json):
    """``reconstruction.h5``: ``x_hat``, ``x_std`` and ``coverage`` (reconstructions x
    lighting directions, in the order of the reconstruction entries of ``metrics['runs']``,
    named in the attribute ``runs``), ``x_true`` and the experiment's ``config``."""
    import json

    import h5py

    keys = list(arrays["x_hat"])
    with h5py.File(path, "w") as f:
        f["x_hat"] = np.stack([arrays["x_hat"][k] for k in keys])
        f["x_std"] = np.stack([arrays["x_std"][k] for k in keys])
        f["coverage"] = np.stack([arrays["coverage"][k[0]] for k in keys])
        f["x_true"] = arrays["x_true"]
        f.attrs["runs"] = json.dumps([{"scene": k[0], "noise_psnr_db": k[1], "prior": k[2]}
                                      for k in keys])
        f.attrs["config"] = config_json


def run(section, psnr_db_list, seed, figures_dir=None, results_dir=None, config_json="{}",
        realizations=1):
    """Sculpture experiment: returns a JSON-ready metrics dict, writes figures if asked.

    ``section``: a :class:`moonshine.config.Sculpture` or a mapping of its fields (missing
    fields take its defaults);
    ``psnr_db_list``: noise levels, dB (``sigma = max(y_ref) / 10**(psnr/20)``, ``y_ref`` the
    sphere's image unless ``noise_reference: self``); ``seed``: the noise seed (the scenes'
    own randomness is ``scene_seed``); ``figures_dir``: where ``sculpture.png``,
    ``sculpture_maps.png`` and ``sculpture_table.md`` go (None: no figures).

    ``metrics['runs']``: one entry per scene (``scene``, ``energy_first9``,
    ``effective_rank``, ``condition_number``, ``light_per_pixel``, ...), then one per
    (scene, noise level, prior) (``noise_psnr_db``, ``prior``, ``psnr_db``,
    ``pearson_r`` and ``ssim`` of the reconstruction, ``n_pixels_seen`` the lighting
    directions that reach the camera, ``snr_db`` of the scene's own image).
    ``results_dir``: where ``reconstruction.h5`` goes, with ``config_json`` the
    experiment's canonical config (:func:`write_reconstructions`; None: not written).
    ``realizations``: noise draws per (scene, level); the reconstruction entries are then
    means over them, with ``spread`` and ``per_realization`` (the maps: the first draw's).
    """
    metrics, arrays = evaluate(section, list(psnr_db_list), seed, realizations)
    if results_dir is not None:
        write_reconstructions(Path(results_dir) / "reconstruction.h5", arrays, config_json)
    if figures_dir is not None:
        figures_dir = Path(figures_dir)
        figures_dir.mkdir(parents=True, exist_ok=True)
        figure(metrics, arrays, figures_dir / "sculpture.png")
        maps_figure(metrics, arrays, figures_dir / "sculpture_maps.png")
        (figures_dir / "sculpture_table.md").write_text(table(metrics))
    return metrics


def table(metrics):
    """Markdown table: one row per scene, spectra then reconstruction PSNR per noise level."""
    spec = [r for r in metrics["runs"] if "energy_first9" in r]
    rec = [r for r in metrics["runs"] if "noise_psnr_db" in r]
    levels = sorted({r["noise_psnr_db"] for r in rec})
    priors = list(dict.fromkeys(r["prior"] for r in rec))
    head = ["scene", "camera px", "energy first 9", "eff. rank", "cond.", "light/px"]
    head += [f"{p[:5]} @{lv:g} dB" for lv in levels for p in priors]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in spec:
        cells = [r["scene"], str(r["n_camera"]), f"{r['energy_first9']:.4f}",
                 f"{r['effective_rank']}/{r['n_light']}",
                 # at 1/eps the smallest singular value is rounding: no finite condition
                 f"{r['condition_number']:.3g}" if r["condition_number"] < 1e15 else "singular",
                 f"{r['light_per_pixel']:.3g}"]
        for lv in levels:
            for p in priors:
                v = [q for q in rec if (q["scene"], q["noise_psnr_db"], q["prior"])
                     == (r["scene"], lv, p)]
                sem = v[0].get("spread", {}).get("psnr_db", {}).get("sem") if v else None
                cells.append("" if not v else f"{v[0]['psnr_db']:.1f}"
                             + (f" +- {sem:.1f}" if sem is not None else ""))
        lines.append("| " + " | ".join(cells) + " |")
    k = metrics.get("realizations", 1)
    note = (f"\nNoise reference: {metrics['noise_reference']} (sigma = max(y_ref)/10^(psnr/20));"
            " reconstruction PSNR in dB against the true lighting"
            + (f", the mean over {k} noise draws +- its standard error" if k > 1 else "")
            + ".\n")
    return "\n".join(lines) + "\n" + note


# --- figures ---------------------------------------------------------------------------

COLORS = {"sphere": "tab:gray", "pinhole": "tab:red", "coded": "tab:blue",
          "complex": "tab:green"}
BLUE = "#3b6fb6"  # the paper's "scene geometry (blue)"


def _ray(ax, start, end, **kw):
    ax.annotate("", xy=end, xytext=start,
                arrowprops={"arrowstyle": "->", "color": "goldenrod", "lw": 1.2, **kw})


def _draw_sphere(ax, scene):
    from matplotlib.patches import Circle

    ax.add_patch(Circle((0, 0), 1, color=BLUE))
    for a in np.radians([30, 75, 120, 160, 200]):
        d = np.array([np.cos(a), np.sin(a)])
        _ray(ax, 2.2 * d, 1.05 * d)
    ax.set_xlim(-2.4, 2.4), ax.set_ylim(-2.4, 2.4)
    ax.set_title("convex Lambertian sphere", fontsize=10)


def _draw_pinhole(ax, scene):
    from matplotlib.transforms import Affine2D

    def unit(cx, cy, ang, size):
        tr = Affine2D().scale(size).rotate_deg(ang).translate(cx, cy) + ax.transData
        # A box open by a lighting pinhole (top) and a camera pinhole (right side).
        walls = [[(-1, -1), (1, -1), (1, -0.15)], [(1, 0.15), (1, 1), (0.12, 1)],
                 [(-0.12, 1), (-1, 1), (-1, -1)]]
        for w in walls:
            xy = np.array(w)
            ax.plot(xy[:, 0], xy[:, 1], color=BLUE, lw=3, transform=tr, solid_capstyle="butt")
        ax.plot([-0.9, 0.9], [-0.9, -0.9], color="k", lw=1.5, transform=tr)  # diffuse wall
        ax.annotate("", xy=(0, -0.85), xytext=(0, 2.2), xycoords=tr, textcoords=tr,
                    arrowprops={"arrowstyle": "->", "color": "goldenrod", "lw": 1.2})
        ax.plot([0, 2.2], [-0.85, 0], color="0.4", lw=0.8, ls=":", transform=tr)

    unit(-0.8, -0.6, 0, 0.7)
    unit(1.2, 0.9, -40, 0.45)
    unit(-1.4, 1.3, 35, 0.4)
    ax.set_xlim(-2.4, 2.4), ax.set_ylim(-2.4, 2.4)
    ax.set_title("(a) double-pinhole units", fontsize=10)


def _draw_coded(ax, scene):
    info = scene.info
    mask = info["masks"][0]
    n, h, nr = info["n_cells"], info["mask_height"], info["receivers_per_side"]
    row = mask[:, n // 2]
    edges = np.arange(n + 1) - n / 2
    for k in np.flatnonzero(~row):
        ax.plot(edges[k:k + 2], [h, h], color="k", lw=3, solid_capstyle="butt")
    ax.plot([-nr / 2, nr / 2], [0, 0], color=BLUE, lw=5)
    for x in (-n / 2, n / 2):
        ax.plot([x, x], [0, h], color="0.5", lw=1, ls="--")
    ax.plot([-n / 2, -nr / 2], [0, 0], color="0.5", lw=1, ls="--")
    ax.plot([nr / 2, n / 2], [0, 0], color="0.5", lw=1, ls="--")
    centres = edges[:-1] + 0.5
    for k in np.flatnonzero(row)[:: max(1, row.sum() // 5)]:
        d = np.array([centres[k], h]) - np.array([0.0, 0.0])
        _ray(ax, tuple(1.8 * d), (0.0, 0.05))
    ax.set_xlim(-n / 2 - 1, n / 2 + 1), ax.set_ylim(-1, 2.2 * h)
    ax.set_title(f"(b) coded occluder (open {info['open_fraction']:.0%}, x{info['faces']})",
                 fontsize=10)


def _draw_complex(ax, scene):
    from matplotlib.patches import Circle

    c, r = scene.info["centres"], scene.info["radii"]
    near = np.abs(c[:, 1]) < r
    for cc, rr in zip(c[near], np.sqrt(r[near] ** 2 - c[near, 1] ** 2), strict=True):
        ax.add_patch(Circle((cc[0], cc[2]), rr, color=BLUE))
    for a in np.radians([40, 100, 150, 230, 300]):
        d = np.array([np.cos(a), np.sin(a)])
        _ray(ax, 2.2 * d, 1.25 * d)
    ax.set_xlim(-2.4, 2.4), ax.set_ylim(-2.4, 2.4)
    nb = scene.info.get("n_balls", len(r) - 1)
    ax.set_title(f"(c) complex shape ({nb} fused balls, cut)", fontsize=10)


_DRAW = {"sphere": _draw_sphere, "pinhole": _draw_pinhole, "coded": _draw_coded,
         "complex": _draw_complex}


def figure(metrics, arrays, path):
    """Fig. 1-like summary: schematics, spectra, reconstruction PSNR vs noise, a table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = arrays["scenes"]
    fig = plt.figure(figsize=(15, 9.5))
    gs = fig.add_gridspec(3, 4, height_ratios=[0.8, 1.15, 0.5], hspace=0.25, wspace=0.3)
    for k, (name, scene) in enumerate(scenes.items()):
        ax = fig.add_subplot(gs[0, k])
        _DRAW[name](ax, scene)
        ax.set_aspect("equal"), ax.axis("off")

    ax = fig.add_subplot(gs[1, :2])
    for name, s in arrays["spectra"].items():
        ax.semilogy(np.arange(1, len(s) + 1), s / s[0], color=COLORS[name], label=name)
    ax.axvline(9, color="k", lw=0.8, ls=":")
    ax.axhline(1e-3, color="k", lw=0.8, ls="--")
    ax.set_ylim(1e-6, 2)
    ax.set_xlabel("index"), ax.set_ylabel("singular value / largest")
    ax.set_title("transfer-matrix spectra (dotted: 9 modes; dashed: effective-rank threshold)",
                 fontsize=10)
    ax.legend(fontsize=9)

    ax = fig.add_subplot(gs[1, 2:])
    rec = [r for r in metrics["runs"] if "noise_psnr_db" in r]
    for name in scenes:
        for prior, ls in (("gaussian", "--"), ("sparse", "-")):
            pts = sorted((r["noise_psnr_db"], r["psnr_db"]) for r in rec
                         if r["scene"] == name and r["prior"] == prior)
            if pts:
                xs, ys = zip(*pts, strict=True)
                ax.plot(xs, ys, ls, marker="o", ms=4, color=COLORS[name],
                        label=f"{name} ({prior})")
    ax.set_xlabel(f"noise PSNR, dB (sigma referenced to: {metrics['noise_reference']})")
    ax.set_ylabel("reconstruction PSNR, dB")
    ax.set_title("reconstruction of the test lighting vs noise (same sigma for all scenes)"
                 if metrics["noise_reference"] == "sphere" else "reconstruction vs noise",
                 fontsize=10)
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)

    ax = fig.add_subplot(gs[2, :])
    ax.axis("off")
    lines = [ln for ln in table(metrics).splitlines() if ln.startswith("|")]
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    tab = ax.table(cellText=cells[2:], colLabels=cells[0], loc="center", cellLoc="center")
    tab.auto_set_font_size(False)
    tab.set_fontsize(8)
    tab.scale(1, 1.4)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def maps_figure(metrics, arrays, path, prior="sparse"):
    """Truth and reconstructions (rows: scenes; columns: noise levels), lat-lon, z up."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid, x_true = arrays["grid"], arrays["x_true"]
    keys = arrays["x_hat"]
    if not any(k[2] == prior for k in keys):
        prior = "gaussian"
    levels = sorted({k[1] for k in keys})
    names = list(arrays["scenes"])
    vmax = float(x_true.max())
    fig, axes = plt.subplots(len(names), len(levels) + 1, squeeze=False,
                             figsize=(2.6 * (len(levels) + 1), 1.75 * len(names) + 0.6))
    show = dict(extent=grid.extent_deg, vmin=0, vmax=vmax, cmap="inferno", origin="upper")
    for i, name in enumerate(names):
        ax = axes[i, 0]
        if i == 0:
            im = ax.imshow(grid.to_image(x_true), **show)
            ax.set_title("true lighting", fontsize=9)
            ax.set_xlabel("longitude, 360 deg", fontsize=7)
            ax.set_ylabel("latitude, z up", fontsize=7)
        else:
            ax.axis("off")
        for j, lv in enumerate(levels):
            ax = axes[i, j + 1]
            xh = keys.get((name, lv, prior))
            if xh is not None:
                ax.imshow(grid.to_image(xh), **show)
                r = [q for q in metrics["runs"] if (q.get("scene"), q.get("noise_psnr_db"),
                                                    q.get("prior")) == (name, lv, prior)][0]
                psnr = r["per_realization"][0]["psnr_db"] if "per_realization" in r \
                    else r["psnr_db"]  # the map shown is the first draw's
                ax.set_title(f"{name}, {lv:g} dB noise\nPSNR {psnr:.1f} dB", fontsize=8)
        for ax in axes[i]:
            ax.set_xticks([]), ax.set_yticks([])
    fig.colorbar(im, ax=axes, shrink=0.5, pad=0.02).set_label(
        "incident radiance (arbitrary units)", fontsize=8)
    k = metrics.get("realizations", 1)
    fig.suptitle(f"lighting reconstructions ({prior} prior); columns: noise PSNR "
                 f"(reference {metrics['noise_reference']})"
                 + (f"; the first of {k} noise draws" if k > 1 else ""), fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
