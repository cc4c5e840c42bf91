"""``hil compare``'s written results: Table 2 side by side, the paper's ordering checked on the
numbers, the beyond-paper tables, and the JSON files (:func:`write_outputs`)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.analysis.metrics import PAPER_TABLE2, ROWS, comparison_markdown, within_factor
from hil.logs.runlog import RunLog

if TYPE_CHECKING:
    from hil.runs.compare import Run, Scenario
    from hil.runs.lockstep import LoopConfig

TITLES = {
    "fafs": "the proposed control (fafs)",
    "as": "A-S control",
    "ccc": "ref. [23]'s law (16)-(17) (ccc)",
    "pid": "PID",
}
ESTIMATE_TOLERANCE = 0.05
"""Target: A-S estimates within 5 % of the true masses at the end of the run."""
WELL_BELOW = 0.5
""""Well below" PID: at most this fraction of PID's value."""
PAPER_FACTOR = 2.0
SYNC_ROWS = tuple(f"eps{i}" for i in range(1, 7))


# --- analysis -----------------------------------------------------------------------------------
def sag_m(log: RunLog, t_from_s: float = 1.0) -> float:
    """Mean leg error dq over t >= t_from_s and all legs (positive: the legs lag / sag); NaN
    for a run that ended before ``t_from_s``."""
    late = log.dq[log.t_s >= t_from_s - 1e-12]
    return float(late.mean()) if late.size else float("nan")


def estimate_errors(log: RunLog) -> list[float] | None:
    """Relative error of each final estimate against the plant's truth."""
    if log.estimates is None or log.estimate_truth is None or len(log.estimates) == 0:
        return None
    return [float(v) for v in (log.estimates[-1] - log.estimate_truth) / log.estimate_truth]


def ordering(tables: Mapping[str, Mapping[str, float]]) -> dict[str, Any]:
    """The paper's ordering claims, checked row by row on ``tables``."""
    out: dict[str, Any] = {}
    if "pid" in tables:
        pid = tables["pid"]
        for n in ("fafs", "as", "ccc"):
            if n in tables:
                ratios = [tables[n][r] / pid[r] for r in SYNC_ROWS]
                out[f"{n}_sync_vs_pid"] = {
                    "below": sum(x < 1.0 for x in ratios),
                    "well_below": sum(x <= WELL_BELOW for x in ratios),
                    "max_ratio": max(ratios),
                    "mean_ratio": float(np.mean(ratios)),
                }
    if "fafs" in tables and "as" in tables:
        out["fafs_at_or_below_as_rows"] = sum(tables["fafs"][r] <= tables["as"][r] for r in ROWS)
    return out


def _fmt(x: float) -> str:
    return f"{x:.2g}" if abs(x) < 1e-3 else f"{x:.4f}"


def _tables(runs: Mapping[str, Run]) -> dict[str, dict[str, float]]:
    """Table 2 of the complete runs (:attr:`Run.complete`): the columns of a numeric table."""
    return {n: r.table for n, r in runs.items() if r.complete}


def _table_or_note(runs: Mapping[str, Run], paper_keys: Mapping[str, str] | None = None) -> str:
    tables = _tables(runs)
    if not tables:
        return "(no run covered the trajectory to its end: no table)"
    return comparison_markdown(tables, paper_keys)


