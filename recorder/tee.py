"""Several recorders as one: `carpe run --record X --live P` hands the runner one factory that builds both.

The runner takes one `recorder_factory` (carpe.runner.RecorderFactory: a recorder has `record(result)` and
`close(ended) -> report`, and is a context manager). `tee_factory` composes any number of them without the runner
knowing: each frame goes to every part in order, and closing closes every part, even when one fails.
"""

from __future__ import annotations

from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any

from carpe.pipeline import FrameResult


@dataclass(frozen=True)
class TeeReport:
    """The parts' reports, in order; `describe()` is theirs, one per line."""

    reports: tuple[Any, ...]

    def describe(self) -> str:
        return "\n  ".join(report.describe() for report in self.reports)  # the run summary indents the first


class Tee:
    """Recorders built by `tee_factory`; each part is closed by the ExitStack it was entered on."""

    def __init__(self, parts: list[Any], stack: ExitStack) -> None:
        self.parts = parts
        self._stack = stack

    def record(self, result: FrameResult) -> None:
        for part in self.parts:
            part.record(result)

    def close(self, ended: str) -> TeeReport:
        with self._stack:  # every part is exited (so closed) even when one's close raises
            return TeeReport(tuple(part.close(ended) for part in self.parts))

    def __enter__(self) -> Tee:
        return self

    def __exit__(self, kind, error, traceback) -> bool | None:
        return self._stack.__exit__(kind, error, traceback)


def tee_factory(*factories):
    """One recorder factory for the runner from several: the parts are built in order (and the ones already built
    are closed when a later one fails to build), frames reach them in order."""

    def build(pipeline, info, config) -> Tee:
        with ExitStack() as stack:
            parts = [stack.enter_context(factory(pipeline, info, config)) for factory in factories]
            return Tee(parts, stack.pop_all())

    return build
