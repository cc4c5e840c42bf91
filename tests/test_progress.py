"""hil/progress.py: plain lines at the interval (an injected clock), nothing when quiet, a tqdm
bar on a terminal that leaves nothing behind."""

from __future__ import annotations

import io

from hil.progress import Progress


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_plain_lines_come_at_the_interval_with_rate_and_eta() -> None:
    clock, out = Clock(), io.StringIO()
    bar = Progress(100, "demo", "cycle", tty=False, out=out, interval_s=10.0, clock=clock)
    for _ in range(20):
        clock.now += 1.0
        bar.update()
    lines = out.getvalue().splitlines()
    # at t = 10 s (10 done) and t = 20 s (20 done): 1 cycle/s, 90 then 80 to go
    assert lines == [
        "demo: 10/100 cycles (10 %), 1.0 cycles/s, ETA 1 min 30 s",
        "demo: 20/100 cycles (20 %), 1.0 cycles/s, ETA 1 min 20 s",
    ]


def test_unknown_total_has_no_eta() -> None:
    clock = Clock()
    bar = Progress(None, "replay", "frame", tty=False, out=io.StringIO(), clock=clock)
    clock.now += 2.0
    bar.update(50)
    assert bar.line() == "replay: 50 frames, 25.0 frames/s"


def test_quiet_prints_nothing_and_still_counts() -> None:
    clock, out = Clock(), io.StringIO()
    bar = Progress(10, "demo", "cycle", quiet=True, tty=False, out=out, interval_s=0.0, clock=clock)
    for _ in range(10):
        clock.now += 5.0
        bar.update()
    assert out.getvalue() == ""
    assert bar.done == 10


def test_terminal_bar_is_tqdm_on_stderr_and_cleared(capsys) -> None:  # type: ignore[no-untyped-def]
    with Progress(5, "compare", "run", tty=True) as bar:
        for _ in range(5):
            bar.update()
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "compare" in captured.err  # tqdm drew the bar on stderr
    assert "run/s" in captured.err
    # leave=False: the bar's last line is overwritten with blanks, nothing stays on the terminal
    assert captured.err.endswith("\r")
    assert captured.err.rstrip("\r").rsplit("\r", 1)[-1].strip() == ""