def outcome_rows(runs: Mapping[str, Run]) -> str:
    """A table row per run that did not end normally: its trip's reason, SYNC cycle, time
    (its Table 2 rows are in the numeric tables only if the trip came after the trajectory)."""
    lines = [
        "| run | ended | SYNC cycle | t (s) | reason |",
        "|---|---|---|---|---|",
    ]
    for n, run in runs.items():
        o = run.outcome
        if o.ok:
            continue
        ended = "never active" if o.never_active else "trip"
        if run.complete:
            ended = "trip after the trajectory (its rows are in the table)"
        cycle = "-" if o.cycle is None else str(o.cycle)
        t_s = "-" if o.t_s is None else f"{o.t_s:.3f}"
        lines.append(f"| {n} | {ended} | {cycle} | {t_s} | {o.reason} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def report_markdown(
    runs: Mapping[str, Run],
    command: str,
    profile: str,
    rate_hz: float,
    wall_s: float,
    duration_s: float = 6.0,
) -> str:
    tables = _tables(runs)
    order = ordering(tables)
    stopped = outcome_rows(runs)
    lines = [
        "# Controller comparison against the paper's Table 2",
        "",
        f"`{command}`: profile {profile} at {rate_hz:g} Hz, lock-step over the bus, "
        f"{duration_s:.2f} s per run; maximum absolute errors for "
        f"t >= 1 s; wall time {wall_s:.1f} s in all.",
        "",
        _table_or_note(runs),
        "",
    ]
    if stopped:
        lines += [
            "## Runs that did not end normally",
            "",
            stopped,
            "",
        ]
    lines += [
        "## The paper's ordering, on our numbers",
        "",
    ]
    for n in ("fafs", "as", "ccc"):
        key = f"{n}_sync_vs_pid"
        if key in order:
            o = order[key]
            lines.append(
                f"- synchronization errors of {TITLES[n]} against PID's: below on {o['below']}/6 "
                f"rows, well below (<= {WELL_BELOW:g} x) on {o['well_below']}/6; ratio to PID "
                f"mean {o['mean_ratio']:.2f}, max {o['max_ratio']:.2f} "
                f"(the paper: {_paper_sync_ratio(n)})."
            )
    if not order:
        lines.append("- (the ordering needs PID and at least one of fafs, as, ccc in the run)")
    if "fafs_at_or_below_as_rows" in order:
        k = order["fafs_at_or_below_as_rows"]
        paper_k = sum(PAPER_TABLE2["fafs"][r] <= PAPER_TABLE2["as"][r] for r in ROWS)
        lines.append(
            f"- the proposed control at or below A-S: {k}/18 rows (the paper: {paper_k}/18)."
        )
    if "as" in tables:
        errs = estimate_errors(runs["as"].log)
        if errs is not None:
            log = runs["as"].log
            parts = ", ".join(
                f"{label.split(' (')[0]} {est:.2f} kg (true {true:.2f}, {100 * e:+.1f} %)"
                for label, est, true, e in zip(
                    log.estimate_labels or [],
                    log.estimates[-1],  # type: ignore[index]
                    log.estimate_truth,  # type: ignore[arg-type]
                    errs,
                    strict=True,
                )
            )
            ok = all(abs(e) <= ESTIMATE_TOLERANCE for e in errs)
            lines.append(
                f"- A-S estimates at t = {log.t_s[-1]:.2f} s: {parts}; within "
                f"{ESTIMATE_TOLERANCE:.0%} of the truth: {'yes' if ok else 'no'}."
            )
    lines += ["", "## What matches the paper and what does not", ""]
    for n, run in runs.items():
        if not run.complete:
            lines.append(f"- {TITLES.get(n, n)}: {run.outcome} (no Table 2).")
            continue
        paper = PAPER_TABLE2.get(n)
        sag = sag_m(run.log)
        if paper is None:
            lines.append(
                f"- {TITLES[n]}: not in the paper's Table 2. Mean leg error for t >= 1 s "
                f"{1000 * sag:.2f} mm (no gravity term in (16)-(17): the weight is carried by "
                "K_r r, so the legs sag; the error is common to all legs, hence small eps)."
            )
            continue
        misses = within_factor(run.table, paper, PAPER_FACTOR)
        ratios = [run.table[r] / paper[r] for r in ROWS]
        lines.append(
            f"- {TITLES[n]}: {18 - len(misses)}/18 rows within a factor {PAPER_FACTOR:g} of the "
            f"paper (median ratio {float(np.median(ratios)):.2f})"
            + (f"; outside: {', '.join(misses)}" if misses else "")
            + f". Mean leg error for t >= 1 s {1000 * sag:.2f} mm."
        )
    lines += ["", 'Why (from these numbers; README "Controller comparison" has the analysis):', ""]
    if "fafs" in tables:
        lines.append(
            f"- fafs: with Table 1's K^G = 300 N and D^G(0) = 200 N against a gravity share of "
            f"3250..4080 N per leg, the weight is carried by K_r_hat r: the legs sag "
            f"{1000 * sag_m(runs['fafs'].log):.2f} mm on average, all together (small eps). "
            "That is the size of the paper's errors."
        )
    if "as" in tables:
        as_ratio = float(np.median([runs["as"].table[r] / PAPER_TABLE2["as"][r] for r in ROWS]))
        paper_above_pid = sum(PAPER_TABLE2["as"][r] > PAPER_TABLE2["pid"][r] for r in ROWS)
        where = "far below" if as_ratio < 0.5 else "near" if as_ratio < 2 else "above"
        lines.append(
            f"- A-S: {where} the paper's A-S column (median ratio {as_ratio:.3f}). Its "
            "regressor is exact for the emulator (Y theta_true equals the plant's inverse "
            "dynamics, gravity included), the prediction error identifies the masses from the "
            "applied forces, and Table 1's K_r = 2e5 N s/m around that feedforward leaves "
            "little to correct. The paper's A-S errors lie above its own PID's on "
            f"{paper_above_pid}/18 rows, which this law with a converged exact model does not "
            "do; the paper's simulation must have differed (its regressor or adaptation)."
        )
    if "pid" in tables:
        lines.append(
            "- PID (Kd = 4.5e4, the demo's value): the gravity preload and Kp = 2e6 N/m hold the "
            "platform; the errors are the lag of a PD loop on a ramp (Kd q_dot / Kp, about "
            "4.5 mm at 0.2 m/s), different for each leg, hence PID's large eps."
        )
    return "\n".join(lines) + "\n"


