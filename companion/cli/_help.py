"""The ``--help`` formatter of every ``companion`` and ``sitl`` sub-command: each option's default is shown.

:class:`DefaultsHelpFormatter` appends `` (default: VALUE)`` to an option's help unless the help already says
its default (``%(default)s`` or the word "default"), or there is nothing to show: no default (None), a flag that
is off (False), an empty list. Sequences print as on the command line (``--crop 160 112``). Imports nothing but
argparse, so ``--help`` stays fast.
"""

from __future__ import annotations

import argparse


def default_text(value: object) -> str | None:
    """How a default reads in ``--help``, or None when there is nothing worth showing."""
    if value is None or value is False or value is argparse.SUPPRESS:
        return None
    if isinstance(value, list | tuple):
        return " ".join(str(v) for v in value) if value else None
    return str(value)


def says_default(help_text: str) -> bool:
    """Whether an option's help already states its default (by ``%(default)s`` or in words)."""
    return "%(default)" in help_text or "default" in help_text.lower()


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """argparse's formatter plus each option's default (see the module docstring)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help
        if not text or text is argparse.SUPPRESS or says_default(text):
            return text
        if not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text  # a required positional has no default
        shown = default_text(action.default)
        if shown is None:
            return text
        return f"{text} (default: {shown.replace('%', '%%')})"
