"""Shared command-line plumbing: lazy sub-command modules, one-line errors, logging set-up.

Each sub-command lives in its own module exposing::

    HELP: str                                       # one line for --help
    def add_arguments(parser: argparse.ArgumentParser) -> None
    def run(args: argparse.Namespace) -> int        # thin: parse -> typed library call -> print

Modules are imported only when their command runs, so ``--help`` and light commands never pay for
torch or gtsam imports.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from companion.cli._help import DefaultsHelpFormatter
from companion.errors import TurbineLocError


def build_parser(prog: str, description: str, commands: dict[str, str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in commands.items():
        # Parse lazily: the module (and its heavy imports) loads only for the chosen command.
        sub.add_parser(name, help=_help_of(module_name), add_help=False)
    return parser


def _help_of(module_name: str) -> str:
    """First line of the module's docstring, read from its source without importing it."""
    import ast
    import importlib.util

    spec = importlib.util.find_spec(module_name)
    if spec is None or spec.origin is None:
        return "(not installed)"
    try:
        with open(spec.origin, encoding="utf-8") as fh:
            doc = ast.get_docstring(ast.parse(fh.read()))
    except (OSError, SyntaxError):
        return ""
    return doc.strip().splitlines()[0] if doc else ""


def configure_logging(verbosity: int) -> None:
    level = logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(asctime)s %(levelname).1s %(name)s: %(message)s")


def dispatch(prog: str, description: str, commands: dict[str, str], argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = build_parser(prog, description, commands)
    ns, rest = top.parse_known_args(argv)
    if ns.command is None:
        top.print_help()
        return 2
    module = importlib.import_module(commands[ns.command])
    fmt = DefaultsHelpFormatter  # every option's default in --help
    parser = argparse.ArgumentParser(prog=f"{prog} {ns.command}", description=module.__doc__, formatter_class=fmt)
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    configure_logging(ns.verbose)
    try:
        return int(module.run(args) or 0)
    except TurbineLocError as exc:
        print(f"{prog} {ns.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog} {ns.command}: interrupted", file=sys.stderr)
        return 130
