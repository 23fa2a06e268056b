"""Progress for long work: a bar with rate and time left on a terminal, silence otherwise."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

T = TypeVar("T")


def progress_enabled(quiet: bool = False) -> bool:
    """Bars only on a terminal and never with ``--quiet``."""
    return not quiet and sys.stdout.isatty()


def _nothing(n: int = 1) -> None:
    """``advance`` when no bar is shown."""


@contextmanager
def progress_bar(
    total: int, *, label: str, unit: str = "", per_minute: bool = False, enabled: bool
) -> Iterator[Callable[..., None]]:
    """Yield ``advance(n=1)``; when ``enabled``, draw done/total, the rate in ``unit`` per second
    (or per minute) and the time left."""
    if not enabled:
        yield _nothing
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    scale, per = (60.0, "min") if per_minute else (1.0, "s")
    rate_unit = f"{unit}/{per}" if unit else f"/{per}"

    class RateColumn(ProgressColumn):
        def render(self, task: Any) -> Text:
            speed = task.finished_speed or task.speed
            return Text(f"{speed * scale:.2f} {rate_unit}" if speed else f"-- {rate_unit}")

    columns = (TextColumn(label), BarColumn(), MofNCompleteColumn(), RateColumn(), TimeRemainingColumn())
    with Progress(*columns, transient=True) as bar:
        task = bar.add_task(label, total=total)
        yield lambda n=1: bar.advance(task, n)


def progress_iter(items: Iterable[T], *, total: int, label: str, enabled: bool) -> Iterator[T]:
    """Yield ``items``, drawing a bar (done/total, rate, time left) when ``enabled``."""
    with progress_bar(total, label=label, enabled=enabled) as advance:
        for item in items:
            yield item
            advance()
