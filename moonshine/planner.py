"""Observing-campaign planner: which K times (or nights) best constrain the map.

Bayesian experimental design (Chaloner & Verdinelli 1995, Statistical Science 10, 273)
under the Gaussian prior of :mod:`moonshine.inference`: with the prior precision
``P0 = lam Q'`` and candidate rows ``a_j`` of ``A`` (noise std ``s_j``), observing a set
``S`` gives the posterior covariance ``Sigma_S = (P0 + sum_{j in S} a_j a_j^T / s_j^2)^-1``.
The planner minimizes

* A-optimal (default): ``trace(Sigma_S)``, the summed posterior variance of the map;
* D-optimal: ``log det(Sigma_S)``, i.e. maximizes the expected information gain
  ``I(x; y_S) = 1/2 log det(Sigma_0) - 1/2 log det(Sigma_S)`` (nats).

by greedy selection, one candidate at a time, with exact rank-one (Sherman-Morrison)
updates (Krause, Singh & Guestrin 2008, JMLR 9, 235: greedy is near-optimal for the
information gain, which is submodular).  Adding a (whitened) row ``b`` to ``Sigma``::

    Sigma' = Sigma - g g^T / d,   g = Sigma b,   d = 1 + b^T Sigma b
    trace reduction = |g|^2 / d,   information gain = 1/2 log d

For every candidate the planner keeps ``q_j = b_j^T Sigma b_j`` and ``p_j = |Sigma b_j|^2``
up to date without ever forming ``Sigma`` or ``Sigma A^T``: after picking ``b``,
``q_j -= u_j^2 / d`` and ``p_j -= 2 u_j v_j / d - u_j^2 |g|^2 / d^2`` with ``u = B g``,
``v = B Sigma g`` (one pass over the candidates, ``2 N n`` flops per pick), in the
eigenbasis of ``P0`` where ``Sigma_0`` is diagonal (one ``N n^2`` product to start).
``Sigma`` itself is the prior's diagonal minus the accumulated rank-one terms.  The
selection is exactly the greedy one; no approximation.

Whole nights are blocks of rows.  Each night is first compressed to the few directions
that carry its information: the eigen-decomposition of its prior-whitened Gram matrix
keeps the leading modes holding all but ``1e-9`` of its total signal-to-noise (at most
``max_rank``); block updates are then exact rank-r Woodbury updates of a cached
``W Sigma`` for the compressed rows.  The compression is the stated approximation; the
posterior of the chosen nights is recomputed exactly from all their rows.

The prior strength comes from a pilot campaign, never from the truth map: the K evenly
spread times (or nights) with their own noise draw, by type-II maximum likelihood as in
the reconstruction (:func:`pilot_prior_strength`).  The noise std follows the
experiment's rule ``sigma = max(y) / 10^(psnr/20)`` over all candidates, so random,
uniform and planned sets share one noise level and one prior.
"""

import json
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sl


@dataclass
class Design:
    """A greedy design.

    ``chosen``: candidate indices in the order picked; ``gain_nats``: expected
    information gain of each pick given the earlier ones; ``trace_reduction``: the
    drop of ``trace(Sigma)`` at each pick (map units squared); ``trace``: ``trace(Sigma)``
    before the first pick and after each (K + 1,); ``criterion``: ``A`` or ``D``;
    ``ranks``: compressed rank of each candidate block (blocks only).
    """

    chosen: np.ndarray
    gain_nats: np.ndarray
    trace_reduction: np.ndarray
    trace: np.ndarray
    criterion: str
    ranks: np.ndarray | None = None


def pilot_prior_strength(rows, noise_std, y, Q, strength="auto"):
    """Prior precision scale ``lam`` of ``N(0, (lam Q')^-1)`` from pilot observations.

    A design needs its prior before the campaign; it is set on pilot data (``rows`` of
    ``A``, observations ``y``, white noise ``noise_std``) by type-II maximum likelihood
    (``strength='auto'``) or the configured dimensionless strength, exactly as the
    reconstruction sets it.  Returns ``(lam, Q')`` with ``Q'`` dense.
    """
    from .inference.gaussian import accumulate, gaussian_posterior, prior_precision, row_chunks

    ne = accumulate(row_chunks(rows), y, noise_std)
    g = gaussian_posterior(ne, Q, strength, std=False)
    return float(g.lam[0]), prior_precision(Q)[0]