def _paper_sync_ratio(name: str) -> str:
    paper = PAPER_TABLE2.get(name)
    if paper is None:
        return "not in Table 2"
    ratios = [paper[r] / PAPER_TABLE2["pid"][r] for r in SYNC_ROWS]
    return f"mean {float(np.mean(ratios)):.2f}, max {max(ratios):.2f}"


def _summary_vs_nominal(runs: Mapping[str, Run], nominal: Mapping[str, Run]) -> str:
    lines = [
        "| controller | max pose m (nominal) | max dq m (nominal) | max eps (nominal) "
        "| dq ratio | eps ratio |",
        "|---|---|---|---|---|---|",
    ]
    for n, run in runs.items():
        base = nominal.get(n) or nominal.get(run.controller)
        if not run.complete:
            lines.append(f"| {n} | {run.outcome} | - | - | - | - |")
            continue
        if base is not None and not base.complete:
            base = None
        t = run.table
        pose = max(t[r] for r in ("X", "Y", "Z"))
        dq = max(t[f"dq{i}"] for i in range(1, 7))
        eps = max(t[r] for r in SYNC_ROWS)
        if base is None:
            lines.append(f"| {n} | {_fmt(pose)} | {_fmt(dq)} | {_fmt(eps)} | - | - |")
            continue
        b = base.table
        bdq = max(b[f"dq{i}"] for i in range(1, 7))
        beps = max(b[r] for r in SYNC_ROWS)
        bpose = max(b[r] for r in ("X", "Y", "Z"))
        lines.append(
            f"| {n} | {_fmt(pose)} ({_fmt(bpose)}) | {_fmt(dq)} ({_fmt(bdq)}) | "
            f"{_fmt(eps)} ({_fmt(beps)}) | {dq / bdq:.2f} | {eps / beps:.2f} |"
        )
    return "\n".join(lines)


def _counters(run: Run) -> str:
    s = run.stats
    ports = s.get("ports", {})
    fb = sum(p.get("feedback_missing", 0) for p in ports.values())
    stale = sum(p.get("neighbour_stale", 0) for p in ports.values())
    held = sum(s.get("emulator_missing_commands", {}).values())
    clipped = sum(p.get("force_saturated", 0) for p in ports.values())
    parts = [
        f"commands clipped at the force limit {clipped}",
        f"frames lost {s.get('frames_dropped', 0)}",
        f"feedback missing {fb}",
        f"stale neighbour exchanges {stale}",
        f"commands held by drives {held}",
        f"counter gaps seen by the controller {s.get('lost_frames_controller', 0)}",
    ]
    if "ports_others_feedback_missing" in s:
        parts.append(
            f"other legs' feedback missing (A-S) {sum(s['ports_others_feedback_missing'].values())}"
        )
    if "estimate_replica_spread_rel" in s:
        spread = s["estimate_replica_spread_rel"]
        parts.append(
            f"A-S replicas' estimates apart by up to {100 * spread['max']:.2f} % "
            f"({100 * spread['max_after_1s']:.2f} % for t >= 1 s, {100 * spread['end']:.3f} % "
            "at the end)"
        )
    return ", ".join(parts)


