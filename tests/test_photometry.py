"""Photometry files, magnitudes and the Mars phase law, against published numbers and
independent integrals."""

import math

import numpy as np
import pytest
from scipy import integrate

from moonshine import photometry as P
from moonshine.datasets import MARS_BANDS

GOOD = "1963-02-04T21:30:00Z,le-houga,V,-1.350,,0.0098"


def write(tmp_path, lines, name="phot.csv"):
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


# --- magnitudes ------------------------------------------------------------------------


def test_solar_v_magnitude_from_willmer():
    """Willmer (2018, ApJS 236, 47): M_V(Sun) = 4.81, M_B = 5.44 (Vega).  At 1 AU,
    m = M + 5 log10(1 AU / 10 pc), the AU/pc ratio taken from astropy's constants."""
    from astropy import units as u

    modulus = 5 * math.log10((1 * u.au).to_value(u.pc) / 10.0)
    assert P.SOLAR_MAGNITUDES["V"] == pytest.approx(4.81 + modulus, abs=1e-4)
    assert P.SOLAR_MAGNITUDES["B"] == pytest.approx(5.44 + modulus, abs=1e-4)
    # The Sun itself, at 1 AU, has relative flux 1.
    assert P.magnitude_to_flux(P.SOLAR_MAGNITUDES["V"], "V") == pytest.approx(1.0)
    assert set(P.SOLAR_MAGNITUDES) == set(MARS_BANDS)


def test_solar_colours_match_the_solar_twins():
    """The Sun's colours measured on solar twins (Ramirez et al. 2012, ApJ 752, 5):
    B - V = 0.653, U - B = 0.166 +- 0.022, V - Rc = 0.352, V - Ic = 0.702.  Through those
    as anchors (U 365, B 445, V 551, Rc 658, Ic 806 nm; constant beyond), every band's
    solar magnitude relative to V agrees to 0.05 mag (Willmer's B - V is 0.63); a colour
    of the wrong sign is 0.3 mag or more off."""
    from moonshine.datasets import MARS_BAND_TABLE

    nm = [365.0, 445.0, 551.0, 658.0, 806.0]
    colour = [0.653 + 0.166, 0.653, 0.0, -0.352, -0.702]  # m_band - m_V
    for band, (wavelength, _, _) in MARS_BAND_TABLE.items():
        expected = np.interp(wavelength, nm, colour)
        got = P.SOLAR_MAGNITUDES[band] - P.SOLAR_MAGNITUDES["V"]
        assert got == pytest.approx(expected, abs=0.05), band


def test_magnitude_round_trip_and_relative_error():
    """5 magnitudes are a factor of 100 (Pogson); 0.0098 mag is 0.90% (the paper's 0.9%):
    the exact 1 - 10**(-0.4 * 0.0098) = 0.899%, the first-order 0.4 ln10 * 0.0098 = 0.902%."""
    f = P.magnitude_to_flux(np.array([-1.0, 4.0]), "V")
    assert f[0] / f[1] == pytest.approx(100.0)
    assert P.flux_to_magnitude(f, "V") == pytest.approx([-1.0, 4.0])
    assert P.MAG_TO_REL * 0.0098 == pytest.approx(1 - 10 ** (-0.4 * 0.0098), rel=0.01)


# --- the loader's error cases, each with its line number --------------------------------