def _whitened_eigenrows(rows, noise_std, P0, chunk=4096):
    """``B = A V / s`` in the eigenbasis of ``P0 = V diag(p) V^T``; returns (B, 1/p)."""
    p, V = sl.eigh(P0, check_finite=False)
    if p.min() <= 0:
        raise ValueError("the prior precision must be positive definite")
    n_rows = rows.shape[0]
    B = np.empty((n_rows, len(p)))
    s = np.broadcast_to(np.asarray(noise_std, float), (n_rows,))
    for lo in range(0, n_rows, chunk):
        hi = min(lo + chunk, n_rows)
        B[lo:hi] = (np.asarray(rows[lo:hi], float) @ V) / s[lo:hi, None]
    return B, 1.0 / p


def greedy_times(rows, noise_std, P0, k, criterion="A", progress=None):
    """Greedy A- or D-optimal choice of ``k`` rows of ``rows`` (N, n_pix; array or HDF5).

    ``noise_std``: scalar or (N,), in the units of ``rows @ x``; ``P0``: prior precision
    (n_pix, n_pix, dense), in 1 / (map units)^2.  Each row is chosen at most once.
    Returns a :class:`Design`.
    """
    B, e = _whitened_eigenrows(rows, noise_std, P0)
    return _greedy_rows(B, e, k, criterion, progress)


def _greedy_rows(B, e, k, criterion, progress=None):
    n_rows = B.shape[0]
    if not 1 <= k <= n_rows:
        raise ValueError(f"budget {k} must be between 1 and the {n_rows} candidates")
    if criterion not in ("A", "D"):
        raise ValueError(f"criterion must be A or D, got {criterion!r}")
    B2 = B * B
    q = B2 @ e
    p = B2 @ (e * e) if criterion == "A" else None
    del B2
    G = np.empty((k, B.shape[1]))  # Sigma = diag(e) - sum_i G_i G_i^T / d_i
    d_all = np.empty(k)
    chosen = np.empty(k, np.int64)
    gain, drop = np.empty(k), np.empty(k)
    trace = np.empty(k + 1)
    trace[0] = e.sum()
    taken = np.zeros(n_rows, bool)

    def apply_sigma(x, m):
        """``Sigma x`` with the first ``m`` rank-one terms."""
        return e * x - G[:m].T @ ((G[:m] @ x) / d_all[:m])

    for i in range(k):
        score = p / (1.0 + q) if criterion == "A" else q  # log(1 + q) is monotone in q
        score[taken] = -np.inf
        j = int(np.argmax(score))
        b = B[j]
        g = apply_sigma(b, i)
        d = 1.0 + float(b @ g)
        gg = float(g @ g)
        if criterion == "A":
            uv = B @ np.column_stack([g, apply_sigma(g, i)])
            u, v = uv[:, 0], uv[:, 1]
            p -= (2.0 * u * v - u * u * (gg / d)) / d
            np.maximum(p, 0.0, out=p)
        else:
            u = B @ g
        q -= u * u / d
        np.maximum(q, 0.0, out=q)
        G[i], d_all[i] = g, d
        taken[j] = True
        chosen[i], gain[i], drop[i] = j, 0.5 * np.log(d), gg / d
        trace[i + 1] = trace[i] - drop[i]
        if progress:
            progress(1)
    return Design(chosen, gain, drop, trace, criterion)


def compress_block(Bn, e, tol=1e-9, max_rank=32):
    """Rows ``W`` (r, n) with ``W^T W`` keeping the information of the block ``Bn``.

    In prior-whitened coordinates (``Bn diag(e)^(1/2)``) the block's Gram matrix has
    eigenvalues ``mu_k`` (the signal-to-noise of its independent modes); the leading
    modes holding all but ``tol`` of ``sum mu`` are kept (at most ``max_rank``).
    Returns ``(W, discarded fraction)``.
    """
    Bw = Bn * np.sqrt(e)[None, :]
    mu, U = np.linalg.eigh(Bw @ Bw.T)
    mu, U = mu[::-1], U[:, ::-1]
    mu = np.clip(mu, 0.0, None)
    total = mu.sum()
    if total <= 0:
        return np.zeros((0, Bn.shape[1])), 0.0
    keep = int(np.searchsorted(np.cumsum(mu), (1.0 - tol) * total) + 1)
    keep = max(1, min(keep, max_rank, len(mu)))
    return U[:, :keep].T @ Bn, float(mu[keep:].sum() / total)