def beyond_markdown(
    title: str,
    description: str,
    runs: Mapping[str, Run],
    nominal: Mapping[str, Run],
    paper_keys: Mapping[str, str] | None = None,
) -> str:
    stopped = outcome_rows(runs)
    lines = [
        f"# Beyond the paper: {title}",
        "",
        description,
        "",
        "Maximum absolute errors for t >= 1 s, against the paper's (nominal) Table 2:",
        "",
        _table_or_note(runs, paper_keys),
        "",
    ]
    if stopped:
        lines += ["Runs that did not end normally:", "", stopped, ""]
    lines += [
        "Against our nominal runs (worst row of each group; nominal in parentheses):",
        "",
        _summary_vs_nominal(runs, nominal),
        "",
    ]
    for n, run in runs.items():
        extra = [] if run.outcome.ok else [str(run.outcome)]
        sag = sag_m(run.log)
        if not math.isnan(sag):
            extra.append(f"mean leg error {1000 * sag:.2f} mm")
        extra.append(_counters(run))
        errs = estimate_errors(run.log)
        if errs is not None and run.log.estimates is not None:
            est = ", ".join(
                f"{v:.2f} ({100 * e:+.1f} %)"
                for v, e in zip(run.log.estimates[-1], errs, strict=True)
            )
            extra.append(f"final estimates [m_p, m_u, m_l] {est} kg")
        lines.append(f"- {n}: " + "; ".join(extra) + ".")
    return "\n".join(lines) + "\n"


# --- output -------------------------------------------------------------------------------------
def _json(path: Path, data: object) -> Path:
    path.write_text(json.dumps(data, indent=2, default=str) + "\n", encoding="utf-8")
    return path


def _stats_entry(run: Run) -> dict[str, Any]:
    return {**run.stats, "wall_s": round(run.wall_s, 3), "controller": run.controller}


def write_outputs(
    out_dir: Path,
    base: LoopConfig,
    profile: str,
    rate_hz: float,
    runs: Mapping[str, Run],
    beyond: Mapping[str, Mapping[str, Run]],
    scenarios: Sequence[Scenario],
    plots: bool,
    wall_s: float,
) -> list[Path]:
    from hil.analysis.plots import write_estimates_figure, write_figures

    out_dir.mkdir(parents=True, exist_ok=True)
    files = [
        _json(out_dir / "results.json", {n: r.entry() for n, r in runs.items()}),
        _json(out_dir / "stats.json", {n: _stats_entry(r) for n, r in runs.items()}),
    ]
    md = _table_or_note(runs)
    stopped = outcome_rows(runs)
    if stopped:
        md += "\n\nRuns that did not end normally:\n\n" + stopped
    (out_dir / "table2.md").write_text(md + "\n", encoding="utf-8")
    files.append(out_dir / "table2.md")
    command = f"hil compare --duration-s {base.duration_s:g}" + (" --beyond" if beyond else "")
    (out_dir / "report.md").write_text(
        report_markdown(runs, command, profile, rate_hz, wall_s, base.duration_s),
        encoding="utf-8",
    )
    files.append(out_dir / "report.md")
    drawn = {n: r.log for n, r in runs.items() if len(r.log.t_s) > 1}  # up to a trip too
    if plots and drawn:
        files += write_figures(drawn, out_dir)
    if beyond:
        bdir = out_dir / "beyond"
        bdir.mkdir(exist_ok=True)
        files.append(
            _json(
                bdir / "results.json",
                {k: {n: r.entry() for n, r in v.items()} for k, v in beyond.items()},
            )
        )
        files.append(
            _json(
                bdir / "stats.json",
                {k: {n: _stats_entry(r) for n, r in v.items()} for k, v in beyond.items()},
            )
        )
        for sc in scenarios:
            path = bdir / f"{sc.key}.md"
            path.write_text(beyond_markdown(sc.title, sc.description, beyond[sc.key], runs))
            files.append(path)
        if "rate" in beyond:
            path = bdir / "rate.md"
            text = ""
            for key, name, what in (
                ("rate", "fafs", "the control rate of the proposed controller"),
                ("rate_as", "as", "the control rate of A-S control (not asked by the paper)"),
            ):
                rate_runs = beyond.get(key, {})
                if not rate_runs:
                    continue
                text += beyond_markdown(
                    what,
                    f"{name} with Table 1's gains on the same profile at 1 kHz, 500 Hz and 250 Hz "
                    "(FD schedule: a command acts one period after its feedback; fafs's "
                    "neighbour terms are one period old).",
                    rate_runs,
                    {n: runs[name] for n in rate_runs} if name in runs else {},
                    {n: name for n in rate_runs},
                )
                text += "\n"
            path.write_text(text)
            files.append(path)
        payload_as = beyond.get("payload", {}).get("as")
        if plots and payload_as is not None and len(payload_as.log.t_s) > 1:
            files.append(
                write_estimates_figure(
                    beyond["payload"]["as"].log,
                    "as, payload",
                    bdir / "fig9_estimates_as_payload.png",
                )
            )
    return files
