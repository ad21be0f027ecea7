"""docs/faults.md documents every `--fault` kind with its parameters and an example that parses."""

from __future__ import annotations

import re

from services.sim.faults import _PARAMS, KINDS, describe, parse_fault
from tests.conftest import ROOT

DOC = (ROOT / "docs" / "faults.md").read_text()


def rows() -> dict[str, str]:
    return {m.group(1): m.group(0) for m in re.finditer(r"^\| `(\w+)` \|.*$", DOC, re.M)}


def test_every_kind_has_a_row_naming_its_parameters_and_an_example_that_parses():
    table = rows()
    assert set(KINDS) <= set(table), f"not documented: {set(KINDS) - set(table)}"
    for kind in KINDS:
        row = table[kind]
        for param in _PARAMS[kind]:
            assert f"`{param}`" in row, f"{kind}: parameter {param} not documented"
        example = re.findall(r"`([a-z_0-9]+:[^`]*)`", row)[-1]
        f = parse_fault(example)
        assert f.kind == kind
        assert describe(f).startswith(kind)  # the words the summary prints


def test_defaults_are_as_documented():
    f = parse_fault("gps_outage")
    assert f.start_s == 0.0 and f.permanent and "until the run ends" in describe(f)
    g = parse_fault("gps_outage:start=10,duration=5")
    assert describe(g).startswith("gps_outage from 10 s to 15 s")
    assert "for good" in describe(parse_fault("fc_h2_out:start=60"))


def test_readme_links_the_fault_kinds():
    assert "[faults](docs/faults.md)" in (ROOT / "README.md").read_text()
    assert "## Injected faults" in DOC
