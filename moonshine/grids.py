"""Surface grids: pixel centres, normals, solid angles and difference operators.

A grid discretizes a body's surface (or the sphere of lighting directions) into
pixels.  Every grid exposes the same attributes, so that transfer kernels,
priors and figures need not know which kind they are given:

``n_pix``
    number of pixels.
``lat_rad``, ``lon_rad``
    pixel-centre latitude and east longitude, radians, shape ``(n_pix,)``;
    longitude in ``[-pi, pi)``.
``normals``
    body-fixed outward unit normals of the pixel centres, ``(n_pix, 3)``.
``solid_angle``
    exact solid angle of each pixel on the unit sphere, steradians (they sum
    to ``4 pi``); the surface area of a pixel is ``solid_angle * R**2``.

Pixel order of the latitude-longitude grid is the one of DESIGN.md: row-major
over (latitude from north to south, longitude from -180 degrees eastward), so
``x.reshape(n_lat, n_lon)`` displays north up and west left.
"""

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

TAU = 2.0 * np.pi


def unit_vectors(lat_rad, lon_rad):
    """Body-fixed unit vectors ``(..., 3)`` for latitude and east longitude (radians)."""
    cl = np.cos(lat_rad)
    return np.stack([cl * np.cos(lon_rad), cl * np.sin(lon_rad), np.sin(lat_rad)], axis=-1)


