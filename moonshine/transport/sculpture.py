"""Sculpture design (paper Sec. 2.1, Fig. 1): transfer matrices of small synthetic scenes.

The unknown is the distant lighting ``x`` sampled on a grid of directions (a
:mod:`moonshine.grids` grid read as the sphere of incoming directions, ``z`` up): ``x[j]`` is
the radiance arriving from the directions of pixel ``j``, assumed constant over the pixel.
Each scene is diffuse material of albedo ``alpha`` whose surface samples are the camera
pixels; a pixel measures the reflected radiance (single bounce, no inter-reflection), Eq. (1)
of the paper with a Lambertian BRDF ``rho = 1/pi``::

    y_i = sum_j A[i, j] x[j],    A[i, j] = (alpha / pi) * integral over pixel j of
                                           V(p_i, w) * max(w . n_i, 0) dw.

``A`` is dimensionless (reflected radiance per unit incident radiance). Under uniform unit
lighting a row sums to ``alpha`` times the fraction of the projected solid angle ``pi`` that
the point sees: the light a pixel gathers. The binary visibility ``V`` is found by casting
rays; the integral is a sum over the rays of a finer grid (``grid.supersampled``), coarsened
onto the lighting pixels. Camera-side visibility is not modelled: each surface sample is
assumed to be seen by some camera pixel (the paper's rows are "pixels").

The four scenes of Fig. 1, plus the reference:

- :func:`sphere_scene` — convex Lambertian sphere, no occlusion beyond the cosine clamp:
  ``A`` is a discretized convolution with the clamped cosine, whose spherical-harmonic
  coefficients vanish quickly (Ramamoorthi & Hanrahan 2001; Basri & Jacobs 2003): rank ~9.
- :func:`pinhole_scene` — double-pinhole camera units (Fig. 1a): a diffuse back wall behind
  a round lighting pinhole of angular radius ``beta`` aimed at one lighting pixel; each row is
  one direction, ``A`` a scaled selection matrix, but each pixel gathers only
  ``alpha sin^2 beta`` of light.
- :func:`coded_scene` — planar coded occluder over a diffuse plane (Fig. 1b): a random binary
  mask at height ``h`` over a receiver plane, in a box whose walls stop rays that miss the
  mask. Six such units face the six cube directions so that every lighting direction is seen.
- :func:`complex_scene` — a complex self-occluding solid (Fig. 1c): a unit ball with random
  smaller balls fused to it, visibility by ray-ball intersection.
"""

from dataclasses import dataclass, field

import numpy as np

from moonshine.grids import HealpixGrid, LatLonGrid, coarsen


@dataclass(frozen=True)
class Scene:
    """A scene's transfer matrix and the surface samples (camera pixels) that define it.

    ``A`` is ``(n_camera, n_light)``, dimensionless; ``points`` and ``normals`` are
    ``(n_camera, 3)`` in scene units (the sphere and the complex solid have unit radius; the
    coded units use the mask cell as the unit of length). ``info`` holds the parameters and
    the geometry needed to draw the scene.
    """

    name: str
    A: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    info: dict = field(default_factory=dict)


# --- rays and pixels -------------------------------------------------------------------


