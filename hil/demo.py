"""``hil demo``: the paper's trajectory, closed over CAN in lock-step, against Table 2."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from hil.lockstep import LoopConfig, RunResult, run_lockstep
from hil.metrics import PAPER_TABLE2, comparison_markdown, within_factor
from hil.plots import write_figures

TARGET_FACTOR = 2.0


def write_results(path: Path, tables: dict[str, dict[str, float]]) -> None:
    path.write_text(json.dumps(tables, indent=2, sort_keys=False) + "\n", encoding="utf-8")


def run_demo(cfg: LoopConfig, out_dir: Path, *, plots: bool = True) -> dict[str, Any]:
    """Run, then write results.json, the MCAP log, the figures and a summary; returns figures."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.record_path is None:
        cfg.record_path = out_dir / "run.mcap"
    t0 = time.perf_counter()
    result: RunResult = run_lockstep(cfg)
    wall_run = time.perf_counter() - t0
    name = cfg.controller
    short = result.log.t_s[-1] < 1.0 - 1e-12  # Table 2 starts at t = 1 s
    table = {} if short else result.log.table2()
    write_results(out_dir / "results.json", {name: table})
    paper = None if short else PAPER_TABLE2.get(name)
    md = (
        "(run shorter than 1 s: no Table 2, which starts at t = 1 s)"
        if short
        else comparison_markdown({name: table})
    )
    (out_dir / "table2.md").write_text(md + "\n", encoding="utf-8")
    figures = write_figures({name: result.log}, out_dir) if plots else []
    stats = dict(result.stats)
    stats["wall_run_s"] = round(wall_run, 3)
    stats["wall_total_s"] = round(time.perf_counter() - t0, 3)
    stats["profile"] = result.profile.name
    stats["rate_hz"] = result.profile.rate_hz
    (out_dir / "stats.json").write_text(json.dumps(stats, indent=2, default=str) + "\n")
    print(
        f"controller {name}, profile {result.profile.name} at {result.profile.rate_hz:g} Hz, "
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
    return {"table": table, "stats": stats, "figures": figures, "result": result}
