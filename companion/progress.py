"""Progress bars for the long commands (training, evaluation, replay, dataset rendering, the paper evaluation).

:func:`progress` wraps an iterable in a tqdm bar on stderr when ``enabled`` and stderr is a terminal, and
returns the iterable itself otherwise (``--no-progress``, a pipe, a log file, CI), so logs never fill with bar
redraws. :func:`write` prints a line without breaking a bar that is being drawn. tqdm is imported only when
a bar is shown.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import TypeVar

T = TypeVar("T")


def bars_shown(enabled: bool = True) -> bool:
    """Whether :func:`progress` draws a bar: ``enabled`` and stderr is a terminal."""
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(enabled and isatty is not None and isatty())


def progress(
    iterable: Iterable[T], total: int | None = None, desc: str | None = None, enabled: bool = True
) -> Iterable[T]:
    """``iterable`` with a progress bar of ``total`` steps named ``desc`` (see the module docstring)."""
    if not bars_shown(enabled):
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, dynamic_ncols=True, leave=False, file=sys.stderr)


def write(line: str) -> None:
    """Print ``line`` to stdout, above any progress bar being drawn."""
    if "tqdm" in sys.modules:
        from tqdm import tqdm

        tqdm.write(line, file=sys.stdout)
    else:
        print(line, flush=True)

