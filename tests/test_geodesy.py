import math

import pymap3d
from hypothesis import given, settings
from hypothesis import strategies as st

from common import geodesy as g


def test_sanity_point():
    assert g.lla_to_ecef(0, 0, 0) == (6378137.0, 0.0, 0.0)
    assert abs(g.B - 6356752.314245) < 1e-6


@settings(max_examples=200, deadline=None)
@given(st.floats(-89.9, 89.9), st.floats(-179.9, 179.9), st.floats(-500, 5000))
def test_against_pymap3d(lat, lon, alt):
    x, y, z = g.lla_to_ecef(lat, lon, alt)
    ox, oy, oz = pymap3d.geodetic2ecef(lat, lon, alt)
    assert math.dist((x, y, z), (ox, oy, oz)) < 1e-6
    lat2, lon2, alt2 = g.ecef_to_lla(x, y, z)
    assert abs(lat2 - lat) < 1e-9 and abs(alt2 - alt) < 1e-4
    assert abs((lon2 - lon + 180) % 360 - 180) < 1e-9


@settings(max_examples=200, deadline=None)
@given(st.floats(-1000, 1000), st.floats(-1000, 1000), st.floats(-20, 20))
def test_enu_round_trip_against_pymap3d(e, n, u):
    f = g.DEFAULT_ORIGIN
    lat, lon, alt = f.enu_to_lla(e, n, u)
    oe, on, ou = pymap3d.geodetic2enu(lat, lon, alt, f.lat0_deg, f.lon0_deg, f.alt0_m)
    assert math.dist((e, n, u), (oe, on, ou)) < 1e-5
    assert math.dist(f.lla_to_enu(lat, lon, alt), (e, n, u)) < 1e-5
