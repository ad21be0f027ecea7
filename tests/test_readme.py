"""Every command in README.md runs as written on a fresh clone.

The ```sh blocks of README.md are the commands. A block preceded by ``<!-- readme-test: help -->``
holds those that need the robot, a running stack, or run for minutes: each of those must parse as
written (the same argparse tree `hpr` runs) and its ``--help`` must work; a ``make`` target must
exist. Every other command runs, in order (the report reads the recording the first one makes), in a
folder that holds only what a clone has — ``examples/`` and ``deploy/`` — with its own rendezvous.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from common.cli import build_parser
from tests.conftest import ROOT

README = ROOT / "README.md"
BLOCK = re.compile(r"(<!-- readme-test: (?P<mode>\w+) -->\n)?```sh\n(?P<body>.*?)```", re.S)
COMMAND_TIMEOUT_S = 600.0  # generous: a deadline, not a measurement (the lockstep mission takes ~1 min loaded)


def commands(mode: str | None) -> list[list[str]]:
    out = []
    for m in BLOCK.finditer(README.read_text()):
        if m.group("mode") != mode:
            continue
        for line in m.group("body").splitlines():
            argv = shlex.split(line, comments=True)
            if argv:
                out.append(argv)
    return out


RUN = commands(None)
HELP = commands("help")


def test_the_readme_has_both_kinds():
    assert RUN and HELP
    assert {argv[0] for argv in RUN} == {"hpr"} and {argv[0] for argv in HELP} <= {"hpr", "make"}
    assert [c for c in HELP if c[0] == "make"] == [["make", "run"], ["make", "test"]]


def test_the_example_inputs_are_each_used_by_a_readme_command():
    used = " ".join(" ".join(argv) for argv in RUN)
    inputs = [p for p in (ROOT / "examples").rglob("*") if p.is_file() and p.suffix != ".py"]
    missing = [str(p.relative_to(ROOT)) for p in inputs if str(p.relative_to(ROOT)) not in used]
    # the lla mission is docs/missions.md's second example; every other input is on a README line
    assert missing == ["examples/mission-lla.json"], missing


def command_path(argv: list[str]) -> list[str]:
    """The subcommand words of an `hpr` command line (``hpr power set-sources X`` → power, set-sources)."""
    parser, path = build_parser(), []
    for word in argv[1:]:
        subs = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
        if not subs or word not in subs[0].choices:
            break
        parser = subs[0].choices[word]
        path.append(word)
    return path


@pytest.mark.parametrize("argv", HELP, ids=[" ".join(a) for a in HELP])
def test_a_command_that_needs_the_robot_parses_and_has_help(argv, monkeypatch):
    monkeypatch.chdir(ROOT)  # the paths on the line are the clone's
    if argv[0] == "make":
        assert re.search(rf"^{argv[1]}:", (ROOT / "Makefile").read_text(), re.M), argv
        return
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        args = build_parser().parse_args(argv[1:])  # as written: an unknown option or value exits 2
    assert getattr(args, "func", None) is not None, argv
    if args.command == "run":  # the service's own options
        from common.cli import prepare_run

        prepare_run(args.service, args.rest, raising=True)
    path = command_path(argv)
    r = subprocess.run([sys.executable, "-m", "common.cli", *path, "--help"], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "usage: hpr" in r.stdout, r.stderr


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> Path:
    """A folder with what a fresh clone has that the commands read (examples/, deploy/)."""
    d = tmp_path_factory.mktemp("clone")
    for name in ("examples", "deploy"):
        (d / name).symlink_to(ROOT / name)
    (d / "tmp").mkdir()
    return d


@pytest.mark.long
@pytest.mark.slow  # the whole README: two lockstep missions, a replay, the detector, ≈ 3–5 min on 2 busy cores
def test_every_readme_command_runs_as_written(clone, rendezvous):
    hpr = Path(sys.executable).with_name("hpr")
    env = dict(os.environ, HPR_RENDEZVOUS=rendezvous, TMPDIR=str(clone / "tmp"), PYTHONUNBUFFERED="1",
               PATH=f"{hpr.parent}{os.pathsep}{os.environ.get('PATH', '')}")
    env.pop("HPR_CONFIG", None)
    (clone / ".venv").symlink_to(Path(sys.prefix))  # `hpr deploy install --venv .venv`
    for argv in RUN:
        r = subprocess.run(argv, cwd=clone, env=env, capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S)
        assert r.returncode == 0, f"{shlex.join(argv)} exited {r.returncode}: {r.stderr[-2000:]}"
    assert (clone / "run.mcap").stat().st_size > 0 and (clone / "report" / "summary.md").is_file()
    assert (clone / "units" / "hpr.target").is_file()
    assert list((clone / "tmp").glob("hpr-up-*")) == []  # no run folder left behind
    made = [p.name for p in clone.iterdir() if p.name not in ("examples", "deploy", "tmp", ".venv")]
    assert made and not [p for p in made if not ignored(p)], "README outputs git status would show"


OUTPUT_FLAGS = ("--out", "--csv", "--prefix", "--record")  # the README commands' flags that name what they write


def ignored(name: str) -> bool:
    """``name`` at the top of the checkout (a file, or a folder: ``name/``) is covered by .gitignore."""
    return any(subprocess.run(["git", "check-ignore", "-q", "--no-index", n], cwd=ROOT).returncode == 0
               for n in (name, name + "/"))


def test_what_the_readme_commands_write_is_ignored_by_git():
    outputs = {argv[k + 1].rstrip("/") for argv in RUN for k, a in enumerate(argv[:-1]) if a in OUTPUT_FLAGS}
    outputs |= {a for argv in RUN for a in argv if a.endswith(".csv.gz") and not a.startswith("examples/")}
    assert {"report", "units", "trace.csv.gz", "run.mcap"} <= outputs
    assert [o for o in outputs if not ignored(o)] == []
