"""companion.progress: a tqdm bar only when enabled and stderr is a terminal; every item either way."""

from __future__ import annotations

import io
import sys

import pytest

from companion.progress import bars_shown, progress, write


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_terminal_gets_a_bar_and_every_item(monkeypatch: pytest.MonkeyPatch) -> None:
    err = _Tty()
    monkeypatch.setattr(sys, "stderr", err)
    assert bars_shown()
    items = list(progress(iter(range(5)), total=5, desc="render"))
    assert items == [0, 1, 2, 3, 4]
    assert "render" in err.getvalue() and "/5 " in err.getvalue()  # the bar, with its total


def test_no_progress_gives_no_bar(monkeypatch: pytest.MonkeyPatch) -> None:
    err = _Tty()
    monkeypatch.setattr(sys, "stderr", err)
    src = iter(range(5))
    it = progress(src, total=5, desc="render", enabled=False)
    assert it is src  # the iterable itself, no wrapper
    assert list(it) == [0, 1, 2, 3, 4]
    assert err.getvalue() == ""
    assert not bars_shown(False)


def test_not_a_terminal_gives_no_bar(monkeypatch: pytest.MonkeyPatch) -> None:
    err = io.StringIO()  # a pipe or a log file
    monkeypatch.setattr(sys, "stderr", err)
    assert not bars_shown()
    assert list(progress([1, 2, 3], total=3, desc="replay")) == [1, 2, 3]
    assert err.getvalue() == ""


def test_write_prints_the_line(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(sys, "stderr", _Tty())
    for _ in progress(range(2), total=2, desc="sweep"):
        write("a flight done")
    assert capsys.readouterr().out.count("a flight done") == 2
