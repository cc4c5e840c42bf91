"""``hil demo``: the paper's trajectory, closed over CAN in lock-step, against Table 2."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from hil.analysis.metrics import PAPER_TABLE2, comparison_markdown, within_factor
from hil.analysis.plots import write_figures, write_latency_histogram
from hil.progress import Progress
from hil.protocol.profiles import Profile
from hil.runs.lockstep import (
    LoopConfig,
    RunResult,
    build_trajectory,
    make_controller,
    make_driven_plant,
    make_fault_plan,
    prepare,
    run_lockstep,
)
from hil.runs.outcome import run_outcome
from hil.runs.realtime import RealtimeOptions, realtime_summary
from hil.runs.realtime_run import RealtimeResult, run_realtime

TARGET_FACTOR = 2.0


def write_results(path: Path, tables: dict[str, dict[str, float]]) -> None:
    path.write_text(json.dumps(tables, indent=2, sort_keys=False) + "\n", encoding="utf-8")


def _validate(cfg: LoopConfig) -> tuple[Profile, int]:
    """Build what the run builds, without a bus: the configuration (prepare), the controller
    and its settings, the plant, the fault plan; each refuses a bad value by name. Returns
    the run's profile and the most SYNC cycles it runs (handshake, trajectory, stop)."""
    setup = prepare(cfg)
    controller = make_controller(setup, cfg)
    make_fault_plan(setup, cfg)
    make_driven_plant(setup, cfg)
    return setup.profile, controller.max_cycles


def run_demo(
    cfg: LoopConfig,
    out_dir: Path,
    *,
    plots: bool = True,
    realtime: RealtimeOptions | None = None,
    emulator: str = "thread",
    live: Any = None,
    quiet: bool = False,
) -> dict[str, Any]:
    """Run, then write results.json, the MCAP log, the figures and a summary; returns them,
    with the run's :class:`~hil.runs.outcome.Outcome` (``"outcome"``).

    A run that does not end normally (a trip, never active) writes what it can: results.json
    holds the rows it reached (none before t = 1 s) and ``"trip"`` (reason, SYNC cycle,
    trajectory time), stats.json the same as ``"outcome"``, the log and the figures up to the
    stop; the caller decides the exit status from ``"outcome"``.

    ``realtime``: run in wall-clock time (:func:`hil.runs.realtime_run.run_realtime`, the emulator
    in a ``"thread"`` or a child ``"process"``) instead of lock-step; stats.json then holds the
    realtime statistics and ``latency.png`` the cycle latency histograms.

    ``live``: the ``(host, port)`` (lock-step: or a :class:`hil.logs.foxglove_live.FoxgloveLive`)
    that serves the log's channels as they are written. Progress (:mod:`hil.progress`): the
    SYNC cycles of a lock-step run against their bound, and a summary table at the end;
    ``quiet``: neither."""
    profile, max_cycles = _validate(cfg)  # every input, before any output is created
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.record_path is None:
        cfg.record_path = out_dir / "run.mcap"
    t0 = time.perf_counter()
    bar = Progress(max_cycles, "demo", "cycle", quiet=quiet or realtime is not None)
    if realtime is None:
        with bar:
            result: RunResult | RealtimeResult = run_lockstep(
                cfg, progress=lambda k: bar.update(), live=live
            )
    else:
        result = run_realtime(cfg, realtime, emulator=emulator, live=live)
    wall_run = time.perf_counter() - t0
    name = cfg.controller
    outcome = run_outcome(
        result.stats, period_s=profile.period_s, start_s=build_trajectory(cfg).start_s
    )
    short = len(result.log.t_s) == 0 or result.log.t_s[-1] < 1.0 - 1e-12  # Table 2: t >= 1 s
    table = {} if short else result.log.table2()
    entry: dict[str, Any] = dict(table)
    if not outcome.ok:
        entry["trip"] = outcome.as_dict()
    write_results(out_dir / "results.json", {name: entry})
    paper = None if short or not outcome.ok else PAPER_TABLE2.get(name)
    md = (
        "(run shorter than 1 s: no Table 2, which starts at t = 1 s)"
        if short
        else comparison_markdown({name: table})
    )
    if not outcome.ok:
        md += f"\n\nThe run did not end normally: {outcome}." + (
            "" if short else " The rows cover t >= 1 s up to the stop."
        )
    (out_dir / "table2.md").write_text(md + "\n", encoding="utf-8")
    # the figures show whatever ran, up to a trip (Table 2 needs t >= 1 s, they do not)
    figures = (
        write_figures({name: result.log}, out_dir) if plots and len(result.log.t_s) > 1 else []
    )
    if plots and isinstance(result, RealtimeResult):
        figures.append(write_latency_histogram(result.histograms(), out_dir / "latency.png"))
    stats = dict(result.stats)
    stats["wall_run_s"] = round(wall_run, 3)
    stats["wall_total_s"] = round(time.perf_counter() - t0, 3)
    stats["profile"] = profile.name
    stats["rate_hz"] = profile.rate_hz
    stats["outcome"] = "normal end" if outcome.ok else outcome.as_dict()
    (out_dir / "stats.json").write_text(json.dumps(stats, indent=2, default=str) + "\n")
    if isinstance(result, RealtimeResult):
        rec = stats.get("recording") or {}
        print(
            f"controller {name}, profile {profile.name} at {profile.rate_hz:g} Hz in wall-clock "
            f"time, {stats['cycles']} trajectory cycles, {rec.get('frames_recorded', 0)} "
            "frames recorded"
        )
        print(realtime_summary(stats["realtime"]))
    else:
        print(
            f"controller {name}, profile {profile.name} at {profile.rate_hz:g} Hz, "
            f"{stats['cycles']} cycles, {stats['frames_on_bus']} frames on the bus, "
            f"{stats['frames_recorded']} recorded"
        )
    sync_cycles = stats.get("sync_cycles")
    if sync_cycles is not None:  # the lifecycle: enable handshake, trajectory, stop
        print(
            f"{sync_cycles} SYNC cycles: active from cycle {stats.get('active_cycle')}, "
            f"ends {stats.get('phase')}"
        )
    print(md)
    if paper is not None:
        misses = within_factor(table, paper, TARGET_FACTOR)
        verdict = "all rows" if not misses else f"misses: {', '.join(misses)}"
        print(f"within a factor {TARGET_FACTOR:g} of the paper: {verdict}")
    print(
        f"wrote {out_dir}/results.json, table2.md, stats.json, {cfg.record_path.name}, "
        f"{len(figures)} figures; run {wall_run:.1f} s, total {stats['wall_total_s']:.1f} s"
    )
    if not quiet and realtime is None:
        print(bar.summary())
    return {
        "table": table,
        "stats": stats,
        "figures": figures,
        "result": result,
        "outcome": outcome,
    }
