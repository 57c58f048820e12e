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
    parser.add_argument("--version", action="version", version=f"%(prog)s (turbine-loc) {_version()}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    parser.add_argument(
        "--log-format",
        choices=["auto", "text", "journald"],
        default="auto",
        help="text: time, level, logger, message; journald: a syslog priority prefix (<6>) and no time stamp, "
        "for a systemd service (the journal stamps and ranks each line); auto (default): journald when stderr "
        "is the journal (JOURNAL_STREAM), else text",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in commands.items():
        # Parse lazily: the module (and its heavy imports) loads only for the chosen command.
        sub.add_parser(name, help=_help_of(module_name), add_help=False)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("turbine-loc")
    except PackageNotFoundError:
        return "unknown (not installed)"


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


#: logging level -> syslog priority (sd-daemon(3)'s ``<N>`` line prefix, which journald reads off stderr)
_SYSLOG_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


class JournaldFormatter(logging.Formatter):
    """``<priority>logger: message``: journald stamps each line itself and ranks it by the prefix."""

    def __init__(self) -> None:
        super().__init__("%(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        levels = sorted(_SYSLOG_PRIORITY)
        prio = _SYSLOG_PRIORITY[max((lv for lv in levels if lv <= record.levelno), default=logging.DEBUG)]
        # a multi-line record (a traceback) stays one journal entry per line, each with the priority
        return "\n".join(f"<{prio}>{line}" for line in super().format(record).splitlines())


def stderr_is_journal() -> bool:
    """Whether stderr is systemd's journal stream (``JOURNAL_STREAM`` = its ``device:inode``, systemd.exec(5))."""
    import os

    stream = os.environ.get("JOURNAL_STREAM", "")
    dev, _, ino = stream.partition(":")
    try:
        st = os.fstat(sys.stderr.fileno())
        return bool(stream) and (st.st_dev, st.st_ino) == (int(dev), int(ino))
    except (ValueError, OSError, AttributeError):
        return False


def configure_logging(verbosity: int, log_format: str = "auto", base_level: int = logging.WARNING) -> None:
    """Logging for a command: ``base_level`` (the command's ``LOG_LEVEL``, else WARNING), each ``-v`` one step
    more (INFO, then DEBUG); ``log_format`` text, journald or auto (see ``--log-format``)."""
    steps = [logging.ERROR, logging.WARNING, logging.INFO, logging.DEBUG]
    start = steps.index(base_level) if base_level in steps else 1
    level = steps[min(len(steps) - 1, start + max(0, verbosity))]
    journald = log_format == "journald" or (log_format == "auto" and stderr_is_journal())
    handler = logging.StreamHandler()
    handler.setFormatter(
        JournaldFormatter() if journald else logging.Formatter("%(asctime)s %(levelname).1s %(name)s: %(message)s")
    )
    handler.set_name(_HANDLER_NAME)
    root = logging.getLogger()
    for h in [h for h in root.handlers if h.get_name() == _HANDLER_NAME]:  # ours from an earlier call only
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level)


_HANDLER_NAME = "turbine-loc-cli"

#: a third-party package a command may import -> the extra that installs it (pyproject.toml)
_EXTRA_OF = {"matplotlib": "report", "evo": "sitl", "pytest": "dev"}


def _installed(module_name: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(module_name) is not None
    except (ImportError, ValueError):
        return False


def _missing_extra(prog: str, command: str, exc: ModuleNotFoundError) -> int:
    """One line naming the extra to install for a package the onboard install leaves out; re-raises others."""
    top = (exc.name or "").split(".")[0]
    if top not in _EXTRA_OF:
        raise exc
    print(
        f"{prog} {command}: error: needs {top}, which the onboard install leaves out: "
        f"pip install 'turbine-loc[{_EXTRA_OF[top]}]'",
        file=sys.stderr,
    )
    return 1


def dispatch(prog: str, description: str, commands: dict[str, str], argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = build_parser(prog, description, commands)
    ns, rest = top.parse_known_args(argv)
    if ns.command is None:
        top.print_help()
        return 2
    try:
        module = importlib.import_module(commands[ns.command])
        fmt = DefaultsHelpFormatter  # every option's default in --help
        parser = argparse.ArgumentParser(prog=f"{prog} {ns.command}", description=module.__doc__, formatter_class=fmt)
        module.add_arguments(parser)
    except ModuleNotFoundError as exc:
        return _missing_extra(prog, ns.command, exc)
    args = parser.parse_args(rest)
    extra, needed = getattr(module, "NEEDS_EXTRA", ("", ()))
    missing = [name for name in needed if not _installed(name)]
    if missing:  # before any work: the command would fail half-way through (a late, lazy import)
        print(f"{prog} {ns.command}: error: needs {', '.join(missing)}, which the onboard install leaves out: "
              f"pip install 'turbine-loc[{extra}]'", file=sys.stderr)
        return 1
    configure_logging(ns.verbose, ns.log_format, getattr(module, "LOG_LEVEL", logging.WARNING))
    try:
        return int(module.run(args) or 0)
    except TurbineLocError as exc:
        print(f"{prog} {ns.command}: error: {exc}", file=sys.stderr)
        return 1
    except ModuleNotFoundError as exc:
        return _missing_extra(prog, ns.command, exc)
    except KeyboardInterrupt:
        print(f"{prog} {ns.command}: interrupted", file=sys.stderr)
        return 130
