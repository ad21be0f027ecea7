"""The dependency locks (requirements/*.lock): every installed distribution pinned with its file's sha256.

``requirements/run.lock`` is what the robot runs (the package and torch's CPU build), ``dev.lock`` that
plus the dev extras (tests, lint): the same versions where they overlap. `make` installs from them
with ``pip install --require-hashes --no-deps`` (nothing is resolved at install time, so a robot set up
next month gets the files CI tested), then the package itself without dependencies. ``make lock``
(``python -m services.stack.lock``) resolves again from pyproject.toml: the one upgrade command.

The hashes are of the files pip picks on the platform that wrote the lock (CPython 3.11, linux x86_64;
torch's CPU wheel comes from the find-links folder pip is configured with). Another platform needs its
own ``make lock``. `hpr deploy install` checks a venv against ``run.lock`` (:func:`check_venv`).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LOCKS = ROOT / "requirements"
RUN_LOCK = LOCKS / "run.lock"
DEV_LOCK = LOCKS / "dev.lock"
PROJECT = "hybrid-power-robot"
TORCH = "torch==2.13.0"  # the CPU build (the Makefile passes its TORCH)
# installed from the lock too: the venv's own pip, and the build backend `pip install --no-build-isolation -e .` uses
TOOLS = ("pip", "setuptools", "wheel")
HEADER = """# {what}
# Every distribution pinned with the sha256 of the file pip picked (CPython 3.11, linux x86_64).
# Written by `make lock` (python -m services.stack.lock) from pyproject.toml; do not edit by hand.
# Installed with: pip install --require-hashes --no-deps -r {name}, then pip install --no-deps -e .
"""


def canonical(name: str) -> str:
    """PEP 503 name: lower case, runs of -_. as one dash."""
    return re.sub(r"[-_.]+", "-", name).lower()


def parse(text: str) -> dict[str, str]:
    """Lock file text → canonical name → pinned version."""
    pins = {}
    for line in text.splitlines():
        m = re.match(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)", line)
        if m:
            pins[canonical(m.group(1))] = m.group(2)
    return pins


def read(path: Path = RUN_LOCK) -> dict[str, str]:
    return parse(path.read_text())


def installed(python: Path) -> dict[str, str]:
    """Canonical name → version of every distribution the interpreter ``python`` sees."""
    code = ("import importlib.metadata as m, json; "
            "print(json.dumps({d.metadata['Name']: d.version for d in m.distributions()}))")
    out = subprocess.run([str(python), "-c", code], capture_output=True, text=True, timeout=60, check=True).stdout
    return {canonical(k): v for k, v in json.loads(out).items()}


def differences(locked: dict[str, str], have: dict[str, str]) -> list[str]:
    """What ``have`` lacks or holds at another version than ``locked`` (extras are allowed: a dev venv)."""
    return [f"{name} {have[name]} (locked {ver})" if name in have else f"{name} missing (locked {ver})"
            for name, ver in sorted(locked.items()) if have.get(name) != ver]


def check_venv(venv: Path, lock: Path = RUN_LOCK) -> list[str]:
    """The venv's departures from ``lock`` (empty: it runs what was tested)."""
    return differences(read(lock), installed(venv / "bin" / "python"))


def resolve(python: Path, requirements: list[str], constraints: dict[str, str] | None = None) -> list[dict]:
    """What ``pip install`` of ``requirements`` would install into an empty venv (pip's installation report)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        cmd = [str(python), "-m", "pip", "install", "-q", "--dry-run", "--ignore-installed", "--report", str(report)]
        if constraints:
            cons = Path(tmp) / "constraints.txt"
            cons.write_text("".join(f"{k}=={v}\n" for k, v in constraints.items()))
            cmd += ["-c", str(cons)]
        subprocess.run(cmd + requirements, check=True, cwd=ROOT)
        return json.loads(report.read_text())["install"]


def render(items: list[dict], what: str, name: str) -> str:
    """The lock file for pip's report ``items`` (the project itself left out)."""
    lines = [HEADER.format(what=what, name=f"requirements/{name}")]
    # torch first: pip installs --no-deps requirements in file order, and torch is the one to fail loudly
    # (its CPU wheel comes from the find-links folder, not the index)
    def order(item: dict) -> tuple[bool, str]:
        name = canonical(item["metadata"]["name"])
        return name != "torch", name

    for item in sorted(items, key=order):
        if canonical(item["metadata"]["name"]) == PROJECT:
            continue
        hashes = item["download_info"].get("archive_info", {}).get("hashes", {})
        if "sha256" not in hashes:
            raise SystemExit(f"lock: no sha256 for {item['metadata']['name']} ({item['download_info'].get('url')})")
        lines.append(f"{canonical(item['metadata']['name'])}=={item['metadata']['version']} \\\n"
                     f"    --hash=sha256:{hashes['sha256']}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None, python: Path = Path(sys.executable)) -> int:
    """Resolve the dev tree, then the run tree within it (same versions), and write both locks.
    ``argv``: the torch requirement (default :data:`TORCH`)."""
    torch = (argv if argv is not None else sys.argv[1:] or [TORCH])[0]
    dev = resolve(python, [torch, "-e", ".[dev]", *TOOLS])
    pins = {canonical(i["metadata"]["name"]): i["metadata"]["version"] for i in dev
            if canonical(i["metadata"]["name"]) != PROJECT}
    run = resolve(python, [torch, "-e", ".", *TOOLS], constraints=pins)
    LOCKS.mkdir(exist_ok=True)
    DEV_LOCK.write_text(render(dev, "The package with its dev extras (make install-dev, CI).", DEV_LOCK.name))
    RUN_LOCK.write_text(render(run, "The package as the robot runs it (make install; hpr deploy install checks it).",
                               RUN_LOCK.name))
    print(f"lock: {RUN_LOCK.relative_to(ROOT)} {len(run) - 1} distributions, "
          f"{DEV_LOCK.relative_to(ROOT)} {len(dev) - 1}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