def fibonacci_sphere(n):
    """``n`` nearly uniform unit vectors ``(n, 3)`` on the golden-angle spiral: equal
    steps in ``z`` give equal areas (Archimedes), the golden angle spreads the longitudes
    (Gonzalez 2010, Math. Geosci. 42, 49)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def pixel_of(grid, directions):
    """Index of the lighting pixel that contains each unit vector ``(..., 3)``."""
    d = np.asarray(directions, dtype=float)
    lat = np.arcsin(np.clip(d[..., 2], -1.0, 1.0))
    lon = np.arctan2(d[..., 1], d[..., 0])
    if isinstance(grid, LatLonGrid):
        row = np.clip(((np.pi / 2 - lat) / np.pi * grid.n_lat).astype(int), 0, grid.n_lat - 1)
        col = np.clip(((lon + np.pi) / (2 * np.pi) * grid.n_lon).astype(int), 0, grid.n_lon - 1)
        return row * grid.n_lon + col
    if isinstance(grid, HealpixGrid):
        import astropy.units as u
        from astropy_healpix import HEALPix

        hp = HEALPix(nside=grid.nside, order="nested")  # the order HealpixGrid uses
        return np.asarray(hp.lonlat_to_healpix(lon.ravel() * u.rad, lat.ravel() * u.rad)).reshape(
            lat.shape
        )
    raise TypeError(f"unsupported grid {grid!r}")


def _frame(axis):
    """Orthonormal ``(e_u, e_v, e_n)`` rows ``(..., 3, 3)`` with ``e_n`` along each ``axis``."""
    n = np.asarray(axis, dtype=float)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    helper = np.where(np.abs(n[..., 2:3]) < 0.9, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    u = np.cross(helper, n)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    return np.stack([u, np.cross(n, u), n], axis=-2)


def balls_block(points, directions, centres, radii, skip=None):
    """Whether the ray ``points[i] + t * directions[k]``, ``t > 0``, hits any ball.

    Ray-sphere intersection: with ``b = (p - c) . w`` and ``q = |p - c|^2 - r^2``, the ray
    meets the sphere at ``t = -b +- sqrt(b^2 - q)``; from a point outside (``q > 0``) both
    roots have the sign of ``-b``, so it is blocked iff ``b < 0`` and ``b^2 > q``.
    ``skip[i]`` is a ball index ignored for point ``i`` (the ball the point lies on, whose
    own shadowing is the cosine clamp), or -1. Returns bool ``(n_points, n_directions)``.
    """
    points = np.asarray(points, dtype=float)
    directions = np.asarray(directions, dtype=float)
    blocked = np.zeros((len(points), len(directions)), dtype=bool)
    for m, (c, r) in enumerate(zip(np.asarray(centres, float), np.asarray(radii, float),
                                        strict=True)):
        rel = points - c
        q = np.einsum("ij,ij->i", rel, rel) - r * r
        b = rel @ directions.T
        hit = (b < 0.0) & (b * b > q[:, None])
        if skip is not None:
            hit &= (np.asarray(skip) != m)[:, None]
        blocked |= hit
    return blocked


def _accumulate(normals, visible, fine, parent, n_light, albedo):
    """``A = (albedo/pi) * coarsen(V * max(n . w, 0) * dOmega)`` over the fine rays."""
    cos = np.maximum(normals @ fine.normals.T, 0.0)
    return (albedo / np.pi) * coarsen(cos * visible * fine.solid_angle, parent, n_light)


# --- scenes ----------------------------------------------------------------------------


def balls_scene(light_grid, centres, radii, n_camera, albedo=0.5, supersample=2, name="balls"):
    """Diffuse union of balls; camera pixels are ``n_camera`` samples of its outer surface.

    Samples are spread over the balls in proportion to their areas (golden spiral on each)
    and those buried inside another ball are dropped. Visibility by :func:`balls_block`.
    """
    centres = np.atleast_2d(np.asarray(centres, dtype=float))
    radii = np.atleast_1d(np.asarray(radii, dtype=float))
    area = radii**2 / np.sum(radii**2)
    # Oversample, since buried samples are dropped, until enough remain; then keep an
    # evenly spaced subset.
    factor = 1.0 if len(radii) == 1 else 2.0
    while True:
        pts, nrm, owner = [], [], []
        for m, (c, r) in enumerate(zip(centres, radii, strict=True)):
            n = fibonacci_sphere(max(int(np.ceil(factor * n_camera * area[m])), 4))
            p = c + r * n
            d = np.linalg.norm(p[:, None, :] - centres[None], axis=2)
            outside = np.all((d > radii * (1 + 1e-9)) | (np.arange(len(radii)) == m), axis=1)
            pts.append(p[outside]), nrm.append(n[outside])
            owner.append(np.full(outside.sum(), m))
        pts, nrm, owner = np.concatenate(pts), np.concatenate(nrm), np.concatenate(owner)
        if len(pts) >= n_camera:
            break
        factor *= 1.5 * n_camera / len(pts)
    if len(pts) > n_camera:
        keep = np.round(np.linspace(0, len(pts) - 1, n_camera)).astype(int)
        pts, nrm, owner = pts[keep], nrm[keep], owner[keep]
    fine, parent = light_grid.supersampled(supersample)
    visible = ~balls_block(pts, fine.normals, centres, radii, skip=owner)
    A = _accumulate(nrm, visible, fine, parent, light_grid.n_pix, albedo)
    info = {"centres": centres, "radii": radii, "albedo": albedo, "supersample": supersample}
    return Scene(name, A, pts, nrm, info)


def sphere_scene(light_grid, camera_nside=8, albedo=0.5, supersample=2):
    """Convex Lambertian unit sphere; camera pixels at the HEALPix centres of ``camera_nside``.

    The only shadowing is the sphere's own (the cosine clamp), so ``A[i, j]`` is
    ``(albedo/pi) * integral_j max(n_i . w, 0) dw``: a convolution on the sphere whose
    eigenvalue for spherical-harmonic band ``l`` is ``albedo/pi * 2 pi int_0^1 t P_l(t) dt``
    (Funk-Hecke), ``albedo * (1, 2/3, 1/4, 0, -1/24, 0, 1/64, ...)`` (Ramamoorthi & Hanrahan
    2001, Eq. 19 of "An efficient representation for irradiance environment maps").
    """
    cam = HealpixGrid(camera_nside)
    fine, parent = light_grid.supersampled(supersample)
    # Ray casting against the sphere itself blocks exactly the directions below the horizon.
    visible = ~balls_block(cam.normals * (1 + 1e-9), fine.normals, [[0.0, 0.0, 0.0]], [1.0])
    A = _accumulate(cam.normals, visible, fine, parent, light_grid.n_pix, albedo)
    info = {"centres": np.zeros((1, 3)), "radii": np.ones(1), "albedo": albedo,
            "camera_nside": camera_nside, "supersample": supersample}
    return Scene("sphere", A, cam.normals.copy(), cam.normals.copy(), info)


def _cone_quadrature(beta_rad, n_mu=4, n_phi=12):
    """Directions ``(n, 3)`` about +z within angle ``beta`` and their solid angles (sr).

    Gauss-Legendre in ``mu = cos(theta)`` on ``[cos beta, 1]`` times uniform azimuth: exact
    for integrands polynomial in ``mu`` such as the cosine factor.
    """
    t, wt = np.polynomial.legendre.leggauss(n_mu)
    lo = np.cos(beta_rad)
    mu = lo + (t + 1) * (1 - lo) / 2
    w_mu = wt * (1 - lo) / 2
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    s = np.sqrt(1 - mu**2)
    d = np.stack(np.broadcast_arrays(s[:, None] * np.cos(phi), s[:, None] * np.sin(phi),
                                     mu[:, None]), axis=-1).reshape(-1, 3)
    return d, np.repeat(w_mu, n_phi) * (2 * np.pi / n_phi)


def pinhole_scene(light_grid, pinhole_radius_deg=5.0, units_per_direction=1, albedo=0.5):
    """Double-pinhole camera units (Fig. 1a), ``units_per_direction`` per lighting pixel.

    A unit is a closed diffuse box: its back wall faces a round lighting pinhole of angular
    radius ``beta`` aimed at the centre of one lighting pixel; a second pinhole lets the
    camera see the wall. The rays from the wall through the lighting pinhole (a cone
    quadrature) are assigned to the lighting pixels they come from, so a pinhole that
    straddles a pixel boundary leaks into its neighbour. With the cone inside the pixel, the
    row is ``albedo/pi * int_cone cos = albedo * sin^2(beta)`` at that pixel: a scaled
    selection matrix.
    """
    beta = np.radians(pinhole_radius_deg)
    aim = np.tile(light_grid.normals, (int(units_per_direction), 1))
    d_local, w = _cone_quadrature(beta)
    frames = _frame(aim)  # (n_units, 3, 3): rows e_u, e_v, e_n
    rays = np.einsum("kc,uca->uka", d_local, frames)  # (n_units, n_rays, 3)
    cos = d_local[:, 2]  # the wall faces the pinhole: cosine w.r.t. the unit's axis
    pix = pixel_of(light_grid, rays)
    n_units = len(aim)
    A = np.zeros((n_units, light_grid.n_pix))
    np.add.at(A, (np.repeat(np.arange(n_units), len(w)), pix.ravel()),
              np.tile(albedo / np.pi * cos * w, n_units))
    info = {"pinhole_radius_deg": pinhole_radius_deg, "units_per_direction": units_per_direction,
            "albedo": albedo}
    return Scene("pinhole", A, np.zeros_like(aim), aim, info)


CUBE_FACES = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0.0]])


def coded_scene(light_grid, receivers_per_side=12, mask_height=4.0, max_zenith_deg=60.0,
                open_fraction=0.5, faces=6, albedo=0.5, supersample=4, seed=0):
    """Planar coded occluders over diffuse planes (Fig. 1b), ``faces`` units (1, 2 or 6).

    Lengths are in mask cells (cell size 1). A unit is a receiver plane with
    ``receivers_per_side**2`` camera samples spaced by one cell, under a random binary mask
    at height ``mask_height`` with exactly ``round(open_fraction * n_cells)`` open cells; the
    mask extends ``mask_height * tan(max_zenith)`` beyond the receivers, and the box walls stop
    rays that miss it. Units face +z, -z, +x, -x, +y, -y (the first ``faces`` of them): six
    units with a 60 degree field see every direction (none is more than 54.7 degrees from a
    cube face normal). A ray from a receiver in local direction ``(w_u, w_v, w_n)`` crosses
    the mask plane at ``(u + h w_u / w_n, v + h w_v / w_n)``.
    """
    if faces not in (1, 2, 6):
        raise ValueError(f"faces must be 1, 2 or 6, got {faces}")
    rng = np.random.default_rng(seed)
    n_r = int(receivers_per_side)
    half = n_r / 2 + mask_height * np.tan(np.radians(max_zenith_deg))
    n_cells = int(np.ceil(2 * half))
    half = n_cells / 2
    g = np.arange(n_r) - (n_r - 1) / 2
    uu, vv = (a.ravel() for a in np.meshgrid(g, g, indexing="ij"))
    fine, parent = light_grid.supersampled(supersample)
    rows, pts, nrm, masks = [], [], [], []
    for axis in CUBE_FACES[:faces]:
        mask = np.zeros(n_cells * n_cells, dtype=bool)
        mask[rng.permutation(mask.size)[: int(round(open_fraction * mask.size))]] = True
        mask = mask.reshape(n_cells, n_cells)
        eu, ev, en = _frame(axis)
        wu, wv, wn = fine.normals @ eu, fine.normals @ ev, fine.normals @ en
        up = wn > 1e-12
        t = mask_height / np.where(up, wn, 1.0)
        xu = uu[:, None] + (t * wu)[None, :] + half  # mask-plane coordinates from its corner
        xv = vv[:, None] + (t * wv)[None, :] + half
        inside = up & (xu >= 0) & (xu < n_cells) & (xv >= 0) & (xv < n_cells)
        iu = np.clip(xu.astype(int), 0, n_cells - 1)
        iv = np.clip(xv.astype(int), 0, n_cells - 1)
        visible = inside & mask[iu, iv]
        normal = np.broadcast_to(en, (len(uu), 3))
        rows.append(_accumulate(normal, visible, fine, parent, light_grid.n_pix, albedo))
        pts.append(uu[:, None] * eu + vv[:, None] * ev), nrm.append(normal), masks.append(mask)
    info = {"receivers_per_side": n_r, "mask_height": mask_height, "n_cells": n_cells,
            "max_zenith_deg": max_zenith_deg, "open_fraction": open_fraction, "faces": faces,
            "albedo": albedo, "supersample": supersample, "masks": masks}
    return Scene("coded", np.concatenate(rows), np.concatenate(pts), np.concatenate(nrm), info)


def random_balls(n_balls, radius_range=(0.2, 0.6), embed=0.2, seed=0):
    """A unit ball with ``n_balls`` smaller balls fused to it at random directions.

    A satellite of radius ``r`` sits at distance ``1 + (1 - 2 embed) r`` from the centre, so
    it is sunk ``embed`` of its diameter into the core: crevices between the balls and the
    core are what codes the lighting. Returns ``(centres (n+1, 3), radii (n+1,))``.
    """
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n_balls, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(*radius_range, size=n_balls)
    centres = np.concatenate([np.zeros((1, 3)), d * (1 + (1 - 2 * embed) * r)[:, None]])
    return centres, np.concatenate([[1.0], r])


def complex_scene(light_grid, n_balls=24, radius_range=(0.2, 0.6), embed=0.2, n_camera=768,
                  albedo=0.5, supersample=2, seed=0):
    """Complex self-occluding solid (Fig. 1c): :func:`random_balls`, ``n_balls`` the complexity.

    ``n_balls = 0`` is the convex sphere again.
    """
    centres, radii = random_balls(n_balls, radius_range, embed, seed)
    s = balls_scene(light_grid, centres, radii, n_camera, albedo, supersample, name="complex")
    s.info.update(n_balls=n_balls, radius_range=tuple(radius_range), embed=embed, seed=seed)
    return s
