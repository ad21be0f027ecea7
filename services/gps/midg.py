"""MIDG II "mBin" binary protocol: framing, Fletcher checksum, payload codecs (no I/O).

Written from docs/midg2.md (the facts of the vendor message specification, firmware V2.2):

    0x81 0xA1 | ID (U1) | COUNT (U1) | payload (COUNT bytes) | CK0 | CK1      (length COUNT + 6)

CK0/CK1 are the 8-bit Fletcher checksum (RFC 1145) over ID, COUNT and the payload; every
multi-byte field is big-endian. :class:`MidgReader` is a streaming parser: feed it whatever the
port returned; it yields every intact frame and, on a bad checksum or garbage, rescans from the
byte after the failed sync byte, so it never loses the next good frame. The ``encode_*``
functions build the same frames (used by the device emulator and by tests).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from itertools import accumulate

SYNC0 = 0x81
SYNC1 = 0xA1
SYNC_PAIR = bytes((SYNC0, SYNC1))
HEADER_LEN = 4          # sync0, sync1, id, count
OVERHEAD = 6            # header + 2 checksum bytes ("Total length N + 6")

# Message IDs (docs/midg2.md, "Message IDs").
STATUS = 1
IMU_DATA = 2
IMU_MAG = 3
NAV_SENSOR = 10
NAV_PV = 12
NAV_HDG = 13
NAV_ACC = 15
GPS_PV = 20
ACK = 40
NACK = 41

# Payload lengths the spec fixes (docs/midg2.md tables).
PAYLOAD_LEN = {STATUS: 8, NAV_SENSOR: 39, NAV_PV: 29, GPS_PV: 38}
NAMES = {STATUS: "STATUS", IMU_DATA: "IMU_DATA", IMU_MAG: "IMU_MAG", NAV_SENSOR: "NAV_SENSOR", NAV_PV: "NAV_PV",
         NAV_HDG: "NAV_HDG", NAV_ACC: "NAV_ACC", GPS_PV: "GPS_PV", 21: "GPS_SVI", 22: "GPS_RAW", 23: "GPS_CLK",
         24: "GPS_EPH", 25: "TIM_UTC", 26: "TIM_ERR", 27: "TIM_PPS", 28: "TIM_TM", ACK: "ACK", NACK: "NACK",
         35: "CFG_SET", 99: "RESET"}

# Position formats (details bits 2–3): 0 ECEF, 1 ENU, 2 or 3 LLA.
FMT_ECEF = "ECEF"
FMT_ENU = "ENU"
FMT_LLA = "LLA"

_GPS_PV = struct.Struct(">IHHiiiiiiHHH")       # 38 bytes
_NAV_PV = struct.Struct(">IiiiiiiB")           # 29 bytes
_STATUS = struct.Struct(">IHh")                # 8 bytes
_NAV_SENSOR = struct.Struct(">IhhhhhhhhhiiiiB")  # 39 bytes
assert _GPS_PV.size == 38 and _NAV_PV.size == 29 and _STATUS.size == 8 and _NAV_SENSOR.size == 39


def fletcher(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """8-bit Fletcher checksum (RFC 1145) as the MIDG II computes it: (CK0, CK1)."""
    # Running sums: ck0 = Σ b (mod 256) and ck1 = Σ of the running ck0 values (mod 256), the same
    # as updating ck0 += b; ck1 += ck0 byte by byte.
    return sum(data) & 0xFF, sum(accumulate(data)) & 0xFF


def encode_frame(msg_id: int, payload: bytes) -> bytes:
    """One complete mBin frame."""
    if not 0 <= msg_id <= 255 or len(payload) > 255:
        raise ValueError(f"MIDG frame: id {msg_id} / payload length {len(payload)} out of range")
    body = bytes((msg_id, len(payload))) + payload
    ck0, ck1 = fletcher(body)
    return bytes((SYNC0, SYNC1)) + body + bytes((ck0, ck1))


@dataclass(frozen=True)
class Frame:
    msg_id: int
    payload: bytes

    @property
    def name(self) -> str:
        return NAMES.get(self.msg_id, f"ID{self.msg_id}")


@dataclass
class ReaderStats:
    frames: int = 0
    rejected: int = 0          # frames whose checksum failed
    bytes_skipped: int = 0     # bytes discarded while hunting for sync
    bytes_in: int = 0


@dataclass
class MidgReader:
    """Streaming mBin parser. ``feed(data)`` returns the frames completed by ``data``.

    Resynchronisation: a frame start is ``0x81 0xA1``; on a checksum failure the reader drops only
    the first sync byte and rescans, so a corrupted frame never hides the intact frame that follows
    it. A header whose COUNT does not match its (known) ID is rejected at once; a pending frame is
    abandoned as soon as a complete, checksum-valid frame of a known ID starts inside it (a
    truncated frame or a fake header never stalls the stream). The buffer never holds more than
    one maximal frame (261 bytes) plus what arrived in the last read.
    """

    stats: ReaderStats = field(default_factory=ReaderStats)
    _buf: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        self.stats.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[Frame] = []
        i = 0
        n = len(buf)
        while True:
            j = buf.find(SYNC0, i)
            if j < 0:
                self.stats.bytes_skipped += n - i
                i = n
                break
            self.stats.bytes_skipped += j - i
            i = j
            if n - i < 2:
                break
            if buf[i + 1] != SYNC1:
                self.stats.bytes_skipped += 1
                i += 1
                continue
            if n - i < HEADER_LEN:
                break
            msg_id, count = buf[i + 2], buf[i + 3]
            want = PAYLOAD_LEN.get(msg_id)
            if want is not None and count != want:   # a known ID with the wrong COUNT: not a frame
                self.stats.rejected += 1
                self.stats.bytes_skipped += 1
                i += 1
                continue
            end = i + OVERHEAD + count
            if end > n:
                k = self._complete_frame_inside(buf, i, n)
                if k < 0:
                    break  # wait for the rest
                # A complete, valid frame starts inside the pending one: the pending header was a
                # truncated frame (or garbage), so drop it now instead of stalling the stream.
                self.stats.rejected += 1
                self.stats.bytes_skipped += k - i
                i = k
                continue
            ck0, ck1 = fletcher(memoryview(buf)[i + 2:end - 2])
            if ck0 == buf[end - 2] and ck1 == buf[end - 1]:
                out.append(Frame(buf[i + 2], bytes(buf[i + 4:end - 2])))
                self.stats.frames += 1
                i = end
            else:
                self.stats.rejected += 1
                self.stats.bytes_skipped += 1
                i += 1  # rescan from the byte after the failed 0x81
        del buf[:i]
        return out

    @staticmethod
    def _complete_frame_inside(buf: bytearray, i: int, n: int) -> int:
        """Start of a complete frame of a known ID and length with a good checksum after ``i``, or −1."""
        k = buf.find(SYNC_PAIR, i + 1)
        while 0 <= k and k + HEADER_LEN <= n:
            want = PAYLOAD_LEN.get(buf[k + 2])
            end = k + OVERHEAD + buf[k + 3]
            if want is not None and buf[k + 3] == want and end <= n:
                ck0, ck1 = fletcher(memoryview(buf)[k + 2:end - 2])
                if ck0 == buf[end - 2] and ck1 == buf[end - 1]:
                    return k
            k = buf.find(SYNC_PAIR, k + 1)
        return -1


# --- payloads --------------------------------------------------------------------------------

def position_format(details: int) -> str:
    """Details bits 2–3: 0 ECEF, 1 ENU, 2 or 3 LLA (docs/midg2.md)."""
    code = (details >> 2) & 0x3
    return FMT_ECEF if code == 0 else FMT_ENU if code == 1 else FMT_LLA


def _format_bits(fmt: str) -> int:
    return {FMT_ECEF: 0, FMT_ENU: 1, FMT_LLA: 2}[fmt] << 2


@dataclass(frozen=True)
class Position:
    """A decoded position in its native format, SI units.

    LLA: x = longitude [deg], y = latitude [deg], z = altitude [m] (wire: 1e-7 deg, cm).
    ECEF / ENU: metres (wire: cm).
    """

    fmt: str
    x: float
    y: float
    z: float

    @staticmethod
    def from_wire(fmt: str, x: int, y: int, z: int) -> Position:
        if fmt == FMT_LLA:
            return Position(fmt, x / 1e7, y / 1e7, z / 100)
        return Position(fmt, x / 100, y / 100, z / 100)

    def to_wire(self) -> tuple[int, int, int]:
        if self.fmt == FMT_LLA:
            return round(self.x * 1e7), round(self.y * 1e7), round(self.z * 100)
        return round(self.x * 100), round(self.y * 100), round(self.z * 100)


@dataclass(frozen=True)
class GpsPv:
    """GPS_PV (ID 20): the receiver's own solution."""

    t_ms: int
    week: int
    details: int
    pos: Position
    vel_m_s: tuple[float, float, float]
    pdop: float
    pos_acc_m: float
    speed_acc_m_s: float

    @property
    def satellites(self) -> int:
        return (self.details >> 12) & 0xF

    @property
    def fix_type(self) -> int:
        return (self.details >> 8) & 0xF

    @property
    def fix_valid(self) -> bool:
        return bool(self.details & 0x10)

    @property
    def tow_valid(self) -> bool:
        return bool(self.details & 0x80)

    @property
    def enu_first_fix(self) -> bool:
        return bool(self.details & 0x01)


