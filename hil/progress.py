"""Progress of long work (a run's cycles, a comparison's runs, a replay's frames, a campaign's
cases): a tqdm bar with rate and ETA when stderr is a terminal, plain periodic lines on stdout
otherwise (a CI log, a pipe), nothing with ``quiet``.

tqdm rather than rich: it is one small pure-Python package with no dependencies of its own,
draws on any terminal, and is what python-can's and Dask's users already have
(``tqdm.dask.TqdmCallback``). The bar goes to stderr and is cleared when done (``leave=False``),
so stderr keeps only the one line that says why a command failed; the plain lines go to stdout
with the run's report.

::

    with Progress(total=6000, desc="demo", unit="cycle") as bar:
        for ...:
            bar.update()
"""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import IO, Any

PLAIN_INTERVAL_S = 10.0
"""Seconds between two plain progress lines (not on a terminal)."""


def _duration(seconds: float) -> str:
    seconds = max(0.0, seconds)
    if seconds < 60.0:
        return f"{seconds:.0f} s"
    minutes, sec = divmod(round(seconds), 60)
    if minutes < 60:
        return f"{minutes} min {sec:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


class Progress:
    """Count work done against ``total`` (``None``: unknown) and show it.

    ``tty`` decides the form (default: whether stderr is a terminal); ``quiet`` shows
    nothing. ``clock`` is injectable so that the plain lines' timing is testable without
    waiting.
    """

    def __init__(
        self,
        total: int | None,
        desc: str,
        unit: str = "it",
        *,
        quiet: bool = False,
        tty: bool | None = None,
        out: IO[str] | None = None,
        interval_s: float | None = None,
        clock: Any = time.monotonic,
    ) -> None:
        self.total = total
        self.desc = desc
        self.unit = unit
        self.done = 0
        self._quiet = quiet
        self._clock = clock
        self._start = clock()
        self._last_line = self._start
        # None: the module's PLAIN_INTERVAL_S, read now (a test may set it)
        self._interval_s = PLAIN_INTERVAL_S if interval_s is None else interval_s
        self._out = out
        self._bar: Any = None
        if quiet:
            return
        if tty is None:
            tty = sys.stderr.isatty()
        if tty:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True)

    def update(self, n: int = 1) -> None:
        self.done += n
        if self._quiet:
            return
        if self._bar is not None:
            self._bar.update(n)
            return
        now = self._clock()
        if now - self._last_line >= self._interval_s:
            self._last_line = now
            print(self.line(now), file=self._out or sys.stdout, flush=True)

    def line(self, now: float | None = None) -> str:
        """The plain progress line: done of total, percent, rate and ETA."""
        elapsed = (self._clock() if now is None else now) - self._start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        if self.total:
            eta = (self.total - self.done) / rate if rate > 0 else float("inf")
            eta_text = _duration(eta) if eta != float("inf") else "unknown"
            return (
                f"{self.desc}: {self.done}/{self.total} {self.unit}s "
                f"({100.0 * self.done / self.total:.0f} %), {rate:.1f} {self.unit}s/s, "
                f"ETA {eta_text}"
            )
        return f"{self.desc}: {self.done} {self.unit}s, {rate:.1f} {self.unit}s/s"

    def summary(self, now: float | None = None) -> str:
        """The summary table of the work done (markdown, as the reports print their tables):
        what, how many, wall time, rate."""
        elapsed = (self._clock() if now is None else now) - self._start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        return (
            "| work | done | wall time | rate |\n|---|---|---|---|\n"
            f"| {self.desc} | {self.done} {self.unit}s | {elapsed:.1f} s | "
            f"{rate:.1f} {self.unit}s/s |"
        )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
