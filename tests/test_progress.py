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


def _demo(tmp_path, capsys, monkeypatch, *extra: str) -> str:  # type: ignore[no-untyped-def]
    import hil.progress
    from hil.cli import main

    # every update is past the interval: what a long run prints, whatever the machine's speed
    monkeypatch.setattr(hil.progress, "PLAIN_INTERVAL_S", 0.0)
    status = main(["demo", "--out", str(tmp_path), "--duration-s", "0.05", "--no-plots", *extra])
    assert status == 0
    return capsys.readouterr().out


def test_demo_prints_plain_lines_off_a_terminal_and_a_summary(tmp_path, capsys, monkeypatch):  # type: ignore[no-untyped-def]
    out = _demo(tmp_path, capsys, monkeypatch)
    lines = [ln for ln in out.splitlines() if ln.startswith("demo: ")]
    sync_cycles = int(out.split(" SYNC cycles")[0].rsplit("\n", 1)[-1])
    assert len(lines) == sync_cycles  # one per SYNC cycle at interval 0
    assert lines[0].startswith("demo: 1/") and "cycles/s, ETA" in lines[0]
    assert f"| demo | {sync_cycles} cycles |" in out  # the summary table
    assert "| work | done | wall time | rate |" in out


def test_demo_quiet_prints_no_progress_and_no_summary(tmp_path, capsys, monkeypatch):  # type: ignore[no-untyped-def]
    out = _demo(tmp_path, capsys, monkeypatch, "--quiet")
    assert not [ln for ln in out.splitlines() if ln.startswith("demo: ")]
    assert "| work |" not in out
    assert "SYNC cycles" in out  # the report itself stays


def test_replay_onto_bus_counts_frames(tmp_path, capsys, monkeypatch):  # type: ignore[no-untyped-def]
    import hil.progress
    from hil.cli import main

    assert (
        main(["demo", "--out", str(tmp_path), "--duration-s", "0.05", "--no-plots", "--quiet"]) == 0
    )
    monkeypatch.setattr(hil.progress, "PLAIN_INTERVAL_S", 0.0)
    capsys.readouterr()
    log = str(tmp_path / "run.mcap")
    args = ["replay", log, "--onto-bus", "--channel", "progress-test", "--as-fast-as-possible"]
    assert main(args) == 0
    out = capsys.readouterr().out
    sent = int(out.split("sent ")[1].split()[0])
    assert len([ln for ln in out.splitlines() if ln.startswith("replay: ")]) == sent
    assert f"| replay | {sent} frames |" in out
    assert main([*args, "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "replay: " not in out.replace(f"{log}:", "") and "| work |" not in out


def test_compare_counts_runs_and_quiet_drops_the_run_lines(tmp_path, capsys, monkeypatch):  # type: ignore[no-untyped-def]
    """The CLI's side of hil compare's progress: one bar step per finished run (the campaign
    itself is hil/runs/compare.py's, exercised in tests/test_compare.py; here it only reports
    two finished runs)."""
    from types import SimpleNamespace

    import hil.progress
    import hil.runs.compare
    from hil.cli import main

    def fake_compare(cfg, out_dir, *, progress, **kwargs):  # type: ignore[no-untyped-def]
        for name in kwargs["controllers"]:
            progress(f"{name}: normal end")
        (out_dir / "report.md").write_text("report\n")
        return SimpleNamespace(beyond_failed={}, files=[], wall_s=0.0, failed={})

    monkeypatch.setattr(hil.runs.compare, "run_compare", fake_compare)
    monkeypatch.setattr(hil.progress, "PLAIN_INTERVAL_S", 0.0)
    args = ["compare", "--out", str(tmp_path), "--controller", "fafs,pid"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "  ran fafs: normal end" in out and "  ran pid: normal end" in out
    lines = [ln for ln in out.splitlines() if ln.startswith("compare: ")]
    assert len(lines) == 2 and all("/2 runs" in ln for ln in lines)  # one per run, of 2
    assert "| compare | 2 runs |" in out
    assert main([*args, "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "ran " not in out and "compare: " not in out and "| work |" not in out
    assert "report" in out  # the report itself stays
