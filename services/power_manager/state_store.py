"""Persistent power-manager state: SOC per pack and the source accounts, written atomically.

A restart (crash, ``kill -9``, reboot) must continue from the last saved SOC, never from 100 %.
Write: a temporary file in the same directory, ``fsync``, ``os.replace`` over the old file, then
``fsync`` of the directory, so the file on disk is always either the previous or the new complete
state. Read: a file that does not parse or validate is *corrupt*: it is renamed aside
(``<name>.corrupt-<UTC time>``) and reported in one line — never silently replaced by a full pack.
Only a regular file of at most :data:`MAX_STATE_BYTES` is read: anything else at the state path
(a directory, a symlink — never followed —, a FIFO, a device, a file too large, JSON nested too
deep for the parser) is moved aside the same way, so it can never keep the service from starting;
SOC then falls back to the configured initial SOC or the packs' voltage (settings.py).
"""

from __future__ import annotations

import errno
import json
import os
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common.messages import Configuration, PackName

STATE_FILE = "power_manager.json"
FORMAT_VERSION = 1
# A saved state is ≈ 1 kB (two packs and two accounts, indented JSON): 64 kB leaves room for any
# future field and refuses a file that is clearly not ours before reading it into memory.
MAX_STATE_BYTES = 64 * 1024


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class AccountRecord(_Strict):
    charge_ah: float = Field(ge=-1e4, le=1e4, default=0.0)
    energy_out_wh: float = Field(ge=0.0, le=1e6, default=0.0)
    energy_in_wh: float = Field(ge=0.0, le=1e6, default=0.0)


class PackRecord(AccountRecord):
    soc: float = Field(ge=0.0, le=1.0)
    soc_source: Literal["counted", "reset", "voltage", "initial"] = "counted"
    collapsed: bool = False
    capacity_ah: float = Field(gt=0.0, le=1e4)


class FuelCellRecord(AccountRecord):
    hydrogen_g: float = Field(ge=0.0, le=1e5, default=0.0)


class StoredState(_Strict):
    version: Literal[1] = FORMAT_VERSION
    saved_wall_ns: int = Field(ge=0)
    saved_clock_ns: int = Field(ge=0, default=0)
    active_pack: PackName
    configuration: Configuration
    packs: dict[PackName, PackRecord]
    supercap: AccountRecord = AccountRecord()
    fuel_cell: FuelCellRecord = FuelCellRecord()


@dataclass
class LoadResult:
    status: Literal["ok", "missing", "corrupt"]
    state: StoredState | None = None
    message: str = ""
    aside: Path | None = None


def default_state_dir() -> Path:
    """systemd's ``$STATE_DIRECTORY`` (StateDirectory=; first entry), else ``~/.local/state/hpr``."""
    env = os.environ.get("STATE_DIRECTORY")
    if env:
        return Path(env.split(":")[0])
    return Path.home() / ".local" / "state" / "hpr"


class StateStore:
    """The state file of one power manager."""

    def __init__(self, directory: str | Path, name: str = STATE_FILE) -> None:
        self.dir = Path(directory)
        self.path = self.dir / name
        self.saves = 0

    def ensure_dir(self) -> None:
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OSError(f"state directory {self.dir}: {exc.strerror or exc}") from None
        if not os.access(self.dir, os.W_OK):
            raise OSError(f"state directory {self.dir}: not writable")

    def save(self, state: StoredState) -> None:
        """Atomic replace: temp file + fsync + os.replace + directory fsync."""
        data = state.model_dump_json(indent=1).encode()
        tmp = self.dir / f".{self.path.name}.tmp-{os.getpid()}"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        dfd = os.open(self.dir, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
        self.saves += 1

    def load(self) -> LoadResult:
        """Read the state; a corrupt file or a non-file is moved aside and reported (status "corrupt")."""
        try:
            raw = self._read_regular()
        except FileNotFoundError:
            return LoadResult("missing", message=f"no saved state at {self.path}")
        except _NotAState as exc:
            return self._corrupt(str(exc))
        except OSError as exc:  # permission, I/O error: unreadable is as bad as corrupt
            return self._corrupt(f"unreadable: {exc.strerror or exc}")
        try:
            state = StoredState.model_validate(json.loads(raw))
        except (ValueError, ValidationError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
            return self._corrupt(_one_line(exc))
        except RecursionError:
            return self._corrupt("JSON nested too deep")
        return LoadResult("ok", state=state, message=f"restored state from {self.path}")

    def _read_regular(self) -> bytes:
        """The bytes of the state file if it is a regular file of at most MAX_STATE_BYTES (links not followed)."""
        try:
            # O_NOFOLLOW: a symlink fails (ELOOP) instead of being followed; O_NONBLOCK: a FIFO does not block.
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
        except OSError as exc:
            if exc.errno == errno.ELOOP or self.path.is_symlink():  # dangling or not, a link is not followed
                raise _NotAState("a symlink, not a regular file") from None
            raise
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise _NotAState(f"a {_kind(st.st_mode)}, not a regular file")
            if st.st_size > MAX_STATE_BYTES:
                raise _NotAState(f"{st.st_size} bytes, more than the {MAX_STATE_BYTES} a state file can be")
            with os.fdopen(fd, "rb", closefd=False) as f:
                raw = f.read(MAX_STATE_BYTES + 1)
            if len(raw) > MAX_STATE_BYTES:  # grew while we read
                raise _NotAState(f"more than the {MAX_STATE_BYTES} bytes a state file can be")
            return raw
        finally:
            os.close(fd)

    def _corrupt(self, why: str) -> LoadResult:
        try:
            aside = self._set_aside()
        except OSError as exc:
            return LoadResult("corrupt", message=f"state file {self.path} is corrupt ({why}) and could not be "
                                                 f"moved aside: {exc.strerror or exc}")
        return LoadResult("corrupt", message=f"state file {self.path} is corrupt ({why}); moved aside to {aside}",
                          aside=aside)

    def _set_aside(self) -> Path:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        aside = self.path.with_name(f"{self.path.name}.corrupt-{stamp}")
        n = 1
        while aside.exists() or aside.is_symlink():
            aside = self.path.with_name(f"{self.path.name}.corrupt-{stamp}.{n}")
            n += 1
        os.replace(self.path, aside)
        return aside


class _NotAState(Exception):
    """The state path holds something that is not a state file (directory, symlink, device, too large)."""


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "directory"), (stat.S_ISFIFO, "FIFO"), (stat.S_ISCHR, "character device"),
                       (stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket"), (stat.S_ISLNK, "symlink")):
        if test(mode):
            return name
    return "special file"


def _one_line(exc: Exception) -> str:
    if isinstance(exc, ValidationError):
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err.get("loc", ())) or "<root>"
        return f"{loc}: {err.get('msg')}"
    return str(exc).splitlines()[0][:200]