@dataclass(frozen=True)
class NavPv:
    """NAV_PV (ID 12): the INS-filtered solution."""

    t_ms: int
    pos: Position
    vel_m_s: tuple[float, float, float]
    details: int

    @property
    def pos_valid(self) -> bool:
        return not self.details & 0x80   # bit 7: position estimate INVALID

    @property
    def vel_valid(self) -> bool:
        return not self.details & 0x10   # bit 4: velocity estimate INVALID

    @property
    def enu_first_fix(self) -> bool:
        return bool(self.details & 0x01)


@dataclass(frozen=True)
class Status:
    """STATUS (ID 1)."""

    t_ms: int
    status: int
    temperature_c: float

    @property
    def mode(self) -> int:
        """Bits 0–3: 1 IMU, 2–6 VG stages, 7 INS."""
        return self.status & 0xF


@dataclass(frozen=True)
class NavSensor:
    """NAV_SENSOR (ID 10); angles in degrees, rates in deg/s, accelerations in g."""

    t_ms: int
    rates_deg_s: tuple[float, float, float]
    accel_g: tuple[float, float, float]
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    quat: tuple[float, float, float, float]
    flags: int


Decoded = GpsPv | NavPv | Status | NavSensor


class PayloadError(ValueError):
    """A frame whose checksum is good but whose payload does not fit its ID."""


