"""Which instants allow an observation, why the others do not, and night bins.

An instant is kept when the target is high enough above the observer's
horizon, the Sun is low enough (twilight glare) and the target's disk is not too
full (glare of the bright side).  The paper's limits (Sec. 4.1) are 2 degrees,
-8 degrees and 85%.  The illuminated fraction is ``(1 + cos g) / 2`` with the
phase angle ``g`` at the Earth's centre: Skyfield's ``almanac`` convention.
"""

import numpy as np

#: Reason codes per instant: the first failed test, in this order.
REASONS = {0: "observable", 1: "target_low", 2: "sun_high", 3: "too_illuminated"}


def classify(target_alt_deg, sun_alt_deg, illuminated_fraction, min_target_altitude_deg,
             max_sun_altitude_deg, max_illuminated_fraction, horizon=True):
    """Reason code per instant (0 = observable; see :data:`REASONS`).

    With ``horizon=False`` (the geocentre) the altitude limits do not apply.
    ``max_illuminated_fraction=None`` applies no phase limit.
    """
    n = len(illuminated_fraction)
    reason = np.zeros(n, np.int8)
    if max_illuminated_fraction is not None:
        reason[np.asarray(illuminated_fraction) > max_illuminated_fraction] = 3
    if horizon:
        reason[np.asarray(sun_alt_deg) > max_sun_altitude_deg] = 2
        reason[np.asarray(target_alt_deg) < min_target_altitude_deg] = 1
    return reason


def night_bins(jd, mask, max_gap_days, site=None):
    """Night index per instant: a night is a run of kept instants with no gap over ``max_gap_days``.

    Instants that are not kept get ``-1``.  With a regular time step the gap is
    1.5 steps, so a night is a contiguous run of kept times on the time grid.  With
    ``site`` (a network's site index per row) a night also ends where the site changes.
    """
    jd = np.asarray(jd)
    bins = np.full(len(jd), -1, np.int64)
    kept = np.flatnonzero(mask)
    if len(kept):
        gap = np.abs(np.diff(jd[kept])) > max_gap_days
        if site is not None:
            codes = np.unique(np.asarray(site), return_inverse=True)[1]  # labels or indices
            gap |= np.diff(codes[kept]) != 0
        new = np.concatenate([[True], gap])
        bins[kept] = np.cumsum(new) - 1
    return bins


def require_observable(obs_attrs, n_kept, exp):
    """Raise a one-line ``ValueError`` when no instant passed the limits.

    ``obs_attrs``: the observability stage's attributes (``n_<reason>`` counts);
    ``exp``: the experiment, for its observability limits.  The message counts each
    reason against the config field that decides it.
    """
    if n_kept:
        return
    if "n_target_low" not in obs_attrs:  # an exoplanet: only the star hides it
        raise ValueError("no observable time: the planet is behind its star throughout")
    limits = exp.resolved_observability()
    n = {word: int(obs_attrs[f"n_{word}"]) for word in REASONS.values()}
    fields = {"target_low": f"min_target_altitude_deg {limits.min_target_altitude_deg:g}",
              "sun_high": f"max_sun_altitude_deg {limits.max_sun_altitude_deg:g}",
              "too_illuminated": f"max_illuminated_fraction {limits.max_illuminated_fraction}"}
    why = ", ".join(f"{n[w]} fail {fields[w]}" for w in fields if n[w])
    raise ValueError(f"observability: none of the {sum(n.values())} times passes the limits "
                     f"({why}); widen time or the observability limits (see `moonshine "
                     "simulate --until observability`)")


def counts(reason):
    """Number of instants per reason word."""
    return {word: int(np.sum(reason == code)) for code, word in REASONS.items()}
