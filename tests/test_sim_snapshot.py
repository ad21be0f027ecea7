"""A restarted simulator resumes its plant: pose, charge and clock carry on (services/sim/snapshot.py)."""

from __future__ import annotations

import pytest

from services.sim.plant import Plant, PlantConfig
from services.sim.snapshot import SNAPSHOT, Snapshotter


def test_resume_continues_state_and_clock(tmp_path):
    snaps = Snapshotter(tmp_path, period_steps=100)
    plant = Plant(PlantConfig(sources="battery+sc"))
    for _ in range(1234):
        out = plant.step(8.0, 7.0)
        snaps.after_step(plant)
    snaps.close()
    # "kill -9": the process is gone; a new one finds the last snapshot (step 1200) and the counter (1234)
    again = Snapshotter(tmp_path)
    restored = again.load()
    assert restored is not None and restored.k == 1234  # stamps stay monotonic for every consumer
    nxt = restored.step(8.0, 7.0)
    assert nxt.step == 1235
    assert abs(nxt.x_m - out.x_m) < 0.6 * 0.35 + 0.05  # ≤ 34 steps of travel lost, not a jump to the start
    assert abs(nxt.soc[0] - out.soc[0]) < 1e-4 and nxt.soc[0] < 1.0
    again.close()


def test_corrupt_snapshot_is_set_aside(tmp_path):
    (tmp_path / SNAPSHOT).write_bytes(b"not a pickle")
    snaps = Snapshotter(tmp_path)
    with pytest.raises(ValueError, match="unreadable simulator snapshot"):
        snaps.load()
    assert (tmp_path / "sim-plant.corrupt").exists() and snaps.load() is None
    snaps.close()


def test_snapshot_is_the_state_only_and_resumes_exactly(tmp_path):
    """The snapshot holds no derived tables nor prefetched noise (it was 314 KB, pickled every second of
    simulated time): the fuel cell's inverse curve is rebuilt from its parameters and the noise blocks are
    drawn again from the generator's saved state, so a restored plant's next steps equal the original's."""
    snaps = Snapshotter(tmp_path, period_steps=500)
    plant = Plant(PlantConfig(sources="battery+sc+fc", seed=11))
    for k in range(1000):
        plant.step(8.0 + (k % 7) * 0.1, 7.0)
        snaps.after_step(plant)
    size = (tmp_path / SNAPSHOT).stat().st_size
    assert size < 30_000, f"snapshot {size} bytes"
    restored = snaps.load()
    assert restored is not None and restored.k == plant.k
    assert restored.fuel_cell.table == plant.fuel_cell.table
    for k in range(9000):  # past the next refill of every noise block (8192 samples)
        a, b = plant.step(6.0, 6.5), restored.step(6.0, 6.5)
        assert (a.sensed_v, a.sensed_i, a.sensed_bus_v, a.gps, a.yaw_rad) == (b.sensed_v, b.sensed_i, b.sensed_bus_v,
                                                                             b.gps, b.yaw_rad), f"step {k}"
    snaps.close()
