"""How the operator's tools find a running simulated stack: one owner-only record per `hpr up --sim` run.

`hpr up --sim` makes throwaway credentials in its run folder (docs/security.md), so no tool could know
them in advance. While it runs it publishes a record of the run — robot id, rendezvous, its pid, the
run folder, the Zenoh config an operator's tool loads (a TLS client of the run's router) and, with
``--view``, the live view's address and the operator token's file — in :func:`runs_dir`, a directory
only its user can read (0700, records 0600). `hpr power`, `hpr record`, `hpr view`, `hpr replay` and
`hpr run` with no Zenoh config of their own (no ``--zenoh-config``, ``$ZENOH_CONFIG`` or ``[bus]
zenoh_config``) look up the record of their robot id and rendezvous (:func:`resolve`) and load its
config, with the identity they act as. A record whose process is gone is stale and removed when read;
a record in a directory another user could write is never believed.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path

from common import config as cfgmod

RUNS_ENV = "HPR_RUNS_DIR"  # overrides where records live (tests; several users' tools on one account)


@dataclass(frozen=True)
class RunRecord:
    robot: str
    rendezvous: str
    pid: int
    run_dir: str
    zenoh_config: str  # what an operator's tool loads (its identity's certificate comes from beside the CA)
    token_file: str | None = None  # the operator's token for the live view (with --view --operate)
    viewer_url: str | None = None


def runs_dir() -> Path:
    """``$HPR_RUNS_DIR``, else ``$XDG_RUNTIME_DIR/hpr/runs`` (per user, gone at logout), else
    ``~/.local/state/hpr/runs``."""
    if os.environ.get(RUNS_ENV):
        return Path(os.environ[RUNS_ENV])
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and Path(runtime).is_dir():
        return Path(runtime) / "hpr" / "runs"
    return Path.home() / ".local" / "state" / "hpr" / "runs"


def record_path(robot: str, rendezvous: str) -> Path:
    return runs_dir() / (re.sub(r"[^A-Za-z0-9_.-]", "_", f"{robot}@{rendezvous}") + ".json")


def publish(rec: RunRecord) -> Path:
    """Write ``rec`` owner-only (atomically: a reader sees the whole record or none)."""
    d = runs_dir()
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(d, 0o700)
    path = record_path(rec.robot, rec.rendezvous)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump(asdict(rec), f)
    os.replace(tmp, path)
    return path


def withdraw(rec: RunRecord) -> None:
    """Remove ``rec``'s file if it is still this run's."""
    path = record_path(rec.robot, rec.rendezvous)
    found = _read(path)
    if found is not None and found.pid == rec.pid:
        path.unlink(missing_ok=True)


def _trusted(path: Path) -> bool:
    """Owned by this user and writable by nobody else, with its directory."""
    try:
        for p in (path.parent, path):
            st = p.stat()
            if st.st_uid != os.getuid() or st.st_mode & 0o022:
                return False
    except OSError:
        return False
    return True


def _alive(pid: int) -> bool:
    """``pid`` is a live `hpr up` of this user (not a reused pid: its command line says so)."""
    try:
        os.kill(pid, 0)
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except (ProcessLookupError, PermissionError):  # gone, or someone else's process: not our run
        return False
    except OSError:  # no /proc: trust the signal
        return True
    return b"up" in argv and any(a.endswith((b"hpr", b"common.cli")) for a in argv)


def _read(path: Path) -> RunRecord | None:
    if not path.is_file() or not _trusted(path):
        return None
    try:
        return RunRecord(**json.loads(path.read_text()))
    except (OSError, ValueError, TypeError):
        return None


def find(robot: str, rendezvous: str) -> RunRecord | None:
    """The live record of ``robot`` at ``rendezvous``; a stale one (its process gone) is removed."""
    path = record_path(robot, rendezvous)
    rec = _read(path)
    if rec is None:
        return None
    if not _alive(rec.pid) or not Path(rec.zenoh_config).is_file():
        path.unlink(missing_ok=True)
        return None
    return rec


def live_records() -> list[RunRecord]:
    """Every live record (to say which robots and rendezvous do run when the asked-for one does not)."""
    d = runs_dir()
    out = []
    for path in sorted(d.glob("*.json")) if d.is_dir() else []:
        rec = _read(path)
        if rec is not None and _alive(rec.pid):
            out.append(rec)
    return out


def explicit_config(zenoh_config: str | Path | None, cfg: cfgmod.RobotConfig) -> str | None:
    """The Zenoh config a tool was given (``--zenoh-config``, ``$ZENOH_CONFIG``, ``[bus] zenoh_config``)."""
    chosen = zenoh_config or os.environ.get("ZENOH_CONFIG") or cfg.bus.zenoh_config
    return str(chosen) if chosen else None


@dataclass(frozen=True)
class Resolved:
    config: cfgmod.RobotConfig  # with the run's Zenoh config and clock when a record was used
    zenoh_config: str | None
    record: RunRecord | None
    looked_at: str  # what was looked for, for a message when the robot is not seen

    def describe(self) -> str:
        """Which config, for a one-line message."""
        if self.record is not None:
            return f"zenoh config {self.zenoh_config} of the `hpr up` run (pid {self.record.pid}, {self.looked_at})"
        if self.zenoh_config:
            return f"zenoh config {self.zenoh_config}"
        return f"no zenoh config: the open development mesh (no `hpr up --sim` run record at {self.looked_at})"


def resolve(cfg: cfgmod.RobotConfig, zenoh_config: str | Path | None = None, *, clock_given: bool = False) -> Resolved:
    """The bus a tool joins: its own Zenoh config if it has one, else the record of ``cfg``'s robot at
    its rendezvous (its config, and the simulated clock unless ``clock_given``), else the open mesh."""
    path = record_path(cfg.robot.id, cfg.bus.rendezvous)
    explicit = explicit_config(zenoh_config, cfg)
    if explicit:
        return Resolved(cfg, explicit, None, str(path))
    rec = find(cfg.robot.id, cfg.bus.rendezvous)
    if rec is None:
        return Resolved(cfg, None, None, str(path))
    upd: dict = {"zenoh_config": Path(rec.zenoh_config)}
    if not clock_given:
        upd["clock"] = "sim"
    return Resolved(cfg.model_copy(update={"bus": cfg.bus.model_copy(update=upd)}), rec.zenoh_config, rec, str(path))


def elsewhere(robot: str, rendezvous: str) -> str:
    """What does run, for a message about a robot not seen: '' or '; running: r2 at tcp/…'."""
    others = [f"{r.robot} at {r.rendezvous}" for r in live_records() if (r.robot, r.rendezvous) != (robot, rendezvous)]
    return f"; `hpr up` runs of this user: {', '.join(others)}" if others else ""
