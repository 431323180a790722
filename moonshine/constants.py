"""Physical constants and body radii, in the units every module uses (km, s, W/m^2).

One home for the numbers that several modules need, as ``skyfield.constants`` is for
Skyfield; it imports nothing, so the transfer kernels on the workers can use it.
"""

#: Astronomical unit, km (IAU 2012 Resolution B2).
AU_KM = 149_597_870.700
#: Speed of light, km/s (SI definition).
C_KM_S = 299_792.458
#: Seconds per day (the Julian day of the ephemeris).
DAY_S = 86_400.0
#: Total solar irradiance at 1 AU, W/m^2 (Kopp & Lean 2011, GRL 38, L01706: 1360.8 +- 0.5).
SOLAR_FLUX_1AU = 1361.0
#: Nominal solar radius, km (IAU 2015 Resolution B3): 0.27 deg seen from 1 AU.
SUN_RADIUS_KM = 695_700.0

#: Mean radii, km (DESIGN.md: surfaces are spheres unless a config says otherwise; IAU
#: WGCCRE 2015 for Mars, 3389.50 km).
EARTH_RADIUS_KM = 6371.0
MOON_RADIUS_KM = 1737.4
MARS_RADIUS_KM = 3389.5
RADIUS_KM = {"earth": EARTH_RADIUS_KM, "moon": MOON_RADIUS_KM, "mars": MARS_RADIUS_KM}