def decode(frame: Frame) -> Decoded | None:
    """Decode the messages this driver uses (None for other IDs); PayloadError on a bad length."""
    want = PAYLOAD_LEN.get(frame.msg_id)
    if want is None:
        return None
    p = frame.payload
    if len(p) != want:
        raise PayloadError(f"{frame.name}: payload {len(p)} bytes, expected {want}")
    if frame.msg_id == GPS_PV:
        t, week, det, x, y, z, vx, vy, vz, pdop, pacc, sacc = _GPS_PV.unpack(p)
        return GpsPv(t, week, det, Position.from_wire(position_format(det), x, y, z),
                     (vx * 0.01, vy * 0.01, vz * 0.01), pdop * 0.01, pacc * 0.01, sacc * 0.01)
    if frame.msg_id == NAV_PV:
        t, x, y, z, vx, vy, vz, det = _NAV_PV.unpack(p)
        return NavPv(t, Position.from_wire(position_format(det), x, y, z), (vx * 0.01, vy * 0.01, vz * 0.01), det)
    if frame.msg_id == STATUS:
        t, st, temp = _STATUS.unpack(p)
        return Status(t, st, temp * 0.01)
    t, pr, qr, rr, ax, ay, az, yaw, pitch, roll, qw, qx, qy, qz, flags = _NAV_SENSOR.unpack(p)
    q = 2.0 ** -30
    return NavSensor(t, (pr * 0.01, qr * 0.01, rr * 0.01), (ax * 1e-3, ay * 1e-3, az * 1e-3), yaw * 0.01,
                     pitch * 0.01, roll * 0.01, (qw * q, qx * q, qy * q, qz * q), flags)


# --- encoders (emulator and tests) -----------------------------------------------------------

def _i4(v: float, what: str) -> int:
    iv = round(v)
    if not -2**31 <= iv < 2**31:
        raise ValueError(f"MIDG {what}: {v} does not fit I4")
    return iv


def _i2(v: float, what: str) -> int:
    iv = round(v)
    if not -2**15 <= iv < 2**15:
        raise ValueError(f"MIDG {what}: {v} does not fit I2")
    return iv


def _u2(v: float, what: str) -> int:
    iv = round(v)
    return min(max(iv, 0), 0xFFFF)


def gps_details(fmt: str, *, satellites: int = 8, fix_type: int = 3, fix_valid: bool = True, tow_valid: bool = True,
                week_valid: bool = True, differential: bool = False, vel_enu: bool = True,
                enu_first_fix: bool = False) -> int:
    """GPS_PV details bitfield (docs/midg2.md, GPS_PV)."""
    return ((min(max(satellites, 0), 15) << 12) | ((fix_type & 0xF) << 8) | (0x80 if tow_valid else 0)
            | (0x40 if week_valid else 0) | (0x20 if differential else 0) | (0x10 if fix_valid else 0)
            | _format_bits(fmt) | (0x02 if vel_enu else 0) | (0x01 if enu_first_fix else 0))


