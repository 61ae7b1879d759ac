"""Progress bars on stderr, one kind for every command (click's bars).

A bar shows only when stderr is a terminal and the command is not ``--quiet``; it never writes to
stdout, so tables and results piped from stdout stay clean. Notes printed while a bar is showing
go through :func:`note`, which clears the bar's line first and draws the bar again after.

Three shapes, for the three ways loops are written:

- ``with bar(length=n, label=...) as b: ... b.update(1)``
- ``for x in track(items, label, quiet): ...``
- ``s = Steps(total, start, label, quiet); ... s.advance(loss=...)`` for a ``while`` loop.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any

_active: list[Any] = []  # visible bars, innermost last


def visible(quiet: bool = False) -> bool:
    """Whether a bar would show: not quiet, and stderr is a terminal."""
    if quiet:
        return False
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def _make(iterable: Iterable | None, length: int | None, label: str, quiet: bool,
          show: Callable[[Any], str | None] | None):
    import click

    return click.progressbar(iterable, length=length, label=label, file=sys.stderr,
                             hidden=not visible(quiet), item_show_func=show, show_pos=True)


@contextmanager
def bar(iterable: Iterable | None = None, *, length: int | None = None, label: str = "",
        quiet: bool = False, show: Callable[[Any], str | None] | None = None) -> Iterator[Any]:
    """A click progress bar on stderr (hidden when :func:`visible` is False)."""
    b = _make(iterable, length, label, quiet, show)
    with b:
        if not b.hidden:
            _active.append(b)
        try:
            yield b
        finally:
            if b in _active:
                _active.remove(b)


def track(iterable: Iterable, label: str = "", quiet: bool = False,
          length: int | None = None) -> Iterator[Any]:
    """Iterate with a bar: ``for d in track(range(n), "evaluating", quiet): ...``."""
    with bar(iterable, length=length, label=label, quiet=quiet) as b:
        yield from b


class Steps:
    """A bar for a ``while`` loop of ``total`` steps that may resume at ``start``; shows the
    latest values given to :meth:`advance` (e.g. the loss). Closes itself at ``total``."""

    def __init__(self, total: int, start: int = 0, label: str = "", quiet: bool = False) -> None:
        self._b = _make(None, max(total, 1), label, quiet, lambda s: s)
        self._b.__enter__()
        if not self._b.hidden:
            _active.append(self._b)
        self._b.update(min(start, total))
        self._open = True
        if start >= total:
            self.close()

    def advance(self, n: int = 1, **values: Any) -> None:
        if not self._open:
            return
        info = "  ".join(f"{k} {float(v):.4f}" for k, v in values.items())
        self._b.update(n, info or None)
        if self._b.pos >= self._b.length:
            self.close()

    def close(self) -> None:
        if self._open:
            self._open = False
            if self._b in _active:
                _active.remove(self._b)
            self._b.__exit__(None, None, None)


def note(msg: str) -> None:
    """Print one line on stderr without breaking a bar that is showing."""
    import click

    if _active:
        click.echo("\r\x1b[K", nl=False, err=True)
    click.echo(msg, err=True)
    if _active:  # draw the bar again below the message
        b = _active[-1]
        b._last_line = None  # click redraws only a changed line
        b.render_progress()


Say = Callable[[str, str], None]  # a message sink: say(kind, message), kind note / warning / error


def print_message(kind: str, msg: str) -> None:
    """The default message sink, on stderr and bar-aware: notes as they are, warnings and
    errors (a failed sequence) prefixed."""
    prefix = {"warning": "kittishape: warning: ", "error": "kittishape: "}.get(kind, "")
    note(prefix + msg)
