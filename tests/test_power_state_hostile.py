"""The power manager's state path holding anything but its state file never keeps it from starting.

Each odd thing (directory, symlinks, FIFO, huge or deeply nested content) is moved aside with a
one-line reason, the SOC falls back to the voltage estimate (the Chen model, as for a missing
file), and the next save writes a proper regular file that loads back.
"""

from __future__ import annotations

import json
import os

import pytest

from services.power_manager.config import PowerManagerConfig
from services.power_manager.manager import PowerManager
from services.power_manager.state_store import MAX_STATE_BYTES, StateStore, StoredState
from tests.power_helpers import sample


def _state() -> StoredState:
    return StoredState.model_validate({
        "saved_wall_ns": 1, "active_pack": "battery1", "configuration": "battery",
        "packs": {"battery1": {"soc": 0.42, "capacity_ah": 6.6}, "battery2": {"soc": 0.9, "capacity_ah": 6.6}}})


def _directory(store: StateStore) -> str:
    store.path.mkdir()
    (store.path / "inside").write_text("x")
    return "directory"


def _symlink_to_device(store: StateStore) -> str:
    store.path.symlink_to("/dev/zero")  # followed, this would be an endless read
    return "symlink"


def _symlink_to_a_good_state(store: StateStore) -> str:
    target = store.dir / "elsewhere.json"
    target.write_text(_state().model_dump_json())
    store.path.symlink_to(target)  # links are never followed: someone else's file is not our state
    return "symlink"


def _dangling_symlink(store: StateStore) -> str:
    store.path.symlink_to(store.dir / "missing-target")
    return "symlink"


def _symlink_loop(store: StateStore) -> str:
    store.path.symlink_to(store.path)
    return "symlink"


def _fifo(store: StateStore) -> str:
    os.mkfifo(store.path)  # opened for reading without a writer, this would block forever
    return "FIFO"


def _huge(store: StateStore) -> str:
    with open(store.path, "wb") as f:
        f.truncate(1 << 30)  # sparse: 1 GB that must not be read into memory
    return "more than"


def _deeply_nested(store: StateStore) -> str:
    store.path.write_bytes(b"[" * 20_000 + b"]" * 20_000)  # under the size limit, over the parser's depth
    return "nested too deep"


def _non_json(store: StateStore) -> str:
    store.path.write_bytes(os.urandom(4096))
    return "corrupt"


@pytest.mark.parametrize("make", [_directory, _symlink_to_device, _symlink_to_a_good_state, _dangling_symlink,
                                  _symlink_loop, _fifo, _huge, _deeply_nested, _non_json])
def test_anything_but_a_state_file_is_moved_aside_and_soc_falls_back(tmp_path, make):
    store = StateStore(tmp_path)
    why = make(store)
    got = store.load()
    assert got.status == "corrupt" and got.state is None
    assert "\n" not in got.message and why in got.message and "moved aside" in got.message
    assert not os.path.lexists(store.path)
    assert got.aside is not None and os.path.lexists(got.aside) and got.aside.name.startswith(store.path.name)
    mgr = PowerManager(PowerManagerConfig(), got.state)
    assert mgr.socs() == {"battery1": None, "battery2": None}  # never an invented full pack
    mgr.on_power(sample(10, b1=(22.8, 0.0), b2=(0.0, 0.0)))
    assert mgr.socs()["battery1"] == pytest.approx(0.5, abs=0.03)  # Chen-model estimate from 22.8 V
    store.save(_state())
    again = store.load()
    assert again.status == "ok" and again.state.packs["battery1"].soc == 0.42


def test_a_state_file_at_the_size_limit_is_still_read(tmp_path):
    store = StateStore(tmp_path)
    text = _state().model_dump_json()
    store.path.write_text(text + " " * (MAX_STATE_BYTES - len(text)))  # JSON allows trailing whitespace
    assert store.load().status == "ok"
    assert json.loads(store.path.read_text())["packs"]["battery1"]["soc"] == 0.42


def test_an_unmovable_odd_path_is_reported_not_raised(tmp_path):
    store = StateStore(tmp_path / "ro")
    store.ensure_dir()
    store.path.mkdir()
    os.chmod(store.dir, 0o500)  # the directory can no longer be written: nothing can be moved aside
    try:
        if os.access(store.dir, os.W_OK):
            pytest.skip("running as a user that ignores permissions (root)")
        got = store.load()
        assert got.status == "corrupt" and "could not be moved aside" in got.message and "\n" not in got.message
    finally:
        os.chmod(store.dir, 0o700)
