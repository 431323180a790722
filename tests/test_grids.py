"""Grids against hand cases and an independent geometry (pixel corners)."""

import numpy as np
import pytest

from moonshine.grids import HealpixGrid, LatLonGrid, great_circle_rad


def test_latlon_pixels_by_hand():
    """A 4 x 2 grid: centres at +-45 deg latitude and -135, -45, 45, 135 deg longitude,
    row-major from the north-west; each pixel covers a quarter of a hemisphere (pi/2 sr)."""
    g = LatLonGrid(4, 2)
    assert np.degrees(g.lat_rad).tolist() == pytest.approx([45] * 4 + [-45] * 4)
    assert np.degrees(g.lon_rad).tolist() == pytest.approx([-135, -45, 45, 135] * 2)
    assert g.solid_angle == pytest.approx(np.full(8, np.pi / 2))
    assert g.normals[1] == pytest.approx([0.5, -0.5, np.sqrt(0.5)])


def test_latlon_differences_by_hand():
    """3 x 3 grid: 9 east differences (wrapping) and 6 south ones (none across a pole).
    The middle band's pixels have sin(30 deg) - sin(-30 deg) = 1 against the polar
    bands' 1 - sin(30 deg) = 1/2 of 2 pi / 3, so with the mean pixel weighing 1 an
    east edge weighs 2/3 (middle) or 4/3 (polar bands) and a south edge 8/9."""
    g = LatLonGrid(3, 3)
    D, w = g.differences()
    D = D.toarray()
    edges = {(int(np.flatnonzero(r == -1)[0]), int(np.flatnonzero(r == 1)[0])): wt
             for r, wt in zip(D, w, strict=True)}
    east = {(0, 1), (1, 2), (2, 0), (3, 4), (4, 5), (5, 3), (6, 7), (7, 8), (8, 6)}
    south = {(0, 3), (1, 4), (2, 5), (3, 6), (4, 7), (5, 8)}
    assert set(edges) == east | south
    assert np.all(D.sum(axis=1) == 0)
    for (i, j), wt in edges.items():
        expected = 8 / 9 if (i, j) in south else (2 / 3 if i in (3, 4, 5) else 4 / 3)
        assert wt == pytest.approx(expected), (i, j)


def _corner_pairs(nside):
    """8-neighbour pairs of a NESTED HEALPix grid found from geometry alone: two pixels
    are neighbours when they share a corner (astropy-healpix's pixel boundaries)."""
    from astropy_healpix import HEALPix

    hp = HEALPix(nside=nside, order="nested")
    lon, lat = hp.boundaries_lonlat(np.arange(hp.npix), step=1)  # (n_pix, 4) corners
    lon, lat = lon.to_value("rad"), lat.to_value("rad")
    xyz = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], -1)
    owners = {}
    for p in range(hp.npix):
        for v in np.round(xyz[p], 9) + 0.0:  # + 0.0: -0.0 and 0.0 alike
            owners.setdefault(tuple(v), set()).add(p)
    pairs = set()
    for pix in owners.values():
        pairs |= {(a, b) for a in pix for b in pix if a < b}
    return pairs, lon, lat


@pytest.mark.parametrize("nside", [2, 4])
def test_healpix_neighbours_share_a_corner(nside):
    """The prior's pairs are the pixels sharing an edge or a corner, pixel centres are in
    their own corners' middle, all pixels are equal (4 pi / n_pix) and every difference
    joins two pixels no farther apart than about two pixel sizes."""
    g = HealpixGrid(nside)
    i, j = g.neighbour_pairs()
    pairs, lon, lat = _corner_pairs(nside)
    assert set(zip(i.tolist(), j.tolist(), strict=True)) == pairs
    corners = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], -1)
    centre = corners.mean(axis=1)
    centre /= np.linalg.norm(centre, axis=1, keepdims=True)
    assert np.max(np.linalg.norm(centre - g.normals, axis=1)) < 0.2 * np.sqrt(4 * np.pi / g.n_pix)
    assert g.solid_angle.sum() == pytest.approx(4 * np.pi)
    D, w = g.differences()
    assert w == pytest.approx(np.ones(len(i)))
    sep = np.arccos(np.clip(np.einsum("ij,ij->i", g.normals[i], g.normals[j]), -1, 1))
    assert sep.max() < 2.2 * np.sqrt(4 * np.pi / g.n_pix)
    assert np.all(np.abs(D).sum(axis=1) == 2)


def test_supersampled_parents_contain_their_children():
    """Every fine pixel's centre lies inside its parent (lat-lon edges; for HEALPix the
    NESTED children of pixel p are 4p .. 4p + 3, whose centres are nearest p's)."""
    g = LatLonGrid(6, 3)
    fine, parent = g.supersampled(4)
    lat, lon = fine.lat_rad, fine.lon_rad
    row, col = parent // g.n_lon, parent % g.n_lon
    assert np.all((lat < g.lat_edges_rad[row]) & (lat > g.lat_edges_rad[row + 1]))
    assert np.all((lon > g.lon_edges_rad[col]) & (lon < g.lon_edges_rad[col + 1]))
    h = HealpixGrid(2)
    hf, hparent = h.supersampled(2)
    nearest = np.argmax(hf.normals @ h.normals.T, axis=1)
    assert np.array_equal(hparent, nearest)


def test_great_circle_distances_closed_form():
    grid = LatLonGrid(8, 4)
    d = great_circle_rad(grid.normals, grid.normals)
    # Neighbours along a latitude circle: cos d = sin^2 lat + cos^2 lat cos dlon.
    lat, dlon = grid.lat_rad[0], 2 * np.pi / 8
    assert np.isclose(d[0, 1], np.arccos(np.sin(lat) ** 2 + np.cos(lat) ** 2 * np.cos(dlon)))
    # Antipodes: pixel (row r, col c) and (row n_lat-1-r, col c+4) are 180 degrees apart.
    assert np.isclose(d[0, 3 * 8 + 4], np.pi)
    np.testing.assert_allclose(np.diag(d), 0.0, atol=1e-12)