def greedy_blocks(rows, blocks, noise_std, P0, k, criterion="A", tol=1e-9, max_rank=32,
                  progress=None):
    """Greedy choice of ``k`` blocks (e.g. nights): ``blocks`` is a list of row-index arrays.

    As :func:`greedy_times`, with block updates (module docstring).  The returned
    :class:`Design` has ``ranks`` (compressed rank per block) and its gains and trace
    use the compressed blocks.
    """
    B, e = _whitened_eigenrows(rows, noise_std, P0)
    return _greedy_blocks(B, e, blocks, k, criterion, tol, max_rank, progress)


def _greedy_blocks(B, e, blocks, k, criterion, tol=1e-9, max_rank=32, progress=None):
    nb = len(blocks)
    if not 1 <= k <= nb:
        raise ValueError(f"budget {k} must be between 1 and the {nb} candidate nights")
    if criterion not in ("A", "D"):
        raise ValueError(f"criterion must be A or D, got {criterion!r}")
    Ws = [compress_block(B[np.asarray(r)], e, tol, max_rank)[0] for r in blocks]
    ranks = np.array([len(w) for w in Ws])
    off = np.concatenate([[0], np.cumsum(ranks)])
    W = np.concatenate(Ws, axis=0)
    Z = W * e[None, :]  # Z = W Sigma, Sigma = diag(e) at first
    chosen = np.empty(k, np.int64)
    gain, drop = np.empty(k), np.empty(k)
    trace = np.empty(k + 1)
    trace[0] = e.sum()
    taken = np.zeros(nb, bool)
    for i in range(k):
        score = np.full(nb, -np.inf)
        for n in np.flatnonzero(~taken & (ranks > 0)):
            Zn, Wn = Z[off[n]:off[n + 1]], W[off[n]:off[n + 1]]
            D = np.eye(ranks[n]) + Zn @ Wn.T
            if criterion == "A":
                score[n] = np.trace(np.linalg.solve(D, Zn @ Zn.T))
            else:
                score[n] = np.linalg.slogdet(D)[1]
        if not np.isfinite(score).any():
            raise ValueError("no candidate block carries information")
        n = int(np.argmax(score))
        Zn, Wn = Z[off[n]:off[n + 1]].copy(), W[off[n]:off[n + 1]]
        D = np.eye(ranks[n]) + Zn @ Wn.T
        D = 0.5 * (D + D.T)
        cho = sl.cho_factor(D, lower=True)
        drop[i] = float(np.trace(sl.cho_solve(cho, Zn @ Zn.T)))
        gain[i] = float(np.sum(np.log(np.diag(cho[0]))))  # 1/2 log det D
        # Sigma' = Sigma - G D^-1 G^T with G = Sigma Wn^T = Zn^T:  Z' = Z - (Z Wn^T) D^-1 Zn.
        Z -= (Z @ Wn.T) @ sl.cho_solve(cho, Zn)
        taken[n] = True
        chosen[i] = n
        trace[i + 1] = trace[i] - drop[i]
        if progress:
            progress(1)
    return Design(chosen, gain, drop, trace, criterion, ranks)


def posterior(rows, noise_std, P0, y=None):
    """Exact Gaussian posterior of a set of rows: ``(std (n_pix,), trace, mean or None)``.

    ``rows`` (m, n_pix); ``noise_std`` scalar or (m,); ``y`` (m,) optional data.
    """
    from .inference.gaussian import _inverse_diagonal

    s = np.broadcast_to(np.asarray(noise_std, float), (len(rows),))
    Aw = np.asarray(rows, float) / s[:, None]
    M = Aw.T @ Aw + P0
    L = sl.cholesky(M, lower=True, check_finite=False)
    var = _inverse_diagonal(L)
    mean = None
    if y is not None:
        mean = sl.cho_solve((L, True), Aw.T @ (np.asarray(y, float) / s), check_finite=False)
    return np.sqrt(var), float(var.sum()), mean


