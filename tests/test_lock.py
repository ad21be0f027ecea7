"""The dependency locks (requirements/*.lock, services/stack/lock.py): complete, hashed, consistent with each
other and with pyproject.toml; the test venv is what dev.lock pins; `hpr deploy install` refuses a venv that
is not what run.lock pins."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

from services.stack import lock
from tests.conftest import ROOT


def entries(path: Path) -> dict[str, tuple[str, str]]:
    """name → (version, sha256) of a lock file; every pin must carry exactly one hash."""
    text = path.read_text()
    found = re.findall(r"^([a-z0-9-]+)==(\S+) \\\n    --hash=sha256:([0-9a-f]{64})$", text, re.M)
    assert len(found) == len(lock.parse(text)) > 10, path
    return {name: (ver, sha) for name, ver, sha in found}


def requirement_names(specs: list[str]) -> set[str]:
    return {lock.canonical(re.split(r"[<>=!~\[; ]", s, maxsplit=1)[0]) for s in specs}


def test_the_locks_pin_the_whole_tree_with_hashes_and_agree():
    run, dev = entries(lock.RUN_LOCK), entries(lock.DEV_LOCK)
    assert run.items() <= dev.items()  # the run tree within the dev tree: same versions, same files
    assert next(iter(run)) == next(iter(dev)) == "torch" and run["torch"][0] == "2.13.0+cpu"  # first: the CPU build
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert requirement_names(project["dependencies"]) <= set(run)
    assert requirement_names(project["optional-dependencies"]["dev"]) <= set(dev)
    assert {"pip", "setuptools", "wheel"} <= set(run)  # the installer and the build backend too
    assert lock.PROJECT not in dev


def test_differences_name_what_is_missing_or_other():
    locked = {"numpy": "2.4.6", "scipy": "1.17.1", "zstandard": "0.26.0"}
    have = {"numpy": "2.4.6", "scipy": "1.16.0", "extra": "1.0"}
    assert lock.differences(locked, have) == ["scipy 1.16.0 (locked 1.17.1)", "zstandard missing (locked 0.26.0)"]
    assert lock.differences(locked, dict(locked, extra="1")) == []
    assert lock.parse("# c\nFoo_Bar==1.0 \\\n    --hash=sha256:00\n") == {"foo-bar": "1.0"}


def test_the_test_venv_is_what_dev_lock_pins():
    off = lock.check_venv(Path(sys.prefix), lock.DEV_LOCK)
    assert off == [], f"this venv departs from requirements/dev.lock ({off[:5]}): `make install-dev` installs it"


def test_deploy_install_refuses_a_venv_the_lock_does_not_pin(tmp_path):
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "hpr").write_text("#!/bin/sh\n")
    fake = venv / "bin" / "python"  # reports its distributions: what run.lock pins, but numpy at another version
    fake.write_text(f"#!/bin/sh\necho '{json.dumps(dict(lock.read(), numpy='0.1'))}'\n")
    fake.chmod(0o755)
    cmd = [sys.executable, "-m", "common.cli", "deploy", "install", "--prefix", str(tmp_path / "units"),
           "--venv", str(venv)]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and not (tmp_path / "units").exists(), out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "(1: numpy 0.1 (locked" in out.stderr
    assert "make install VENV=" in out.stderr
    out = subprocess.run([*cmd, "--no-lock-check"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and (tmp_path / "units" / "hpr.target").is_file(), out.stderr
