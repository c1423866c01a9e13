"""A rich progress bar fed by the capture sequence's ``(phase, fraction, detail)`` callback."""

from __future__ import annotations

from types import TracebackType

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn


class CaptureProgress:
    def __init__(self, title: str, console: Console | None = None) -> None:
        self.console = console or Console(stderr=True)
        self._progress = Progress(
            TextColumn("[bold]{task.fields[phase]:<10}"),
            BarColumn(),
            TextColumn("{task.percentage:>3.0f}%"),
            TextColumn("{task.fields[detail]}"),
            TimeElapsedColumn(),
            console=self.console,
            transient=False,
        )
        self.title = title
        self._task: TaskID | None = None

    def __enter__(self) -> CaptureProgress:
        self._progress.__enter__()
        self._task = self._progress.add_task(
            self.title, total=1.0, phase="start", detail=self.title
        )
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            self._progress.__exit__(exc_type, exc, tb)
        except OSError:  # the terminal went away (SIGHUP): nothing left to draw on
            pass

    def update(self, phase: str, fraction: float, detail: str = "") -> None:
        if self._task is None:
            return
        if phase == "processing":  # its own bar: acquisition is finished
            if fraction == 0.0:
                self._task = self._progress.add_task(
                    "processing", total=1.0, phase=phase, detail=detail
                )
                return
        self._progress.update(
            self._task, completed=min(max(fraction, 0.0), 1.0), phase=phase, detail=detail
        )