# --- the `moonshine plan` command ---------------------------------------------------------

def candidates_experiment(exp):
    """The experiment with every plausible time as a candidate (planet: no sampling)."""
    if exp.kind == "planet" and exp.target.sampling is not None:
        new = exp.model_copy(update={"target": exp.target.model_copy(update={"sampling": None})})
        new._base_dir = exp._base_dir
        return new
    return exp


def run_plan(exp, cache_dir, budget=None, nights=None, progress=None):
    """Plan an experiment's campaign; write ``results/<name>/``; return the metrics dict.

    ``budget``: how many times (or nights); default ``plan.budget`` of the config.
    ``nights``: choose whole nights (default ``plan.nights``).  The candidates are every
    plausible time of the experiment, with its transfer rows (the pipeline's cache is
    used up to the ``scene`` stage).
    """
    import h5py

    from . import stages as S
    from .config import Plan, time_offsets
    from .identifiability import summary
    from .inference.priors import gaussian_precision
    from .pipeline import CHAINS, folder_field, plan_dir, run, silent
    from .stages_planet import evenly_spread

    # The plan scores candidate times' transfer rows; a rim's rows are one instant's points.
    if "scene" not in CHAINS[exp.kind] or exp.kind == "rim":
        raise ValueError(f"plan does not apply to kind {exp.kind} (its stages: "
                         f"{', '.join(CHAINS[exp.kind])}): it chooses observing times; use "
                         "moonshine run")
    cfg = exp.plan or Plan()
    S.check_replaceable(plan_dir(exp), exp.name, cache_dir,  # before the work
                        exp._path, entries=S.PLAN_ENTRIES, field=folder_field(exp, plan=True))
    budget = budget if budget is not None else cfg.budget
    if budget is None:
        raise ValueError("give --budget K (or plan: {budget: K} in the config)")
    if budget < 1:
        raise ValueError(f"--budget must be a positive number of times or nights, got {budget}")
    if exp.observations is None:  # a file's rows are its own instants
        # Before any work: the candidates (times x sites, then observable) are fewer still.
        n_rows = len(time_offsets(exp)[1]) * len(exp.observers)
        if budget > n_rows:
            raise ValueError(f"--budget {budget} exceeds the {n_rows} instants of the config's "
                             "time span and sites, before the observability limits remove any")
    nights = cfg.nights if nights is None else nights
    bar_factory = progress or silent
    t0 = time.perf_counter()
    cand = candidates_experiment(exp)
    records = run(cand, cache_dir, until="scene", progress=bar_factory)
    paths = {r["name"]: r["path"] for r in records}
    grid = exp.grid.build()
    D, w = grid.differences()
    Q = gaussian_precision(D, w)
    with h5py.File(paths["transfer"], "r") as tr, h5py.File(paths["ephemeris"], "r") as eph, \
            h5py.File(paths["scene"], "r") as sc:
        A_ds = tr["A"]
        n_cand = A_ds.shape[0]  # > 0: the transfer stage refuses an empty set of times
        A = np.asarray(A_ds[:], float)
        time_index = tr["time_index"][:]
        bins = tr["bin"][:]
        utc = np.array([u.decode() for u in eph["utc"][:][time_index]])
        sites = _sites(eph, time_index)
        x_true = sc["x_true"][0]
    seconds = {"candidates": time.perf_counter() - t0}
    t1 = time.perf_counter()
    psnr = exp.noise.levels[0]
    y_clean = A @ x_true
    sigma = float(S.noise_sigma(y_clean[None], psnr)[0])
    unit = "nights" if nights else "times"
    night_ids = np.unique(bins[bins >= 0])
    blocks = [np.flatnonzero(bins == b) for b in night_ids]
    n_units = len(blocks) if nights else n_cand
    if budget > n_units:
        raise ValueError(f"--budget {budget} exceeds the {n_units} candidate {unit}")

    def rows_of(units):
        units = np.sort(np.asarray(units))
        return np.concatenate([blocks[u] for u in units]) if nights else units

    pilot = rows_of(evenly_spread(n_units, budget))
    # The pilot observes the uniform design's times with a noise stream of its own
    # ([seed, v] are the compared designs' draws).
    pilot_noise = np.random.default_rng([exp.noise.seed, 2**31]).standard_normal(len(pilot))
    lam, Qp = pilot_prior_strength(A[pilot], sigma, y_clean[pilot] + sigma * pilot_noise, Q,
                                   exp.reconstruction.strength)
    P0 = lam * Qp
    bar = bar_factory("plan", budget, unit=unit)
    B, e = _whitened_eigenrows(A, sigma, P0)
    if nights:
        design = _greedy_blocks(B, e, blocks, budget, cfg.criterion, progress=bar.update)
    else:
        design = _greedy_rows(B, e, budget, cfg.criterion, progress=bar.update)
    bar.close()
    del B
    seconds["plan"] = time.perf_counter() - t1
    t2 = time.perf_counter()

    rng = np.random.default_rng(cfg.seed)
    variants = [("planned", design.chosen, None)]
    variants += [("random", rng.choice(n_units, budget, replace=False), cfg.seed + i)
                 for i in range(cfg.random_draws)]
    variants.append(("uniform", evenly_spread(n_units, budget), None))
    coverage_all = A.sum(axis=0)
    runs, maps = [], {}
    for v, (name, units, seed) in enumerate(variants):
        rows = rows_of(units)
        noise = np.random.default_rng([exp.noise.seed, v]).standard_normal(len(rows)) * sigma
        std, tr_sigma, mean = posterior(A[rows], sigma, P0, y_clean[rows] + noise)
        m, seen = S.score(mean, x_true, grid, coverage_all, std)
        run_ = {"variant": name, "n": int(budget), "unit": unit, "n_observations": int(len(rows)),
                "mean_posterior_std": float(np.mean(std)),
                "mean_posterior_std_seen": float(np.mean(std[seen])),
                "trace_posterior_cov": tr_sigma,
                **{k: m[k] for k in ("psnr_db", "pearson_r", "ssim", "std_calibration")}}
        if seed is not None:
            run_["seed"] = int(seed)
        runs.append(run_)
        if name not in maps:
            maps[name] = (std, mean, rows)
    seconds["compare"] = time.perf_counter() - t2
    planned_rows = rows_of(design.chosen)
    res = _resolution(A[planned_rows], sigma, grid, lam, Qp)
    random_runs = [r for r in runs if r["variant"] == "random"]
    metrics = {**{k: runs[0][k] for k in ("mean_posterior_std", "psnr_db", "pearson_r", "ssim",
                                           "n_observations")},
               "headline_run": f"{S.run_label(runs[0])} {runs[0]['unit']}",
               "budget": int(budget), "unit": unit, "criterion": cfg.criterion,
               "criterion_words": {"A": "A-optimal: trace of the posterior covariance",
                                   "D": "D-optimal: log det of the posterior covariance"}
               [cfg.criterion],
               "method": "greedy with exact rank-one (Sherman-Morrison) updates" if not nights
               else "greedy over nights, each night compressed to its leading modes "
                    f"(ranks {int(design.ranks.min())}-{int(design.ranks.max())}), "
                    "Woodbury updates",
               "n_candidates": int(n_cand), "n_candidate_nights": int(len(blocks)),
               "n_pixels": int(grid.n_pix), "band": exp.scene.bands[0],
               "noise_sigma": sigma, "noise_psnr_db": psnr,
               "prior_lambda": lam,
               "prior": "Gaussian derivative prior, lam by type-II ML on a pilot "
                        f"campaign (the {budget} evenly spread {unit}, own noise draw)",
               "expected_information_gain_nats": float(design.gain_nats.sum()),
               "greedy_trace_final": float(design.trace[-1]),
               "random_mean": {k: float(np.mean([r[k] for r in random_runs]))
                               for k in ("mean_posterior_std", "psnr_db")},
               "runs": runs, "seconds": seconds,
               "identifiability": summary(res, grid),
               "package_version": __import__("moonshine").__version__}

    def build(tmp):
        _write_schedule(tmp / "schedule.csv", design, utc, sites, bins, blocks, nights)
        (tmp / "plan.md").write_text(comparison_table(runs, exp.scene.bands))
        with h5py.File(tmp / "plan.h5", "w") as f:
            for name, (std, mean, rows) in maps.items():
                f[f"x_std_{name}"] = std
                f[f"x_hat_{name}"] = mean
                f[f"rows_{name}"] = rows
            f["x_true"] = x_true
            f["greedy_trace"] = design.trace
            f["greedy_gain_nats"] = design.gain_nats
            f.attrs["config"] = exp.canonical_json()
        if exp.output.figures:
            _figures(tmp / "figures", grid, x_true, maps, runs, design, utc, unit, res)
        return metrics

    S.publish(plan_dir(exp), build, exp.name, entries=S.PLAN_ENTRIES,
              field=folder_field(exp, plan=True))
    return metrics


