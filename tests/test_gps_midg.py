"""MIDG II reader and solution: bytes written out by hand, pymap3d as the geodesy oracle, and
hypothesis for bad input (random bytes, truncation, bit flips, oversized counts, sync bursts)."""

from __future__ import annotations

import math
import struct

import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.gps import midg
from services.gps.config import GpsConfig
from services.gps.solution import GpsSolver, enu_yaw


def fletcher_rfc1145(data: bytes) -> tuple[int, int]:
    """RFC 1145 8-bit Fletcher written independently: A = Σ d_i, B = Σ (n − i)·d_i (mod 256)."""
    n = len(data)
    return sum(data) % 256, sum((n - i) * d for i, d in enumerate(data)) % 256


@given(st.binary(max_size=300))
def test_fletcher_matches_rfc1145(data):
    assert midg.fletcher(data) == fletcher_rfc1145(data)


def test_status_frame_bytes_by_hand():
    # STATUS: ts = 0x00010203 ms, status = INS (7) | NV valid (0x80), temperature 25.00 °C = 2500 = 0x09C4.
    payload = bytes([0x00, 0x01, 0x02, 0x03, 0x00, 0x87, 0x09, 0xC4])
    ck0, ck1 = fletcher_rfc1145(bytes([1, 8]) + payload)
    frame = bytes([0x81, 0xA1, 1, 8]) + payload + bytes([ck0, ck1])
    assert midg.encode_status(0x00010203, 7, gps_time=False) == frame
    (f,) = midg.MidgReader().feed(frame)
    st_ = midg.decode(f)
    assert st_ == midg.Status(66051, 0x87, 25.0) and st_.mode == 7


def test_gps_pv_lla_bytes_by_hand():
    # X = longitude, Y = latitude in 1e-7°, Z = altitude in cm, all big-endian (docs/midg2.md).
    det = (9 << 12) | (3 << 8) | 0x80 | 0x10 | (2 << 2)
    payload = (struct.pack(">IHH", 5000, 2100, det) + struct.pack(">iii", 554_900_000, 253_100_000, 1234)
               + struct.pack(">iii", 100, -200, 3) + struct.pack(">HHH", 150, 250, 10))
    body = bytes([20, 38]) + payload
    frame = b"\x81\xa1" + body + bytes(fletcher_rfc1145(body))
    (f,) = midg.MidgReader().feed(frame)
    g = midg.decode(f)
    assert isinstance(g, midg.GpsPv)
    assert (g.pos.x, g.pos.y, g.pos.z) == (55.49, 25.31, 12.34)
    assert (g.satellites, g.fix_type, g.fix_valid, g.week) == (9, 3, True, 2100)
    assert g.vel_m_s == (1.0, -2.0, 0.03) and g.pdop == 1.5 and g.pos_acc_m == 2.5


def test_nav_pv_details_and_nav_sensor_yaw():
    f = midg.encode_nav_pv(10, midg.Position("ECEF", 1.0, 2.0, 3.0), details=0x80)
    (fr,) = midg.MidgReader().feed(f)
    nav = midg.decode(fr)
    assert nav.pos.fmt == "ECEF" and not nav.pos_valid       # bit 7: position INVALID
    (fr,) = midg.MidgReader().feed(midg.encode_nav_sensor(10, -135.5, 1.25, -2.5))
    s = midg.decode(fr)
    assert (s.yaw_deg, s.pitch_deg, s.roll_deg) == (-135.5, 1.25, -2.5)
    assert math.isclose(sum(q * q for q in s.quat), 1.0, rel_tol=1e-6)


def test_wrong_payload_length_is_a_payload_error():
    with pytest.raises(midg.PayloadError):
        midg.decode(midg.Frame(midg.GPS_PV, b"\x00" * 37))
    assert midg.decode(midg.Frame(midg.IMU_DATA, b"\x00" * 5)) is None


# --- reader robustness -------------------------------------------------------------------

def some_frames(n: int) -> list[bytes]:
    out = []
    for k in range(n):
        out.append(midg.encode_nav_pv(k, midg.Position("LLA", 55.49 + k * 1e-6, 25.31, 3.0)))
        out.append(midg.encode_nav_sensor(k, 10.0 * k))
        out.append(midg.encode_status(k))
    return out


