"""Every ``companion`` and ``sitl`` command's ``--help`` says what the command does and what each option is, with
its default (issue 24)."""

from __future__ import annotations

import argparse
import importlib
from types import ModuleType

import pytest

from companion.cli import main as companion_main
from companion.cli._dispatch import _help_of, build_parser
from companion.cli._help import DefaultsHelpFormatter, default_text
from sitl import cli as sitl_cli

COMMANDS = [("companion", n, m) for n, m in companion_main.COMMANDS.items()]
COMMANDS += [("sitl", n, m) for n, m in sitl_cli.COMMANDS.items()]


def _parser(prog: str, name: str, module: ModuleType) -> argparse.ArgumentParser:
    """The command's parser as ``companion.cli._dispatch.dispatch`` builds it."""
    parser = argparse.ArgumentParser(
        prog=f"{prog} {name}", description=module.__doc__, formatter_class=DefaultsHelpFormatter
    )
    module.add_arguments(parser)
    return parser


@pytest.mark.parametrize(("prog", "name", "module_name"), COMMANDS, ids=[f"{p} {n}" for p, n, _ in COMMANDS])
def test_every_option_has_help_and_shows_its_default(prog: str, name: str, module_name: str) -> None:
    module = importlib.import_module(module_name)
    assert (module.__doc__ or "").strip(), f"{prog} {name}: no description (module docstring)"
    assert _help_of(module_name), f"{prog} {name}: no one-line help in `{prog} --help`"
    parser = _parser(prog, name, module)
    formatter = parser._get_formatter()
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        opt = "/".join(action.option_strings) or action.dest
        assert isinstance(action.help, str) and action.help.strip(), f"{prog} {name} {opt}: no help text"
        if action.required or default_text(action.default) is None:
            continue
        shown = formatter._get_help_string(action) or ""
        assert "default" in shown.lower(), f"{prog} {name} {opt}: help does not show the default"
    parser.format_help()  # every %-placeholder in the help strings expands


def test_the_check_fails_on_an_option_without_help() -> None:
    """What the test above catches: an option with no help, or one whose default --help does not show."""
    parser = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter)
    no_help = parser.add_argument("--epochs", type=int, default=40)
    assert no_help.help is None
    with_help = parser.add_argument("--lr", type=float, default=1e-3, help="learning rate")
    worded = parser.add_argument("--model", default="/x.pt", help="checkpoint (default: the shipped one)")
    fmt = parser._get_formatter()
    assert fmt._get_help_string(with_help) == "learning rate (default: 0.001)"
    assert fmt._get_help_string(worded) == "checkpoint (default: the shipped one)"  # not said twice


def test_default_text() -> None:
    assert default_text((160, 112)) == "160 112"
    assert default_text(None) is None and default_text(False) is None and default_text([]) is None
    assert default_text(0) == "0" and default_text(0.0) == "0.0"


@pytest.mark.parametrize("prog", ["companion", "sitl"])
def test_top_level_help_describes_every_command(prog: str, capsys: pytest.CaptureFixture[str]) -> None:
    cli = companion_main if prog == "companion" else sitl_cli
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert f"`{prog}`:" in out  # the description
    sub = next(a for a in build_parser(prog, "", cli.COMMANDS)._actions if isinstance(a, argparse._SubParsersAction))
    assert [c.dest for c in sub._choices_actions] == list(cli.COMMANDS)
    for choice in sub._choices_actions:
        assert choice.help, f"{prog} {choice.dest}: no one-line help"
        assert choice.dest in out
    top = build_parser(prog, "", cli.COMMANDS)
    for action in top._actions:  # the options before COMMAND (-v, --version, ...)
        if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
            continue
        opt = "/".join(action.option_strings)
        assert isinstance(action.help, str) and action.help.strip(), f"{prog} {opt}: no help text"
        if isinstance(action, argparse._CountAction | argparse._VersionAction) or default_text(action.default) is None:
            continue
        shown = top._get_formatter()._get_help_string(action) or ""
        assert "default" in shown.lower(), f"{prog} {opt}: help does not show the default"


def test_command_help_through_the_real_entry_point(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        companion_main.main(["train", "--help"])
    assert exc.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "--epochs EPOCHS" in out and "(default: 40)" in out
    assert "--crop W H random training crop (0 0 = full frames) (default: 160 112)" in out
