"""The repository stands alone: no path outside it, no internal documents, no issue numbers.

A person who clones the repository has only what is in it, so no tracked file may name a
development machine's directory, a workshop folder beside the checkout, an internal design note
or an issue of the tracker. The patterns are written with character classes so that this file
does not match them itself and needs no exclusion.
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import tomllib
from pathlib import Path

from services.collapse_detector import cli as collapse_cli
from services.gps import midg
from tests.conftest import REFERENCE, ROOT

FORBIDDEN = {
    "a path beside the checkout": re.compile(rb"\.\./share[d]"),
    "an absolute development path": re.compile(rb"/wor[k]/"),
    "an internal document": re.compile(rb"(DEVELOPER[S]|DESIG[N]|commo[n])\.md"),
    "an issue number": re.compile(rb"[Ii]ssu[e] [0-9]+"),
    "a team role": re.compile(rb"collaps[e] engineer"),
}
SKIP_DIRS = {".git", ".venv", "__pycache__", "build", "recordings"}


def tracked_files() -> list[Path]:
    """The files git tracks; without git (an unpacked archive) every file outside the build dirs."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        out = b""
    if out:
        return [ROOT / p.decode() for p in out.split(b"\0") if p]
    files = []
    for dirpath, dirnames, filenames in os.walk(ROOT):
        dirnames[:] = [d for d in dirnames if d not in SKIP_DIRS and not d.endswith(".egg-info")]
        files += [Path(dirpath) / f for f in filenames]
    return files


def test_no_file_points_outside_the_repository():
    files = [f for f in tracked_files() if f.is_file()]
    assert len(files) > 100, f"only {len(files)} files found under {ROOT}"
    hits = []
    for f in files:
        data = f.read_bytes()
        for what, pattern in FORBIDDEN.items():
            for m in pattern.finditer(data):
                line = data.count(b"\n", 0, m.start()) + 1
                hits.append(f"{f.relative_to(ROOT)}:{line}: {what} ({m.group().decode(errors='replace')})")
    assert not hits, "\n".join(hits)


def test_the_patterns_catch_what_they_are_for():
    samples = {"a path beside the checkout": b"see ../" + b"shared/seeds", "an absolute development path":
               b"Path('/" + b"work/shared')", "an internal document": b"(DESIGN" + b".md)",
               "an issue number": b"(issue " + b"6)", "a team role": b"the collapse " + b"engineer"}
    for what, text in samples.items():
        assert FORBIDDEN[what].search(text), what
    assert not any(p.search(b"docs/models.md, tests/data/reference, an issue of timing") for p in FORBIDDEN.values())


def test_thesis_tables_come_from_the_repository():
    assert REFERENCE == ROOT / "tests" / "data" / "reference"
    tables = sorted(REFERENCE.glob("thesis-*.csv"))
    assert len(tables) >= 6
    for t in tables:
        rows = list(csv.reader(t.open()))
        assert len(rows) >= 2 and all(len(r) == len(rows[0]) for r in rows), t.name


def test_collapse_cli_ships_table8_as_package_data():
    shipped = collapse_cli.THESIS_TABLE8_CSV
    assert shipped.is_relative_to(ROOT / "services" / "collapse_detector")
    assert shipped.read_bytes() == (REFERENCE / "thesis-table08-ann-training.csv").read_bytes()
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "*.csv" in package_data["*"], "an installed package would lack the CSV"


def test_midg2_doc_states_the_lengths_the_parser_enforces():
    """docs/midg2.md is the parser's source: every message it details has the length midg.py checks."""
    text = (ROOT / "docs" / "midg2.md").read_text()
    found = {int(i): (name, int(n)) for name, i, n in re.findall(r"^### (\w+) \(ID (\d+), (\d+) bytes", text, re.M)}
    assert {i: n for i, (_, n) in found.items()} == midg.PAYLOAD_LEN
    assert all(midg.NAMES[i] == name for i, (name, _) in found.items())
    listed = dict((int(i), name) for i, name in re.findall(r"(\d+) ([A-Z][A-Z_]+)", text.split("## Message IDs")[1]
                                                           .split("###")[0]))
    assert listed == midg.NAMES