BAD_CASES = [  # (row, expected reason fragment)
    ("1963-02-31T21:30:00Z,le-houga,V,-1.35,,0.0098", "utc '1963-02-31T21:30:00Z'"),
    ("1850-01-01T00:00:00Z,le-houga,V,-1.35,,0.0098", "the whole years of the DE421"),
    ("1963-02-04T21:30:00Z,pic-du-midi,V,-1.35,,0.0098", "unknown observatory 'pic-du-midi'"),
    ("1963-02-04T21:30:00Z,le-houga,R,-1.35,,0.0098", "unknown band 'R'"),
    ("1963-02-04T21:30:00Z,le-houga,B,,-2e-11,1e-13", "flux -2e-11 must be > 0"),
    ("1963-02-04T21:30:00Z,le-houga,B,,0,1e-13", "flux 0 must be > 0"),
    ("1963-02-04T21:31:00Z,le-houga,B,,1800,10", "flux 1800 is not below the Sun's at 1 AU"),
    ("1963-02-04T21:32:00Z,le-houga,B,,2e-11,0.0098", "more than the value itself (relative "
     "4.9e+08); it is in flux units (F / F_sun), not magnitudes"),
    ("1963-02-04T21:33:00Z,le-houga,B,-1.35,,5", "more than the value itself (relative 4.61); "
     "it is in magnitudes"),
    ("1963-02-04,le-houga,V,-1.35,,0.0098", "utc '1963-02-04' has no time of day"),
    ('1963-02-04T21:34:00Z,le-houga,V,"-1.35,,0.0098', "unreadable CSV: unexpected end of data"),
    ("1963-02-04T21:30:00Z,le-houga,U,-1.35,,0", "uncertainty 0 must be > 0"),
    ("1963-02-04T21:30:00Z,le-houga,730nm,-1.35,,-0.01", "uncertainty -0.01 must be > 0"),
    ("1963-02-04T21:30:00Z,le-houga,607nm,-1.35,,", "uncertainty is required"),
    ("1963-02-04T21:30:00Z,le-houga,V,-1.35,,1e-12", "uncertainty 1e-12 is below 1e-06 of the"),
    ("1963-02-04T21:30:00Z,le-houga,U,,,1e-12", "uncertainty 1e-12 is below 1e-06 of the"),
    ("1963-02-04T21:30:00Z,le-houga,B,,2e-11,1e-20", "uncertainty 1e-20 is below 1e-06 of the"),
    ("1963-02-04T21:30:00Z,le-houga,552nm,abc,,0.01", "magnitude 'abc' is not a number"),
    ("1963-02-04T21:30:00Z,le-houga,501nm,-1.3,2e-11,0.01", "magnitude or flux, not both"),
    ("1963-02-04T21:30:00Z,le-houga,457nm,-1.3,0.01", "expected 6 fields, got 5"),
    ("1963-02-04T21:30:00Z,Le Houga,V,-1.34,,0.0098", "repeats line 5"),
    ("1963-02-04T21:35:00Z,le-houga,V,-1_35,,0.0098", "magnitude '-1_35' is not a number"),
    ("1963-02-04T21:36:00Z,le-houga,V,-26.9,,0.0098", "magnitude -26.9 is not fainter than "
     "the Sun's at 1 AU (V -26.76)"),
    ("0001-01-01T00:30:00+01:00,le-houga,V,-1.35,,0.0098", "the whole years of the DE421"),
]


def bad_file(tmp_path):
    # \f and U+2028 end no line (str.splitlines would shift the numbers below)
    lines = ["# a comment\f with a form feed\u2028 and a line separator", "",
             "utc,observatory,band,magnitude,flux,uncertainty",
             "1963-02-04T21:30:00Z,boyden,V,-1.36,,0.0098",  # line 4
             GOOD.replace("-1.350,", "-1.350,"),  # line 5
             "1963-02-04T21:30:00Z,le-houga,315nm,,,",  # line 6: a gap, not an error
             "1963-02-05T21:30:00Z,le-houga,V,,1.0e-10,1e-12"]  # line 7: a flux row
    lines += [row for row, _ in BAD_CASES]  # lines 8 on
    return write(tmp_path, lines), {8 + i: why for i, (_, why) in enumerate(BAD_CASES)}


def test_bad_rows_are_reported_with_their_line_numbers(tmp_path):
    path, expected = bad_file(tmp_path)
    phot = P.read_photometry(path, MARS_BANDS)
    got = dict(phot.problems)
    assert sorted(got) == sorted(expected)
    for line, why in expected.items():
        assert why in got[line], (line, got[line])
    assert list(phot.line) == [4, 5, 6, 7]
    assert list(phot.observatory) == ["boyden", "le-houga", "le-houga", "le-houga"]
    s = phot.summary()
    n = len(BAD_CASES)
    assert (s["n_rows"], s["n_measured"], s["n_missing"], s["n_bad"]) == (4 + n, 3, 1, n)
    assert phot.messages(1) == [f"{path}:8: {got[8]}"]