def normalized(v):
    """``v / |v|`` along the last axis (directions from position differences)."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def great_circle_rad(normals_a, normals_b):
    """Great-circle angle (rad) between unit vectors ``(n, 3)`` and ``(m, 3)``: ``(n, m)``.

    ``2 asin(|a - b| / 2)`` (accurate at small angles, unlike ``acos`` of a dot).
    """
    diff = normals_a[:, None, :] - normals_b[None, :, :]
    return 2.0 * np.arcsin(np.clip(np.linalg.norm(diff, axis=-1) / 2.0, 0.0, 1.0))


def _edge_weights(i, j, solid_angle):
    """Prior weight of the difference between pixels i and j: inverse of their mean area.

    Normalized so that the mean pixel has weight 1 (the paper, Sec. 3.1: "a weighting
    in our prior model inversely proportional to pixel area").
    """
    mean = solid_angle.mean()
    return mean / (0.5 * (solid_angle[i] + solid_angle[j]))


def _difference_matrix(i, j, n_pix):
    """Sparse ``(n_edges, n_pix)`` matrix whose row e is ``x[j_e] - x[i_e]``."""
    n = len(i)
    rows = np.repeat(np.arange(n), 2)
    cols = np.stack([j, i], axis=1).ravel()
    vals = np.tile([1.0, -1.0], n)
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, n_pix))


@dataclass(frozen=True)
class LatLonGrid:
    """Equirectangular latitude-longitude grid of ``n_lon x n_lat`` pixels (n_lon >= 3)."""

    n_lon: int
    n_lat: int

    kind = "latlon"

    @property
    def n_pix(self):
        return self.n_lon * self.n_lat

    @property
    def shape(self):
        """Display shape ``(n_lat, n_lon)``."""
        return (self.n_lat, self.n_lon)

    @cached_property
    def lat_edges_rad(self):
        """Latitude edges from +pi/2 down to -pi/2, ``(n_lat + 1,)``."""
        return np.linspace(np.pi / 2, -np.pi / 2, self.n_lat + 1)

    @cached_property
    def lon_edges_rad(self):
        """Longitude edges from -pi eastward to +pi, ``(n_lon + 1,)``."""
        return np.linspace(-np.pi, np.pi, self.n_lon + 1)

    @cached_property
    def lat_rad(self):
        e = self.lat_edges_rad
        return np.repeat(0.5 * (e[:-1] + e[1:]), self.n_lon)

    @cached_property
    def lon_rad(self):
        e = self.lon_edges_rad
        return np.tile(0.5 * (e[:-1] + e[1:]), self.n_lat)

    @cached_property
    def normals(self):
        return unit_vectors(self.lat_rad, self.lon_rad)

    @cached_property
    def solid_angle(self):
        """Exact pixel solid angle, ``dlon * (sin(lat_top) - sin(lat_bottom))``, sr."""
        e = self.lat_edges_rad
        band = (TAU / self.n_lon) * (np.sin(e[:-1]) - np.sin(e[1:]))
        return np.repeat(band, self.n_lon)

    def neighbour_pairs(self):
        """Index pairs ``(i, j)`` of the east and south neighbour of every pixel.

        Longitude wraps around; latitude does not (no pair across a pole).
        """
        idx = np.arange(self.n_pix).reshape(self.shape)
        east_i, east_j = idx.ravel(), np.roll(idx, -1, axis=1).ravel()
        south_i, south_j = idx[:-1].ravel(), idx[1:].ravel()
        return np.concatenate([east_i, south_i]), np.concatenate([east_j, south_j])

    def differences(self):
        """First differences and their prior weights.

        Returns ``(D, w)``: ``D`` a scipy CSR matrix ``(n_edges, n_pix)`` of first
        differences along longitude (wrapping) and latitude, ``w`` ``(n_edges,)`` the
        weights, inversely proportional to the mean area of the two pixels.
        """
        i, j = self.neighbour_pairs()
        return _difference_matrix(i, j, self.n_pix), _edge_weights(i, j, self.solid_angle)

    def supersampled(self, factor):
        """The grid refined ``factor`` times in each direction, and its parent map.

        Returns ``(fine, parent)``: ``parent[k]`` is the index in this grid of fine
        pixel ``k``.  A kernel evaluated on ``fine`` and multiplied by the fine
        solid angles sums onto this grid with :func:`coarsen`.
        """
        factor = int(factor)
        fine = LatLonGrid(self.n_lon * factor, self.n_lat * factor)
        r = np.arange(fine.n_lat) // factor
        c = np.arange(fine.n_lon) // factor
        parent = (r[:, None] * self.n_lon + c[None, :]).ravel()
        return fine, parent

    def to_image(self, x):
        """Map values ``(..., n_pix)`` as an image ``(..., n_lat, n_lon)``, north up."""
        x = np.asarray(x)
        return x.reshape(x.shape[:-1] + self.shape)

    @property
    def extent_deg(self):
        """``(left, right, bottom, top)`` in degrees for ``matplotlib.imshow``."""
        return (-180.0, 180.0, -90.0, 90.0)

    def describe(self):
        return {"kind": self.kind, "n_lon": self.n_lon, "n_lat": self.n_lat}


@dataclass(frozen=True)
class HealpixGrid:
    """HEALPix equal-area grid (NESTED order, so children of a pixel are contiguous)."""

    nside: int

    kind = "healpix"

    @cached_property
    def _hp(self):
        from astropy_healpix import HEALPix

        return HEALPix(nside=self.nside, order="nested")

    @property
    def n_pix(self):
        return 12 * self.nside**2

    @cached_property
    def _lonlat(self):
        lon, lat = self._hp.healpix_to_lonlat(np.arange(self.n_pix))
        lon = np.asarray(lon.to_value("rad"))
        return np.asarray(lat.to_value("rad")), (lon + np.pi) % TAU - np.pi

    @property
    def lat_rad(self):
        return self._lonlat[0]

    @property
    def lon_rad(self):
        return self._lonlat[1]

    @cached_property
    def normals(self):
        return unit_vectors(self.lat_rad, self.lon_rad)

    @cached_property
    def solid_angle(self):
        return np.full(self.n_pix, 4.0 * np.pi / self.n_pix)

    def neighbour_pairs(self):
        """Unique pairs of pixels that share an edge or a corner (the 8-neighbourhood)."""
        with np.errstate(invalid="ignore"):  # astropy-healpix flags the missing neighbours
            nb = self._hp.neighbours(np.arange(self.n_pix))  # (8, n_pix), -1 where missing
        i = np.broadcast_to(np.arange(self.n_pix), nb.shape).ravel()
        j = nb.ravel()
        keep = (j >= 0) & (i < j)
        return i[keep], j[keep]

    def differences(self):
        """Neighbour differences ``(D, w)``; equal areas give equal weights."""
        i, j = self.neighbour_pairs()
        return _difference_matrix(i, j, self.n_pix), _edge_weights(i, j, self.solid_angle)

    def supersampled(self, factor):
        """The grid at ``nside * factor`` and its parent map (NESTED children are contiguous)."""
        factor = int(factor)
        if factor & (factor - 1):
            raise ValueError(f"HEALPix supersample must be a power of 2, got {factor}")
        fine = HealpixGrid(self.nside * factor)
        return fine, np.arange(fine.n_pix) // factor**2

    def to_image(self, x, n_lon=360, n_lat=180):
        """Resample ``(..., n_pix)`` onto a lat-lon image ``(..., n_lat, n_lon)`` for display."""
        import astropy.units as u

        img = LatLonGrid(n_lon, n_lat)
        pix = self._hp.lonlat_to_healpix(img.lon_rad * u.rad, img.lat_rad * u.rad)
        x = np.asarray(x)
        return x[..., pix].reshape(x.shape[:-1] + img.shape)

    @property
    def extent_deg(self):
        return (-180.0, 180.0, -90.0, 90.0)

    def describe(self):
        return {"kind": self.kind, "nside": self.nside}


def coarsen(values_fine, parent, n_pix):
    """Sum fine-pixel values ``(..., n_fine)`` onto their parents, ``(..., n_pix)``."""
    values_fine = np.asarray(values_fine)
    S = sp.csr_matrix(
        (np.ones(len(parent)), (np.arange(len(parent)), parent)), shape=(len(parent), n_pix)
    )
    flat = values_fine.reshape(-1, values_fine.shape[-1])
    return np.asarray(flat @ S).reshape(values_fine.shape[:-1] + (n_pix,))


def make_grid(kind, **params):
    """Build a grid from its config section: ``latlon`` (n_lon, n_lat) or ``healpix`` (nside)."""
    if kind == "latlon":
        return LatLonGrid(int(params["n_lon"]), int(params["n_lat"]))
    if kind == "healpix":
        return HealpixGrid(int(params["nside"]))
    raise ValueError(f"grid.kind: {kind!r} is not one of latlon, healpix")
