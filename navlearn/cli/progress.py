"""Progress on stderr: a bar on a terminal, a line per tenth of the budget in a log.

docs/design.md ("Progress bars") says why this is ours and not tqdm's or rich's.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import click


class ProgressBar:
    """Trials done, the current success rate and time left, on stderr.

    On a terminal, a bar; elsewhere (a log file, a pipe) a plain line at each tenth of
    the budget, at most one every ``LINE_EVERY`` seconds, so a redirected long run still
    says how far it is."""

    LINE_EVERY = 10.0  # seconds between lines when stderr is not a terminal

    def __init__(self, total: int, label: str, quiet: bool) -> None:
        self.enabled = not quiet and sys.stderr.isatty()
        self.lines = not quiet and not self.enabled
        self.total = total
        self.label = label
        self.rate: float | None = None
        self.done = 0
        self._bar: Any = None  # click's ProgressBar, on a terminal
        self._start = time.monotonic()
        self._last_line = self._start
        self._next_tenth = 1
        if self.enabled:
            self._bar = click.progressbar(
                length=total,
                label=label,
                file=sys.stderr,
                show_eta=True,
                show_pos=True,
                item_show_func=lambda _: "" if self.rate is None else f"success {self.rate:.1%}",
            )
            self._bar.__enter__()

    def __call__(self, done: int, rate: float | None) -> None:
        if rate is not None:
            self.rate = rate
        if self._bar is not None:
            self._bar.update(done - self.done, done)
        self.done = done
        if self.lines and self.total > 0 and done * 10 >= self._next_tenth * self.total:
            self._next_tenth = done * 10 // self.total + 1
            now = time.monotonic()
            if now - self._last_line >= self.LINE_EVERY:
                self._last_line = now
                tail = "" if self.rate is None else f", success {self.rate:.1%}"
                click.echo(
                    f"{self.label}: {done}/{self.total} trials{tail}, {now - self._start:.0f} s",
                    err=True,
                )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
            self._bar = None


class PhaseBars:
    """The progress bars of a run made of phases (adapt, demo): ``progress(label, total)``
    makes each phase's bar, and ``echo`` ends the open bar before a line is written."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.bars: list[ProgressBar] = []

    def progress(self, label: str, total: int) -> ProgressBar:
        self.bars.append(ProgressBar(total, label, self.quiet))
        return self.bars[-1]

    def close(self) -> None:
        for b in self.bars:
            b.close()

    def echo(self, msg: str, err: bool = True) -> None:
        self.close()
        click.echo(msg, err=err)
