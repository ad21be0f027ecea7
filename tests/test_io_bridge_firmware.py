"""The Arduino firmware: it builds with Debian's arduino-mk and fits the Mega 2560; its C codec,
compiled for the host, agrees with the Python codec on the shared golden vectors."""

from __future__ import annotations

import dataclasses
import json
import random
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from services.io_bridge import protocol as proto
from tests.conftest import ROOT

FIRMWARE = ROOT / "services" / "io_bridge" / "firmware"
GOLDEN = json.loads((Path(__file__).parent / "data" / "io_bridge_golden.json").read_text())
FLASH_MAX = 253952   # 256 KiB minus the 8 KiB bootloader section
RAM_MAX = 8192


def test_firmware_builds_and_fits_the_mega():
    if shutil.which("make") is None:
        pytest.fail("`make` is not installed: it is needed to build the firmware (apt-get install make)")
    r = subprocess.run(["make", "-s", "firmware"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, ("`make firmware` failed (the target apt-installs arduino-mk arduino-core-avr "
                               f"gcc-avr avr-libc when missing; is apt available?):\n{r.stdout[-2000:]}\n"
                               f"{r.stderr[-2000:]}")
    elf = FIRMWARE / "build-mega-atmega2560" / "hpr_io.elf"
    sizes = subprocess.run(["avr-size", "-A", str(elf)], capture_output=True, text=True, check=True).stdout
    sec = {m.group(1): int(m.group(2)) for m in re.finditer(r"^\.(\w+)\s+(\d+)", sizes, re.M)}
    flash = sec.get("text", 0) + sec.get("data", 0)
    ram = sec.get("data", 0) + sec.get("bss", 0) + sec.get("noinit", 0)
    assert 1000 < flash <= FLASH_MAX, sizes
    assert 0 < ram <= RAM_MAX, sizes
    # The image really holds the protocol and the encoder decoding (LTO inlines the rest).
    syms = subprocess.run(["avr-nm", "-C", str(elf)], capture_output=True, text=True, check=True).stdout
    for name in ("hpr_crc16", "isr_left", "isr_right", "QDEC"):
        assert re.search(rf"\b{name}\b", syms), f"{name} missing from the firmware image"


def test_crc_and_cobs_vectors_both_codecs(ccodec):
    for data, crc in GOLDEN["crc16"]:
        assert f"{proto.crc16(bytes.fromhex(data)):04x}" == crc
        assert ccodec(f"C {data}") == crc
    for raw, enc in GOLDEN["cobs"]:
        assert proto.cobs_encode(bytes.fromhex(raw)).hex() == enc
        assert proto.cobs_decode(bytes.fromhex(enc)).hex() == raw
        assert ccodec(f"K {raw}") == enc
        assert ccodec(f"X {enc}") == raw


def _fields(msg) -> list[int]:
    out = []
    for v in (getattr(msg, f.name) for f in dataclasses.fields(msg)):
        out.extend(v if isinstance(v, tuple) else [v])
    return out


def test_golden_frames_both_codecs(ccodec):
    packers = {"Hello": "PH", "Sensors": "PS", "HeartbeatAck": "PA", "HelloReq": "PQ", "Motor": "PM"}
    unpackers = {"Hello": "UH", "Sensors": "US", "HelloReq": "UQ", "Motor": "UM"}
    for f in GOLDEN["frames"]:
        cls = getattr(proto, f["message"])
        msg = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in f["fields"].items()})
        # Python: encode and decode.
        assert proto.encode(msg, f["seq"]).hex() == f["wire"]
        assert proto.decode_frame(bytes.fromhex(f["wire"])[:-1]) == (f["seq"], msg)
        # C: the same payload from the same fields, the same wire bytes, the same decode.
        if f["message"] in packers:
            assert ccodec(f"{packers[f['message']]} " + " ".join(map(str, _fields(msg)))) == f["payload"]
        if f["message"] in unpackers:
            assert ccodec(f"{unpackers[f['message']]} {f['payload']}").split() == [str(x) for x in _fields(msg)]
        assert ccodec(f"E {f['type']} {f['seq']} {f['payload']}") == f["wire"]
        assert ccodec(f"D {f['wire'][:-2]}") == f"{f['type']} {f['seq']} {f['payload']}"


def test_c_codec_rejects_what_python_rejects(ccodec):
    rng = random.Random(5)
    wire = bytes.fromhex(GOLDEN["frames"][1]["wire"])[:-1]
    for _ in range(200):
        bad = bytearray(wire)
        i = rng.randrange(len(bad))
        bad[i] ^= 1 << rng.randrange(8)
        if 0 in bad:
            continue
        with pytest.raises(proto.FrameError):
            proto.decode_frame(bytes(bad))
        assert ccodec(f"D {bad.hex()}").startswith("ERR"), bad.hex()
    # A stream: garbage glued to the first of 3 good frames, a corrupted one, an oversize run, 1 good.
    good = bytes.fromhex(GOLDEN["frames"][0]["wire"])
    corrupt = bytearray(good)
    corrupt[3] ^= 0x40
    stream = b"\x13\x37" + good * 3 + bytes(corrupt) + b"\x55" * 300 + b"\x00" + good
    # The firmware drops the frame garbage is glued to (host frames arrive clean after its flush)...
    assert ccodec(f"S {stream.hex()}") == "3 2 1"
    # ...the host reader also recovers it by trying the frame-length suffixes.
    r = proto.FrameReader()
    assert len(r.feed(stream)) == 4
    assert (r.stats.rejected, r.stats.oversize) == (2, 1)


def test_random_frames_identical_in_c_and_python(ccodec):
    rng = random.Random(2024)
    sizes = {t: n for t, n in proto.PAYLOAD_SIZE.items()}
    for _ in range(300):
        t = rng.choice(list(sizes))
        seq = rng.randrange(256)
        payload = bytes(rng.choice((0, 0, 0xFF, rng.randrange(256))) for _ in range(sizes[t]))
        py_wire = (proto.cobs_encode(proto.encode_raw(t, seq, payload)) + b"\x00").hex()
        assert ccodec(f"E {t} {seq} {payload.hex()}") == py_wire
        assert ccodec(f"D {py_wire[:-2]}") == f"{t} {seq} {payload.hex()}"
    for _ in range(100):
        data = bytes(rng.choice((0, rng.randrange(256))) for _ in range(rng.randrange(0, 600)))
        assert ccodec(f"K {data.hex()}") == proto.cobs_encode(data).hex()
        assert ccodec(f"C {data.hex()}") == f"{proto.crc16(data):04x}"
