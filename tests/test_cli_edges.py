"""Usage errors: said by the command that got them, with the closest option or choice, exit 2."""

from __future__ import annotations

import pytest

from common.cli import main


def _error(capsys, *argv: str) -> str:
    with pytest.raises(SystemExit) as exc:
        main(list(argv))
    assert exc.value.code == 2
    return capsys.readouterr().err.strip()


def test_mistyped_flag_is_suggested_and_the_subcommands_help_named(capsys):
    assert _error(capsys, "up", "--sim", "--duraton", "30") == (
        "hpr up: error: unrecognized arguments: --duraton 30 (did you mean --duration?) (see hpr up --help)")


def test_mistyped_flag_of_a_nested_command(capsys):
    err = _error(capsys, "collapse", "detect", "x.csv", "--initail-soc", "0.1")
    assert err.startswith("hpr collapse detect: error: unrecognized arguments: --initail-soc")
    assert "(did you mean --initial-soc?)" in err and err.endswith("(see hpr collapse detect --help)")


def test_mistyped_choice_and_command_are_suggested(capsys):
    assert "(did you mean battery+fc?)" in _error(capsys, "up", "--sim", "--sources", "batery+fc")
    assert _error(capsys, "colapse").startswith("hpr: error: argument COMMAND: invalid choice: 'colapse'")
    assert "(did you mean status?)" in _error(capsys, "power", "stauts")


def test_nothing_close_suggests_nothing(capsys):
    err = _error(capsys, "up", "--zzzzzz")
    assert "did you mean" not in err and err.endswith("(see hpr up --help)")
