"""The firmware's codec (services/io_bridge/firmware/hpr_proto.c) compiled with the host gcc, driven line by
line through tests/io_bridge_codec_host.c: the C side of the codec and interlock tests."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

FIRMWARE = Path(__file__).resolve().parents[1] / "services" / "io_bridge" / "firmware"


class CCodec:
    """The firmware codec compiled with the host gcc, driven line by line."""

    def __init__(self, tmp: Path) -> None:
        exe = tmp / "codec_host"
        gcc = shutil.which("gcc") or shutil.which("cc")
        if gcc is None:
            pytest.fail("no host C compiler (gcc) to build the firmware codec for the test")
        subprocess.run([gcc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-O1", "-I", str(FIRMWARE), "-o", str(exe),
                        str(Path(__file__).parent / "io_bridge_codec_host.c"), str(FIRMWARE / "hpr_proto.c")],
                       check=True, capture_output=True, text=True)
        self.proc = subprocess.Popen([str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def __call__(self, line: str) -> str:
        assert self.proc.stdin and self.proc.stdout
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return self.proc.stdout.readline().strip()

    def close(self) -> None:
        if self.proc.stdin:
            self.proc.stdin.close()
        self.proc.wait(5)