def _sites(eph, time_index):
    """Site label per candidate: a site index with ``sites`` labels (observer networks),
    per-row names (photometry files), or the one observer."""
    if "site" not in eph:
        return np.full(len(time_index), str(eph.attrs.get("observer", "")))
    site = eph["site"][:][time_index]
    if np.issubdtype(site.dtype, np.integer):
        labels = json.loads(eph.attrs["sites"])
        return np.array([labels[i] for i in site])
    return np.array([v.decode() if isinstance(v, bytes) else str(v) for v in site])


def _resolution(rows, sigma, grid, lam, Qp):
    """Resolution of the planned set under the planning prior (identifiability)."""
    from .identifiability import resolution_of

    Aw = rows / sigma
    return resolution_of(Aw.T @ Aw, lam * Qp, grid)


def comparison_table(runs, bands=("gray",)):
    """Markdown table: planned, random (mean and spread of the draws) and uniform; for a
    budget of nights, a note that the designs then differ in their numbers of times; of
    several ``bands``, which one was planned and scored."""
    head = ("| design | observations | mean posterior std | PSNR (dB) | r | SSIM |\n"
            "|---|---|---|---|---|---|\n")
    if len(bands) > 1:
        head = (f"Planned and scored in the band {bands[0]}, the first of scene.bands "
                f"({', '.join(bands)}).\n\n" + head)
    if any(r["variant"] == "random" for r in runs):
        head = "Random draws: mean +- standard deviation over the draws.\n\n" + head
    counts = {r["n_observations"] for r in runs}
    if runs and runs[0].get("unit") == "nights" and len(counts) > 1:
        planned = [r["n_observations"] for r in runs if r["variant"] == "planned"]
        others = [r["n_observations"] for r in runs if r["variant"] != "planned"]
        longer = ""
        if planned and others:  # said from the counts, which go either way
            more = "more" if planned[0] > np.mean(others) else "fewer"
            longer = (f" (the planned nights hold {more} than the others' mean, "
                      f"{planned[0]} against {np.mean(others):.4g})")
        head = ("A budget of nights: each design observes every time of its nights, so the "
                f"designs hold different numbers of observations{longer}.\n\n" + head)
    lines = []
    for name in ("planned", "random", "uniform"):
        rs = [r for r in runs if r["variant"] == name]
        if not rs:
            continue
        cell = {}
        for k in ("mean_posterior_std", "psnr_db", "pearson_r", "ssim", "n_observations"):
            vals = np.array([r[k] for r in rs], float)
            same = len(set(vals.tolist())) == 1  # NaN != NaN: NaNs are never "the same"
            cell[k] = (f"{vals.mean():.4g} +- {vals.std(ddof=1):.2g}" if len(rs) > 1
                       and not same else f"{vals[0]:.4g}")
        label = f"{name} ({len(rs)} draws)" if len(rs) > 1 else name
        lines.append(f"| {label} | {cell['n_observations']} | {cell['mean_posterior_std']} | "
                     f"{cell['psnr_db']} | {cell['pearson_r']} | {cell['ssim']} |")
    return head + "\n".join(lines) + "\n"