def nav_details(fmt: str, *, pos_valid: bool = True, vel_valid: bool = True, gps_time: bool = True,
                dgps: bool = False, vel_enu: bool = True, enu_first_fix: bool = False) -> int:
    """NAV_PV details byte (bit 7 position INVALID, bit 4 velocity INVALID)."""
    return ((0 if pos_valid else 0x80) | (0x40 if gps_time else 0) | (0x20 if dgps else 0)
            | (0 if vel_valid else 0x10) | _format_bits(fmt) | (0x02 if vel_enu else 0)
            | (0x01 if enu_first_fix else 0))


def encode_gps_pv(t_ms: int, pos: Position, vel_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0), *,
                  week: int = 0, details: int | None = None, pdop: float = 1.5, pos_acc_m: float = 2.5,
                  speed_acc_m_s: float = 0.1) -> bytes:
    det = gps_details(pos.fmt) if details is None else details
    x, y, z = pos.to_wire()
    payload = _GPS_PV.pack(t_ms & 0xFFFFFFFF, week & 0xFFFF, det & 0xFFFF, _i4(x, "PosX"), _i4(y, "PosY"),
                           _i4(z, "PosZ"), *(_i4(v * 100, "Vel") for v in vel_m_s), _u2(pdop * 100, "PDOP"),
                           _u2(pos_acc_m * 100, "pos acc"), _u2(speed_acc_m_s * 100, "speed acc"))
    return encode_frame(GPS_PV, payload)


def encode_nav_pv(t_ms: int, pos: Position, vel_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0), *,
                  details: int | None = None) -> bytes:
    det = nav_details(pos.fmt) if details is None else details
    x, y, z = pos.to_wire()
    payload = _NAV_PV.pack(t_ms & 0xFFFFFFFF, _i4(x, "PosX"), _i4(y, "PosY"), _i4(z, "PosZ"),
                           *(_i4(v * 100, "Vel") for v in vel_m_s), det & 0xFF)
    return encode_frame(NAV_PV, payload)


def encode_status(t_ms: int, mode: int = 7, *, nv_valid: bool = True, gps_time: bool = True, dgps: bool = False,
                  temperature_c: float = 25.0) -> bytes:
    st = (mode & 0xF) | (0x80 if nv_valid else 0) | (0x40 if gps_time else 0) | (0x20 if dgps else 0)
    return encode_frame(STATUS, _STATUS.pack(t_ms & 0xFFFFFFFF, st, _i2(temperature_c * 100, "temperature")))


def encode_nav_sensor(t_ms: int, yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0, *,
                      rates_deg_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
                      accel_g: tuple[float, float, float] = (0.0, 0.0, -1.0),
                      quat: tuple[float, float, float, float] | None = None, flags: int = 0) -> bytes:
    """NAV_SENSOR; yaw in degrees clockwise from North as the MIDG reports it, wrapped to ±180°."""
    yaw = (yaw_deg + 180.0) % 360.0 - 180.0
    if quat is None:
        quat = _quat_from_euler(yaw, pitch_deg, roll_deg)
    q = 2.0 ** 30
    payload = _NAV_SENSOR.pack(
        t_ms & 0xFFFFFFFF, *(_i2(r * 100, "rate") for r in rates_deg_s), *(_i2(a * 1000, "accel") for a in accel_g),
        _i2(yaw * 100, "yaw"), _i2(pitch_deg * 100, "pitch"), _i2(roll_deg * 100, "roll"),
        *(_i4(c * q, "quaternion") for c in quat), flags & 0xFF)
    return encode_frame(NAV_SENSOR, payload)


def _quat_from_euler(yaw_deg: float, pitch_deg: float, roll_deg: float) -> tuple[float, float, float, float]:
    """Aerospace ZYX (yaw-pitch-roll, NED body) Euler angles → unit quaternion (w, x, y, z)."""
    import math

    cy, sy = math.cos(math.radians(yaw_deg) / 2), math.sin(math.radians(yaw_deg) / 2)
    cp, sp = math.cos(math.radians(pitch_deg) / 2), math.sin(math.radians(pitch_deg) / 2)
    cr, sr = math.cos(math.radians(roll_deg) / 2), math.sin(math.radians(roll_deg) / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)