def test_rows_the_conversion_cannot_hold_are_bad_rows(tmp_path):
    """The pipeline's bands include gray and RGB, which have no solar magnitude; absurd
    magnitudes would overflow or vanish as fluxes; an overlong field breaks the csv
    module.  Each is a bad row with its line (the header's is a refusal)."""
    from moonshine.scene import band_names

    rows = ["1963-02-04T21:30:00Z,le-houga,gray,1.0,,0.01",
            "1963-02-04T21:30:00Z,le-houga,R,1.0,,0.01",
            "1963-02-04T21:30:00Z,le-houga,V,-1000,,0.01",
            "1963-02-04T21:30:00Z,le-houga,B,1e308,,0.01",
            "1963-02-04T21:30:00Z,le-houga,U,-1.3,," + "9" * 200_000,
            "1963-02-04T21:30:00Z,le-houga,gray,,1e-10,1e-12"]  # a flux in gray is fine
    path = write(tmp_path, ["utc,observatory,band,magnitude,flux,uncertainty", *rows])
    with np.errstate(all="raise"):
        phot = P.read_photometry(path, band_names("mars"))
    got = dict(phot.problems)
    assert sorted(got) == [2, 3, 4, 5, 6] and list(phot.line) == [7]
    assert "band gray has no solar magnitude" in got[2] and "band r has no" in got[3]
    assert "magnitude -1000 is outside -27 to 40" in got[4] and "1e+308 is outside" in got[5]
    assert "unreadable CSV: field larger than field limit" in got[6]
    with pytest.raises(P.PhotometryError, match=r"phot.csv:1: unreadable header"):
        P.read_photometry(write(tmp_path, ["utc,band," + "x" * 200_000]), MARS_BANDS)


def test_strict_refuses_the_file_naming_the_lines(tmp_path):
    path, expected = bad_file(tmp_path)
    with pytest.raises(P.PhotometryError, match=f"{len(expected)} bad row") as info:
        P.read_photometry(path, MARS_BANDS, strict=True)
    for line in sorted(expected)[:10]:
        assert f"line {line}:" in str(info.value)
    assert f"and {len(expected) - 10} more" in str(info.value)


def test_values_become_relative_fluxes(tmp_path):
    """m -> F/F_sun = 10**(-0.4 (m - m_sun)); sigma_F = 0.4 ln10 F sigma_m; flux rows as is."""
    path, _ = bad_file(tmp_path)
    phot = P.read_photometry(path, MARS_BANDS)
    f_v = 10 ** (-0.4 * (-1.36 - (4.81 - 31.5721)))
    assert phot.flux[0] == pytest.approx(f_v, rel=1e-3)
    assert phot.sigma[0] == pytest.approx(0.4 * math.log(10) * 0.0098 * f_v, rel=1e-3)
    assert np.isnan(phot.flux[2]) and np.isnan(phot.sigma[2])
    assert (phot.flux[3], phot.sigma[3]) == (1.0e-10, 1e-12)
    assert phot.rel_sigma[3] == pytest.approx(0.01)


def test_window_rows_are_counted_not_dropped(tmp_path):
    from datetime import datetime, timezone

    path, _ = bad_file(tmp_path)
    span = (datetime(1963, 2, 5, tzinfo=timezone.utc), datetime(1963, 3, 1, tzinfo=timezone.utc))
    phot = P.read_photometry(path, MARS_BANDS, span=span)
    assert list(phot.line) == [7] and phot.outside == [4, 5, 6]


@pytest.mark.parametrize("header, fragment", [
    ("utc,observatory,band,uncertainty", "lacks magnitude or flux: it must name the columns"),
    ("utc,observatory,band,magnitude", "lacks uncertainty: it must name"),
    ("utc,observatory,band,magnitude,magnitude,uncertainty", "repeats a column"),
])
def test_bad_header_is_refused_with_its_line(tmp_path, header, fragment):
    path = write(tmp_path, ["# header below", header, GOOD])
    with pytest.raises(P.PhotometryError, match=f":2: .*{fragment}"):
        P.read_photometry(path, MARS_BANDS)


def test_missing_file_and_empty_file(tmp_path):
    with pytest.raises(P.PhotometryError, match="no such photometry file"):
        P.read_photometry(tmp_path / "nope.csv", MARS_BANDS)
    with pytest.raises(P.PhotometryError, match="no header line"):
        P.read_photometry(write(tmp_path, ["# only a comment"]), MARS_BANDS)


def test_extra_columns_are_listed_and_write_read_round_trip(tmp_path):
    path = write(tmp_path, ["utc,observatory,band,magnitude,uncertainty,airmass",
                            "1965-03-09T20:00:00Z,BOYDEN,v,-1.0,0.01,1.2"])
    phot = P.read_photometry(path, MARS_BANDS)
    assert phot.ignored_columns == ["airmass"] and list(phot.band) == ["V"]
    out = P.write_photometry(tmp_path / "w.csv", [("1965-03-09T20:00:00Z", "boyden", "V", -1.0,
                                                   0.01), ("1965-03-09T20:00:00Z", "boyden",
                                                           "B", None, None)])
    back = P.read_photometry(out, MARS_BANDS)
    assert back.flux[0] == pytest.approx(phot.flux[0]) and np.isnan(back.flux[1])


