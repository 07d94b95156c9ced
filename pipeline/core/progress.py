"""Progress bars and messages for stage runs (rich)."""

from __future__ import annotations

import time

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

console = Console(stderr=True, highlight=False, soft_wrap=True)


def track(progress, iterable, description: str, total: int | None = None):
    """Yield the items of `iterable`, advancing a task of `progress` (anything with
    `task(description, total)`) by one after each; total defaults to len(iterable)."""
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)
    t = progress.task(description, total)
    for item in iterable:
        yield item
        t.advance()
    t.done()


class StageProgress:
    """What a running stage uses to report progress and warnings.

    `task(description, total)` returns a handle with `advance(n)`; `track(iterable, ...)`
    wraps an iterable. A bar appears only once the stage has run for `delay_s` seconds,
    so fast stages stay quiet. `timings` lists each finished task's description and wall
    seconds, in the order they finished (the stage's artifact records them).
    """

    def __init__(self, stage: str, enabled: bool = True, delay_s: float = 1.0):
        self.stage = stage
        self.enabled = enabled and console.is_terminal
        self.delay_s = delay_s
        self.warnings: list[str] = []
        self.timings: list[dict] = []
        self._progress: Progress | None = None
        self._started = time.monotonic()

    def _ensure(self) -> Progress | None:
        if not self.enabled:
            return None
        if self._progress is None:
            self._progress = Progress(
                SpinnerColumn(),
                TextColumn("[bold]{task.fields[stage]}[/] {task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                console=console,
                transient=True,
            )
            self._progress.start()
        return self._progress

    def task(self, description: str, total: float | None = None) -> "_Task":
        return _Task(self, description, total)

    def track(self, iterable, description: str, total: int | None = None):
        return track(self, iterable, description, total)

    def info(self, message: str) -> None:
        console.print(f"[dim]{self.stage}:[/] {escape(message)}")

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        console.print(f"[yellow]{self.stage}: warning:[/] {escape(message)}")

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None


class _Task:
    def __init__(self, owner: StageProgress, description: str, total):
        self.owner = owner
        self.description = description
        self.total = total
        self.completed = 0.0
        self._id = None
        self._t0 = time.monotonic()
        self._finished = False

    def _sync(self) -> None:
        if time.monotonic() - self.owner._started < self.owner.delay_s:
            return
        prog = self.owner._ensure()
        if prog is None:
            return
        if self._id is None:
            self._id = prog.add_task(self.description, total=self.total, stage=self.owner.stage)
        prog.update(self._id, completed=self.completed, total=self.total, description=self.description)

    def advance(self, n: float = 1.0, description: str | None = None) -> None:
        self.completed += n
        if description:
            self.description = description
        self._sync()

    def done(self) -> None:
        if not self._finished:
            self._finished = True
            self.owner.timings.append({"task": self.description, "seconds": round(time.monotonic() - self._t0, 3)})
        if self.total is not None:
            self.completed = self.total
        self._sync()
        if self._id is not None and self.owner._progress is not None:
            self.owner._progress.remove_task(self._id)
