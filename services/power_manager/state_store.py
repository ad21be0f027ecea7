"""Persistent power-manager state: SOC per pack and the source accounts, written atomically.

A restart (crash, ``kill -9``, reboot) must continue from the last saved SOC, never from 100 %.
Write: a temporary file in the same directory, ``fsync``, ``os.replace`` over the old file, then
``fsync`` of the directory, so the file on disk is always either the previous or the new complete
state. Read: a file that does not parse or validate is *corrupt*: it is renamed aside
(``<name>.corrupt-<UTC time>``) and reported in one line — never silently replaced by a full pack.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common.messages import Configuration, PackName

STATE_FILE = "power_manager.json"
FORMAT_VERSION = 1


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
        """Read the state; a corrupt file is moved aside and reported (status "corrupt")."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return LoadResult("missing", message=f"no saved state at {self.path}")
        try:
            state = StoredState.model_validate(json.loads(raw))
        except (ValueError, ValidationError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
            why = _one_line(exc)
            aside = self._set_aside()
            return LoadResult("corrupt", message=f"state file {self.path} is corrupt ({why}); moved aside to {aside}",
                              aside=aside)
        return LoadResult("ok", state=state, message=f"restored state from {self.path}")

    def _set_aside(self) -> Path:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        aside = self.path.with_name(f"{self.path.name}.corrupt-{stamp}")
        n = 1
        while aside.exists():
            aside = self.path.with_name(f"{self.path.name}.corrupt-{stamp}.{n}")
            n += 1
        os.replace(self.path, aside)
        return aside


def _one_line(exc: Exception) -> str:
    if isinstance(exc, ValidationError):
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err.get("loc", ())) or "<root>"
        return f"{loc}: {err.get('msg')}"
    return str(exc).splitlines()[0][:200]
