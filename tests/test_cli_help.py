"""Every option of every `hpr` command documents itself: non-empty help, and the default when it has one.

Walks the whole argparse tree ``hpr`` builds (common/cli.py: the built-ins, every ``services/*/cli.py``,
``experiments/cli.py``) and every service's ``hpr run NAME`` parser, and reads each option's help as
``--help`` prints it (common.cli.HelpFormatter names a default the text does not).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator

import pytest

from common.cli import HelpFormatter, build_parser, has_default, load_service, service_names, service_parser


def parsers() -> Iterator[tuple[str, argparse.ArgumentParser]]:
    todo = [("hpr", build_parser())]
    while todo:
        prog, parser = todo.pop()
        yield prog, parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                todo.extend((f"{prog} {name}", sub) for name, sub in action.choices.items())
    for name in service_names():
        yield f"hpr run {name}", service_parser(load_service(name))


def problems(prog: str, parser: argparse.ArgumentParser) -> list[str]:
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
            continue
        name = "/".join(action.option_strings) or action.dest
        if not (action.help or "").strip() or action.help == argparse.SUPPRESS:
            out.append(f"{prog} {name}: no help text")
            continue
        shown = parser._get_formatter()._expand_help(action)  # what --help prints for it
        if has_default(action) and "default" not in shown.lower():
            out.append(f"{prog} {name}: default {action.default!r} not named in its help")
    return out


ALL = dict(parsers())


def test_every_parser_prints_defaults():
    assert all(isinstance(p._get_formatter(), HelpFormatter) for p in ALL.values())


def test_the_tree_has_every_command():
    assert {"hpr up", "hpr run motion", "hpr experiment controllers", "hpr collapse detect", "hpr power status",
            "hpr deploy install", "hpr gps decode", "hpr sim discharge", "hpr config check"} <= set(ALL)


@pytest.mark.parametrize("prog", sorted(ALL))
def test_every_option_has_help_naming_its_default(prog):
    assert problems(prog, ALL[prog]) == []


def test_up_help_lists_the_fault_kinds_and_defaults():
    from services.sim.faults import KINDS

    text = ALL["hpr up"].format_help()
    assert all(kind in text for kind in KINDS)
    for phrase in ("default: battery+sc+fc", "default: gpc", "default: max", "default: r1", "default: 1)",
                   "default: both full"):
        assert phrase in " ".join(text.split()), phrase