# --- phase law -----------------------------------------------------------------------------


def test_mallama_hilton_law():
    """Mallama & Hilton (2018): V(1,0) = -1.601; about 0.7 mag fainter at 40 deg
    (0.02267 * 40 - 0.0001302 * 1600 = 0.6985); valid to 50 deg."""
    assert P.mars_v_phase(0.0) == pytest.approx(-1.601)
    assert P.mars_v_phase(40.0) - P.mars_v_phase(0.0) == pytest.approx(0.6985, abs=1e-4)
    with pytest.raises(ValueError, match="0..50 deg"):
        P.mars_v_phase(55.0)


def minnaert_phase_quad(a_deg, k):
    """Uniform Minnaert sphere, disk-integrated, over its zero-phase value, by quadrature.

    With s at longitude 0 and o at longitude a in the equator plane, a normal at
    latitude t, longitude p has s.n = cos t cos p and o.n = cos t cos(p - a); the
    integrand 0.5 (s.n o.n)^k cos t separates, the latitude factor cancels, and
    Phi(a) = int_{a-pi/2}^{pi/2} (cos p cos(p - a))^k dp / int_{-pi/2}^{pi/2} cos^2k p dp.
    """
    a = math.radians(a_deg)
    num = integrate.quad(lambda p: (math.cos(p) * math.cos(p - a)) ** k, a - math.pi / 2,
                         math.pi / 2, epsabs=1e-13)[0]
    den = integrate.quad(lambda p: math.cos(p) ** (2 * k), -math.pi / 2, math.pi / 2,
                         epsabs=1e-13)[0]
    return num / den


@pytest.mark.parametrize("a_deg", [10.0, 25.0, 40.0])
def test_corrected_uniform_mars_follows_the_law(a_deg):
    """factor(a) * Phi_Minnaert(a) = 10**(-0.4 (V(1,a) - V(1,0))) with Phi by quadrature."""
    law = 10 ** (-0.4 * (0.02267 * a_deg - 0.0001302 * a_deg**2))
    got = P.phase_correction(a_deg, "mallama-hilton-2018", "minnaert", {"k": 0.72})
    assert got * minnaert_phase_quad(a_deg, 0.72) == pytest.approx(law, rel=2e-4)
    assert P.phase_correction(0.0) == pytest.approx(1.0)
    assert P.phase_correction(np.array([5.0, 30.0]), None).tolist() == [1.0, 1.0]


def test_lambert_disk_phase_function():
    """Lambert's law (Russell 1916; VALIDATION.md): (sin a + (pi - a) cos a) / pi."""
    a = np.radians([0.0, 20.0, 45.0, 80.0])
    law = (np.sin(a) + (np.pi - a) * np.cos(a)) / np.pi
    assert P.disk_phase_function(np.degrees(a), "lambert") == pytest.approx(law, abs=1e-4)


def test_times_may_use_lower_case_and_offsets(tmp_path):
    """RFC 3339 allows 't' and 'z'; an offset is converted; a space may stand for 'T'."""
    rows = ["utc,observatory,band,flux,uncertainty",
            "1963-02-04t21:30:00z,le-houga,V,1e-10,1e-12",
            "1963-02-04T23:30:00+02:00,le-houga,B,1e-10,1e-12",
            "1963-02-04 21:30,le-houga,U,1e-10,1e-12"]
    phot = P.read_photometry(write(tmp_path, rows), MARS_BANDS, strict=True)
    assert len({t.isoformat() for t in phot.utc}) == 1
    assert phot.utc[0].isoformat() == "1963-02-04T21:30:00+00:00"


def test_sites_beyond_the_built_in_ones(tmp_path):
    """An observatory the experiment names (observations.sites) is accepted, matched as
    the built-in ones are; without it the row names the setting."""
    rows = ["utc,observatory,band,flux,uncertainty",
            "1963-02-04T21:30:00Z,Pic du Midi,V,1e-10,1e-12"]
    path = write(tmp_path, rows)
    assert list(P.read_photometry(path, MARS_BANDS, sites=("pic-du-midi",)).observatory) == [
        "pic-du-midi"]
    (line, why), = P.read_photometry(path, MARS_BANDS).problems
    assert line == 2 and why.endswith("name others in observations.sites)")


