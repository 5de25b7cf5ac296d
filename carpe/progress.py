"""Progress for every long job: a tqdm bar on a terminal, plain periodic lines elsewhere (a CI log, a pipe).

tqdm writes `\r`-rewritten lines, which a log file keeps as one long line per update; off a terminal a job
instead prints `desc: N/TOTAL unit (P %)` at most every `every_s` seconds, and once at the end. `enabled=False`
(a command's --quiet) prints nothing either way.
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

LINE_EVERY_S = 10.0


class _Lines:
    """tqdm's interface as far as carpe uses it (update, set_postfix_str, close, the context manager)."""

    def __init__(self, total: int | None, desc: str, unit: str, initial: int, every_s: float, stream: TextIO) -> None:
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.every_s, self.stream = every_s, stream
        self.postfix = ""
        self._last = time.monotonic()  # when to print only; nothing decided reads it
        self._closed = False

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self._last >= self.every_s:
            self._last = now
            self._print()

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        self.postfix = text

    def set_description(self, desc: str, refresh: bool = True) -> None:
        self.desc = desc

    def _print(self) -> None:
        share = f" ({100.0 * self.n / self.total:.0f} %)" if self.total else ""
        total = f"/{self.total}" if self.total else ""
        postfix = f", {self.postfix}" if self.postfix else ""
        print(f"{self.desc}: {self.n}{total} {self.unit}{share}{postfix}", file=self.stream, flush=True)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._print()

    def __enter__(self) -> _Lines:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Silent(_Lines):
    def _print(self) -> None:
        return None


def progress(
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    enabled: bool = True,
    initial: int = 0,
    every_s: float = LINE_EVERY_S,
    stream: TextIO | None = None,
) -> Any:
    """A progress bar (tqdm) on a terminal, periodic lines off one, nothing when not `enabled`."""
    stream = sys.stderr if stream is None else stream
    if not enabled:
        return _Silent(total, desc, unit, initial, every_s, stream)
    if stream.isatty():
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit=unit, initial=initial, file=stream)
    return _Lines(total, desc, unit, initial, every_s, stream)