frames_st = st.integers(1, 4).map(some_frames)


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=600), frames_st)
def test_garbage_then_every_frame_recovered(garbage, frames):
    r = midg.MidgReader()
    r.feed(garbage)
    got = r.feed(b"".join(frames))
    # The garbage may end in a partial header that swallows the first frame's bytes only if it
    # pretends to be a frame; the reader must then reject it and still find every real frame.
    assert [midg.encode_frame(f.msg_id, f.payload) for f in got][-len(frames):] == frames


@settings(max_examples=50, deadline=None)
@given(frames_st)
def test_truncation_at_every_offset(frames):
    first, rest = frames[0], b"".join(frames[1:]) + midg.encode_status(999)
    for cut in range(len(first)):
        got = midg.MidgReader().feed(first[:cut] + rest)
        assert [midg.encode_frame(f.msg_id, f.payload) for f in got][-len(frames):] == frames[1:] + [
            midg.encode_status(999)]


@settings(max_examples=150, deadline=None)
@given(frames_st, st.data())
def test_bit_flip_rejected_next_frame_kept(frames, data):
    target = bytearray(frames[0])
    bit = data.draw(st.integers(0, len(target) * 8 - 1))
    target[bit // 8] ^= 1 << (bit % 8)
    r = midg.MidgReader()
    got = r.feed(bytes(target) + b"".join(frames[1:]) + midg.encode_status(7))
    encoded = [midg.encode_frame(f.msg_id, f.payload) for f in got]
    assert encoded[-1] == midg.encode_status(7)
    for fr in frames[1:]:
        assert fr in encoded
    if bit // 8 >= 2:   # a flip past the sync bytes corrupts the frame: Fletcher catches every 1-bit error
        assert frames[0] not in encoded


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 255), st.integers(1, 300), frames_st)
def test_oversized_counts_and_sync_bursts(count, burst, frames):
    # A fake header announcing `count` bytes, then a burst of sync bytes, then real frames.
    junk = b"\x81\xa1\x14" + bytes([count]) + b"\x81\xa1" * burst + b"\x81" * burst
    r = midg.MidgReader()
    got = r.feed(junk + b"".join(frames))
    assert [midg.encode_frame(f.msg_id, f.payload) for f in got][-len(frames):] == frames
    assert len(r._buf) <= 261


@settings(max_examples=100, deadline=None)
@given(st.lists(st.binary(max_size=80), max_size=10))
def test_random_chunks_never_raise(chunks):
    r = midg.MidgReader()
    solver = GpsSolver(GpsConfig())
    for c in chunks:
        for f in r.feed(c):
            try:
                msg = midg.decode(f)
            except midg.PayloadError:
                continue
            if msg is not None:
                solver.handle(msg, 0.0)


# --- solution ----------------------------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(st.floats(-60, 60), st.floats(-179, 179), st.floats(-100, 3000), st.floats(-0.01, 0.01),
       st.floats(-0.01, 0.01), st.floats(-50, 50), st.sampled_from(["LLA", "ECEF"]))
def test_enu_against_pymap3d(lat0, lon0, h0, dlat, dlon, dh, fmt):
    lat, lon, h = lat0 + dlat, lon0 + dlon, h0 + dh
    solver = GpsSolver(GpsConfig(origin=(lat0, lon0, h0)))
    if fmt == "LLA":
        pos = midg.Position("LLA", lon, lat, h)
    else:
        pos = midg.Position("ECEF", *pymap3d.geodetic2ecef(lat, lon, h))
    (f,) = midg.MidgReader().feed(midg.encode_nav_pv(1, pos))
    out = solver.handle(midg.decode(f), 0.0)
    e, n, u = pymap3d.geodetic2enu(lat, lon, h, lat0, lon0, h0)
    # Quantisation on the wire: 1e-7° (≤ 1.1 cm) and 1 cm.
    assert math.dist((out.enu.e_m, out.enu.n_m, out.enu.u_m), (e, n, u)) < 0.03
    assert out.fix.valid and out.enu.valid