def _write_schedule(path, design, utc, sites, bins, blocks, nights):
    """CSV schedule in time order: rank (greedy order), UTC, site, expected gain."""
    import csv

    rank = np.arange(1, len(design.chosen) + 1)  # greedy order
    cum = np.cumsum(design.gain_nats)
    g = lambda v: f"{v:.6g}"  # noqa: E731
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        if nights:
            w.writerow(["rank", "night", "utc_first", "utc_last", "n_times", "site",
                        "info_gain_nats", "cumulative_info_gain_nats", "variance_reduction"])
            for i in np.argsort([blocks[n][0] for n in design.chosen]):
                r = blocks[design.chosen[i]]
                w.writerow([rank[i], int(bins[r[0]]), utc[r[0]], utc[r[-1]], len(r), sites[r[0]],
                            g(design.gain_nats[i]), g(cum[i]), g(design.trace_reduction[i])])
        else:
            w.writerow(["rank", "utc", "site", "night", "info_gain_nats",
                        "cumulative_info_gain_nats", "variance_reduction"])
            for i in np.argsort(design.chosen):
                j = design.chosen[i]
                w.writerow([rank[i], utc[j], sites[j], int(bins[j]), g(design.gain_nats[i]),
                            g(cum[i]), g(design.trace_reduction[i])])