def test_a_file_that_is_not_utf8_is_refused_naming_the_line(tmp_path):
    path = tmp_path / "phot.csv"
    path.write_bytes("utc,observatory,band,magnitude,uncertainty,notes\n"
                     "1963-02-04T21:30:00Z,le-houga,V,-1.35,0.0098,dégagé\n".encode("cp1252"))
    with pytest.raises(P.PhotometryError, match=r"phot.csv:2: byte 0xe9 is not UTF-8: save"):
        P.read_photometry(path, MARS_BANDS)


def test_a_byte_order_mark_does_not_shift_the_bad_byte(tmp_path):
    path = tmp_path / "phot.csv"
    path.write_bytes(b"\xef\xbb\xbfutc,observatory,band,magnitude,uncertainty\n"
                     b"1963-02-04T21:30:00Z,le-houga,V,-1.35,0.0098\n\xe9,,,\n")
    with pytest.raises(P.PhotometryError, match=r"phot.csv:3: byte 0xe9 is not UTF-8"):
        P.read_photometry(path, MARS_BANDS)


def test_suspect_rows_by_hand():
    """Ten rows of disk albedo 0.20 +- 0.01 (flux over the uniform planet's) and one of
    0.41 (a magnitude's sign slip doubles a flux): only that one is suspect, unless its
    own uncertainty makes it unremarkable.  The albedo is read against each row's
    uniform-planet flux, so distance (the uniform flux) does not matter."""
    uniform = np.linspace(1.0, 3.0, 11)
    albedo = np.array([0.19, 0.21, 0.2, 0.2, 0.19, 0.21, 0.2, 0.41, 0.2, 0.21, 0.19])
    flux = (albedo * uniform)[None]
    sigma = 0.001 * flux
    (b, r, a, med, z), = P.suspect_rows(flux, sigma, uniform)
    assert (b, r) == (0, 7) and a == pytest.approx(0.41) and med == pytest.approx(0.2)
    assert z == pytest.approx(0.21 / (1.4826 * 0.01))
    sigma[0, 7] = 0.1 * flux[0, 7]  # 0.041 in albedo: 0.21 is 5.1 of those, still suspect
    assert len(P.suspect_rows(flux, sigma, uniform)) == 1
    sigma[0, 7] = 0.3 * flux[0, 7]
    assert P.suspect_rows(flux, sigma, uniform) == []
    assert P.suspect_rows(flux[:, :4], sigma[:, :4], uniform[:4]) == []  # too few to judge


def test_band_names_match_exactly_before_ignoring_case(tmp_path):
    """RGB ``b`` and Johnson ``B`` in one experiment: each row keeps its own band."""
    rows = ["utc,observatory,band,flux,uncertainty"] + [
        f"1963-02-04T21:{m:02d}:00Z,le-houga,{b},1e-10,1e-12"
        for m, b in enumerate(["b", "B", "v", "V"])]
    phot = P.read_photometry(write(tmp_path, rows), ["b", "B", "V"])
    assert list(phot.band) == ["b", "B", "V", "V"]
    mag = ["utc,observatory,band,magnitude,uncertainty", "1963-02-04T21:30:00Z,le-houga,b,1,0.01"]
    (_, why), = P.read_photometry(write(tmp_path, mag), ["b", "B", "V"]).problems
    assert why.endswith("; Johnson B is written B)")
    with pytest.raises(P.PhotometryError, match=r"unknown band 'g' \(one of b, B, V\)"):
        P.read_photometry(write(tmp_path, rows[:1] + [rows[1].replace(",b,", ",g,")]),
                          ["b", "B", "V"], strict=True)


def test_the_example_file_holds_the_twins_values():
    """data_small/photometry-example.csv quotes rows of the simulated twin
    (mars-1963-65.csv): each of its measurements, magnitude or flux, is the twin's flux
    at that time, site and band (the flux row to its 4 digits)."""
    from pathlib import Path

    data = Path(__file__).resolve().parents[1] / "data_small"
    example = P.read_photometry(data / "photometry-example.csv", MARS_BANDS, strict=True)
    twin = P.read_photometry(data / "mars-1963-65.csv", MARS_BANDS, strict=True)
    index = {(u, o, b): k for k, (u, o, b) in enumerate(zip(twin.utc, twin.observatory,
                                                             twin.band, strict=True))}
    measured = np.flatnonzero(np.isfinite(example.flux))
    assert len(measured) == 5
    for k in measured:
        j = index[(example.utc[k], example.observatory[k], example.band[k])]
        assert example.flux[k] == pytest.approx(twin.flux[j], rel=5e-4)
        assert example.sigma[k] == pytest.approx(twin.sigma[j], rel=5e-3)
