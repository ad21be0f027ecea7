"""Crash-safe simulator state: the simulated robot does not vanish when the sim process dies.

A real robot keeps its pose, its packs' charge and its supercapacitor voltage when a laptop process
crashes; a restarted simulator must too, or every other service would see the world jump back to
its start. The plant is pickled atomically (temp file, rename) every ``period_steps``
steps, and the last published step is kept in a memory-mapped counter (a few ns per step; the
page cache survives a kill -9). On restart the plant resumes from the snapshot with its clock
moved on to the step after the last one published, so stamps stay monotonic for every consumer
(motion and the power manager reject samples older than the last one they saw).
"""

from __future__ import annotations

import mmap
import os
import pickle
import struct
from pathlib import Path

from services.sim.plant import Plant

SNAPSHOT = "sim-plant.pickle"
COUNTER = "sim-step.u64"
_FMT = "<Q"


class Snapshotter:
    def __init__(self, state_dir: Path, period_steps: int = 100) -> None:
        self.dir = Path(state_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.period_steps = max(1, period_steps)
        path = self.dir / COUNTER
        if not path.exists() or path.stat().st_size != 8:
            path.write_bytes(struct.pack(_FMT, 0))
        self._fd = os.open(path, os.O_RDWR)
        self._map = mmap.mmap(self._fd, 8)
        self.saved = 0

    def last_published(self) -> int:
        return struct.unpack_from(_FMT, self._map)[0]

    def load(self) -> Plant | None:
        """The saved plant, its clock advanced past the last published step (None if nothing saved)."""
        path = self.dir / SNAPSHOT
        if not path.is_file():
            return None
        try:
            plant: Plant = pickle.loads(path.read_bytes())
        except Exception as exc:  # a damaged snapshot is set aside, never silently half-used
            path.rename(path.with_suffix(".corrupt"))
            raise ValueError(f"{path}: unreadable simulator snapshot ({type(exc).__name__}); set aside") from None
        last = self.last_published()
        if last > plant.k:
            plant.k = last
            plant.t = last * plant.cfg.dt_s
        return plant

    def after_step(self, plant: Plant) -> None:
        struct.pack_into(_FMT, self._map, 0, plant.k)
        if plant.k % self.period_steps == 0:
            self.save(plant)

    def save(self, plant: Plant) -> None:
        path = self.dir / SNAPSHOT
        tmp = path.with_suffix(".tmp")
        with open(tmp, "wb") as f:
            pickle.dump(plant, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)  # atomic; no fsync: the page cache survives the process (not a power cut)
        self.saved += 1

    def close(self) -> None:
        self._map.close()
        os.close(self._fd)