def test_first_valid_fix_is_the_origin_and_enu_format():
    s = GpsSolver(GpsConfig())
    invalid = midg.decode(midg.MidgReader().feed(midg.encode_nav_pv(
        1, midg.Position("LLA", 55.0, 25.0, 0.0), details=midg.nav_details("LLA", pos_valid=False)))[0])
    out = s.handle(invalid, 0.0)
    assert out.fix is not None and not out.fix.valid and out.enu is None and s.frame is None
    good = midg.decode(midg.MidgReader().feed(midg.encode_nav_pv(2, midg.Position("LLA", 55.49, 25.31, 7.0)))[0])
    out = s.handle(good, 0.1)
    assert out.origin_set and (out.enu.e_m, out.enu.n_m, out.enu.u_m) == (0.0, 0.0, 0.0)
    # ENU wire format: metres about the (assumed common) reference → back to LLA.
    enu = midg.decode(midg.MidgReader().feed(midg.encode_nav_pv(3, midg.Position("ENU", 10.0, -20.0, 1.0)))[0])
    out = s.handle(enu, 0.2)
    assert (out.enu.e_m, out.enu.n_m, out.enu.u_m) == pytest.approx((10.0, -20.0, 1.0), abs=1e-6)
    lat, lon, h = pymap3d.enu2geodetic(10.0, -20.0, 1.0, 25.31, 55.49, 7.0)
    assert (out.fix.lat_deg, out.fix.lon_deg, out.fix.alt_m) == pytest.approx((lat, lon, h), abs=1e-9)


def test_source_selection_auto_falls_back_to_gps_pv():
    s = GpsSolver(GpsConfig(origin=(25.31, 55.49, 0.0)))
    gps = midg.decode(midg.MidgReader().feed(midg.encode_gps_pv(1, midg.Position("LLA", 55.49, 25.31, 0.0)))[0])
    nav = midg.decode(midg.MidgReader().feed(midg.encode_nav_pv(1, midg.Position("LLA", 55.49, 25.31, 0.0)))[0])
    assert s.handle(gps, 0.0).fix.source == "GPS_PV"          # nothing else yet
    assert s.handle(nav, 0.1).fix.source == "NAV_PV"
    assert s.handle(gps, 0.5).fix is None                     # NAV_PV is flowing
    out = s.handle(gps, 1.2)                                  # NAV_PV silent > 1 s
    assert out.fix.source == "GPS_PV" and out.fix.satellites == 8 and out.fix.fix_type == 3


def test_gps_pv_validity_from_fix_flags():
    s = GpsSolver(GpsConfig(origin=(25.31, 55.49, 0.0), position_source="GPS_PV"))
    for fix_type, fix_valid, expect in ((3, True, True), (2, True, True), (1, True, False), (3, False, False)):
        det = midg.gps_details("LLA", fix_type=fix_type, fix_valid=fix_valid)
        f = midg.MidgReader().feed(midg.encode_gps_pv(1, midg.Position("LLA", 55.49, 25.31, 0.0), details=det))[0]
        out = s.handle(midg.decode(f), 0.0)
        assert out.fix.valid is expect and out.enu.valid is expect


def test_heading_conversion_and_validity():
    # MIDG yaw clockwise from North; ENU yaw counter-clockwise from East.
    assert enu_yaw(0.0) == pytest.approx(math.pi / 2)         # facing North
    assert enu_yaw(90.0) == pytest.approx(0.0)                # facing East
    assert enu_yaw(180.0) == pytest.approx(-math.pi / 2)      # facing South
    assert enu_yaw(-90.0) == pytest.approx(math.pi)           # facing West
    assert enu_yaw(45.0) == pytest.approx(math.pi / 4)
    s = GpsSolver(GpsConfig())
    ns = midg.decode(midg.MidgReader().feed(midg.encode_nav_sensor(1, 90.0))[0])
    assert not s.handle(ns, 0.0).heading.valid                # no STATUS yet
    s.handle(midg.decode(midg.MidgReader().feed(midg.encode_status(1, mode=4))[0]), 0.0)
    assert not s.handle(ns, 0.0).heading.valid                # VG mode: yaw not GPS-aided
    s.handle(midg.decode(midg.MidgReader().feed(midg.encode_status(1, mode=7))[0]), 0.0)
    assert s.handle(ns, 0.0).heading.valid