def _figures(folder, grid, x_true, maps, runs, design, utc, unit, res):
    import matplotlib.pyplot as plt

    from . import plots
    from .identifiability import resolution_figure

    by = {n: next(r for r in runs if r["variant"] == n) for n in maps}
    vmax = max(float(np.percentile(m[0], 99)) for m in maps.values())
    fig, axes = plt.subplots(1, len(maps), figsize=(5.2 * len(maps), 2.9),
                             constrained_layout=True, squeeze=False)
    for ax, (name, (std, _, rows)) in zip(axes[0], maps.items(), strict=True):
        plots.map_panel(ax, grid, std, f"{name}: {len(rows)} obs., mean posterior std "
                        f"{by[name]['mean_posterior_std']:.3g}", cmap="viridis", vmin=0,
                        vmax=vmax, label="albedo")
    plots.save(fig, folder / "posterior_std.png")
    vt = float(np.percentile(x_true, 99.5)) or 1.0
    fig, axes = plt.subplots(1, len(maps) + 1, figsize=(4.6 * (len(maps) + 1), 2.7),
                             constrained_layout=True, squeeze=False)
    plots.map_panel(axes[0, 0], grid, x_true, "truth", vmin=0, vmax=vt)
    for ax, (name, (_, mean, _)) in zip(axes[0, 1:], maps.items(), strict=True):
        plots.map_panel(ax, grid, mean, f"{name}: PSNR {by[name]['psnr_db']:.1f} dB, "
                        f"r {by[name]['pearson_r']:.2f}", vmin=0, vmax=vt)
    plots.save(fig, folder / "reconstructions.png")
    # Schedule on the calendar, and the greedy trace against the comparison sets.
    t_all = np.array([np.datetime64(u[:-1]) for u in utc])
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(15, 3.4), constrained_layout=True)
    planned_rows = maps["planned"][2]
    a0.plot(t_all, np.zeros(len(t_all)), "|", color="0.75", ms=8, label="plausible times")
    a0.plot(t_all[planned_rows], np.ones(len(planned_rows)), "|", color="tab:red", ms=12,
            label=f"planned ({len(planned_rows)} times)")
    a0.set_yticks([0, 1], ["candidates", "planned"])
    a0.set_ylim(-0.8, 1.8)
    a0.set_title("schedule", fontsize=9)
    a0.legend(fontsize=7, loc="upper right")
    k = np.arange(len(design.trace))
    n_pix = grid.n_pix
    a1.semilogy(k, np.sqrt(design.trace / n_pix), "-", color="tab:red",
                label="greedy: sqrt(trace / n_pix)")
    # Hollow markers, side by side: the random draws and the uniform design often agree.
    for name, marker, dx in (("random", "o", -0.01), ("uniform", "s", 0.01)):
        pts = [r for r in runs if r["variant"] == name]
        a1.semilogy([len(design.chosen) * (1 + dx)] * len(pts),
                    [np.sqrt(r["trace_posterior_cov"] / n_pix) for r in pts], marker,
                    ms=6, mfc="none", mew=1.5, ls="none", label=name)
    a1.set_xlabel(f"number of {unit} chosen", fontsize=8)
    a1.set_ylabel("RMS posterior std, sqrt(trace / n_pix) (albedo)", fontsize=8)
    a1.set_title(f"posterior uncertainty: greedy ({design.criterion}-optimal) vs random "
                 "and uniform", fontsize=9)
    a1.legend(fontsize=7)
    plots.save(fig, folder / "schedule.png")
    resolution_figure(folder / "resolution.png", grid, res, title="planned: ")
