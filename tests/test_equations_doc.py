"""docs/equations.md: every thesis equation the project uses maps to one importable, documented function."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "equations.md"
# the equations the project uses (thesis numbering) and Algorithm 1
REQUIRED = {*range(1, 15), *range(20, 74), *range(78, 84)}
_EQ_LIST = re.compile(r"eq\.\s*(\d+(?:\s*(?:[–-]|,|/)\s*\d+)*)", re.IGNORECASE)


def _numbers(text: str) -> set[int]:
    """{2, 3, 4} from "2–4", {18, 77} from "18/77", {45, 46} from "45, 46"."""
    out: set[int] = set()
    for part in re.split(r"\s*[,/]\s*", text.strip()):
        lo, _, hi = part.partition("–") if "–" in part else part.partition("-")
        out.update(range(int(lo), int(hi or lo) + 1))
    return out


def _docstring_equations(doc: str) -> set[int]:
    return set().union(*(_numbers(m) for m in _EQ_LIST.findall(doc))) if doc else set()


def _rows() -> list[tuple[str, str]]:
    rows = []
    for line in DOC.read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[2].startswith("`") and ":" in cells[2]:
            rows.append((cells[0], cells[2].strip("`")))
    return rows


def _resolve(target: str):
    module, _, qualname = target.partition(":")
    obj = importlib.import_module(module)
    for name in qualname.split("."):
        obj = getattr(obj, name)
    return obj


ROWS = _rows()


def test_table_parses_and_covers_every_equation_once():
    assert len(ROWS) >= 35, f"only {len(ROWS)} rows parsed from {DOC}"
    seen: dict[int, str] = {}
    for eqs, target in ROWS:
        if eqs.startswith(("Algorithm", "M")):
            continue
        for n in _numbers(eqs):
            assert n not in seen, f"eq. {n} is mapped twice: {seen[n]} and {target}"
            seen[n] = target
    missing = sorted(REQUIRED - seen.keys())
    assert not missing, f"docs/equations.md maps no function to eq. {missing}"
    assert any(eqs == "Algorithm 1" for eqs, _ in ROWS)
    labels = [eqs for eqs, _ in ROWS if eqs.startswith("M")]
    assert len(labels) == len(set(labels)), f"a model equation is mapped twice: {labels}"


@pytest.mark.parametrize(("eqs", "target"), ROWS, ids=[f"{e}:{t}" for e, t in ROWS])
def test_entry_resolves_to_a_callable_whose_docstring_names_the_equation(eqs: str, target: str):
    obj = _resolve(target)
    assert callable(obj), f"{target} is not callable"
    doc = obj.__doc__ or ""
    if eqs.startswith(("Algorithm", "M")):  # Algorithm 1, and the model equations M1… beyond the thesis
        assert re.search(rf"\b{re.escape(eqs)}\b", doc), f"{target}: docstring does not name {eqs}"
        return
    missing = sorted(_numbers(eqs) - _docstring_equations(doc))
    assert not missing, f"{target}: docstring does not name eq. {missing} ({doc.splitlines()[0] if doc else 'none'})"


def test_the_parser_reads_the_forms_the_docstrings_use():
    assert _docstring_equations("(Eq. 2–4) and eq. 18/77, eq. 45, 46; eq. 1 / 82") == {1, 2, 3, 4, 18, 45, 46, 77, 82}
    assert _docstring_equations("no equation here") == set()


ROOT = DOC.parents[1]
# What only the one function of a mapped equation may hold: (what, pattern, the one file allowed)
SINGLE_SOURCES = [
    ("eq. 5–10 fit coefficients (K1…K21)", r"\b(?:mb|battery)\.K\d{1,2}\b|import[^\n]*\bK\d{1,2}\b",
     "models/battery.py"),
    ("eq. 5–10 fit literals",
     r"(?<![\d.])(?:1\.031|0\.1562|0\.3208|752\.9|6\.603|6056|24\.37|29\.14|13\.51|155\.2|27\.12)(?![\d])",
     "models/battery.py"),
    ("Faraday's constant (M1)", r"96485", "models/coulomb.py"),
    ("the standard molar volume (M7)", r"22\.414", "models/fuel_cell_system.py"),
    ("the fuel cell's inverse curve (M2 inverted)", r"\.GRID_DV\b|\b(?:fc|fcr|fuel_cell)\.table\b",
     "models/fuel_cell.py"),
    ("the Schottky junction (M3)", r"def forward_voltage|def pack_current", "models/diode.py"),
]


@pytest.mark.parametrize(("what", "pattern", "home"), SINGLE_SOURCES, ids=[s[0] for s in SINGLE_SOURCES])
def test_no_second_implementation_of_a_mapped_equation(what, pattern, home):
    """The page's claim: every other place calls the one function. Its constants and inner workings appear in
    the source of that function's module only (package code; tests may check values against it)."""
    rx = re.compile(pattern)
    found = []
    for pkg in ("common", "models", "services", "experiments", "benchmarks"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel != home and rx.search(path.read_text(encoding="utf-8")):
                found.append(rel)
    assert not found, f"{what} outside {home}: {found}"
