"""models/ is pure physics: it imports numpy, scipy, pydantic and the standard library, never the bus or a service."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {"__future__", "math", "collections", "dataclasses", "typing", "numpy", "scipy", "pydantic", "models",
           "common.config"}


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _allowed(name: str) -> bool:
    return any(name == a or name.startswith(a + ".") for a in ALLOWED)


def test_models_import_only_numeric_libraries():
    files = sorted((ROOT / "models").glob("*.py"))
    assert len(files) >= 9
    bad = {f.name: sorted(n for n in _imports(f) if not _allowed(n)) for f in files}
    assert not {k: v for k, v in bad.items() if v}, bad


def test_no_service_but_sim_and_stack_imports_the_simulator():
    offenders = []
    for f in sorted([*(ROOT / "services").rglob("*.py"), *(ROOT / "common").rglob("*.py"),
                     *(ROOT / "models").rglob("*.py")]):
        rel = f.relative_to(ROOT).as_posix()
        if rel.startswith(("services/sim/", "services/stack/")):
            continue
        offenders += [f"{rel}: {n}" for n in _imports(f) if n == "services.sim" or n.startswith("services.sim.")]
    assert not offenders, offenders


def test_no_robot_service_imports_the_experiments():
    """experiments/ runs the simulator; the robot's services (everything but the stack's launcher) must not
    reach it, not even lazily (the collapse detector's drive cycle ships as a recorded file instead)."""
    offenders = []
    for f in sorted((ROOT / "services").rglob("*.py")):
        rel = f.relative_to(ROOT).as_posix()
        if rel.startswith(("services/sim/", "services/stack/")):
            continue
        offenders += [f"{rel}: {n}" for n in _imports(f) if n == "experiments" or n.startswith("experiments.")]
    assert not offenders, offenders


def test_the_checker_sees_a_forbidden_import(tmp_path):
    f = tmp_path / "x.py"
    f.write_text("import zenoh\nfrom services.sim import plant\nfrom numpy import linalg\n")
    assert {n for n in _imports(f) if not _allowed(n)} == {"zenoh", "services.sim"}
