"""Synthetic geometries shared by the tests and the benchmarks (no ephemeris needed).

:func:`synthetic`: Sun, Moon and an observer on the Earth from rounded mean elements;
:func:`random_geometry`: Sun and observer directions over all phase angles.
"""

import math

import numpy as np

AU = 149_597_870.7
R_E = 6371.0
EPS = math.radians(23.44)


def _ecl_to_eq(v):
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([x, y * math.cos(EPS) - z * math.sin(EPS),
                     y * math.sin(EPS) + z * math.cos(EPS)], axis=-1)


def _rot_z(theta):
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros(np.shape(theta) + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def synthetic(days, obs_lat_deg=42.36, obs_lon_deg=-71.06):
    """Sun, Moon, observer (N, 3) km and Earth, Moon rotations (N, 3, 3) at ``days``.

    Mean elements (Meeus, Astronomical Algorithms, ch. 25 and 47, rounded): Sun mean
    longitude 280.46 + 0.9856474 d; Moon on a circle of 384,400 km, inclination 5.145 deg,
    sidereal period 27.321661 d; Earth rotation 360.9856 deg/day.  The Moon rotates
    synchronously with body x toward the Earth and z along its orbit normal.
    """
    d = np.atleast_1d(np.asarray(days, float))
    L = np.radians(280.46 + 0.9856474 * d)
    sun = AU * _ecl_to_eq(np.stack([np.cos(L), np.sin(L), 0 * L], -1))
    inc = math.radians(5.145)
    u = np.radians(218.3 + 360.0 / 27.321661 * d)
    moon = 384400.0 * _ecl_to_eq(np.stack([np.cos(u), np.sin(u) * math.cos(inc),
                                           np.sin(u) * math.sin(inc)], -1))
    pole = _ecl_to_eq(np.array([0.0, -math.sin(inc), math.cos(inc)]))
    earth_rot = _rot_z(np.radians(280.46 + 360.9856 * d))
    la, lo = math.radians(obs_lat_deg), math.radians(obs_lon_deg)
    site = R_E * np.array([math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)])
    observer = earth_rot @ site
    xb = -moon / np.linalg.norm(moon, axis=1, keepdims=True)
    zb = np.broadcast_to(pole, xb.shape)
    moon_rot = np.stack([xb, np.cross(zb, xb), zb], axis=-1)
    return sun, moon, observer, earth_rot, moon_rot


def random_geometry(n, seed=0, max_phase_deg=180.0):
    """Random unit Sun and observer directions ``(n, 3)`` with phase angles ``a`` (rad)
    uniform in ``[0, max_phase_deg]``: a planet seen from everywhere."""
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    t = rng.normal(size=(n, 3))
    t -= np.sum(t * s, axis=1)[:, None] * s
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    a = np.radians(rng.uniform(0, max_phase_deg, n))
    return s, np.cos(a)[:, None] * s + np.sin(a)[:, None] * t, a
