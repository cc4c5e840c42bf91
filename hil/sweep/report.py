"""A campaign's ``report.md``: per controller the outcomes and error distributions, by axis, the
controller pairs ("is A at or below B"), the trips, the worst cases and the errors.

The three error groups of Table 2 are summarized per case by their worst row: ``pose`` (max of X,
Y, Z, m), ``dq`` (max of dq1..dq6, m: tracking) and ``eps`` (max of eps1..eps6: synchronization),
each over the campaign's metrics that it keeps. Distributions and comparisons use the cases that
covered their whole trajectory (:func:`complete`: ended normally, or tripped only in the end-of-run
stop, as ``hil compare`` counts them); a trip during the trajectory is counted, not averaged in.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.sweep.campaign import AXES, Campaign

GROUPS = {
    "pose": ("X", "Y", "Z"),
    "dq": tuple(f"dq{i}" for i in range(1, 7)),
    "eps": tuple(f"eps{i}" for i in range(1, 7)),
}
GROUP_TITLES = {
    "pose": "max pose error (m)",
    "dq": "max leg error dq (m)",
    "eps": "max sync error eps",
}
BINS = 3
BIN_ABOVE = 4
"""A numeric axis with more distinct values than this (a seeded draw) is shown in ``BINS`` bins
of equal width in the by-axis tables and plots."""

Row = Mapping[str, Any]


def complete(row: Row) -> bool:
    """The case covered its whole trajectory: it ended normally, or its trip came only after the
    trajectory's end (in the end-of-run stop: ``trip_t_s`` past the log's last sample), so its
    metrics are those of the whole run (as ``hil compare`` counts it)."""
    if row["status"] == "ok":
        return True
    trip_t, end = row["trip_t_s"], row["t_end_s"]
    return (
        row["status"] == "trip" and not math.isnan(trip_t) and not math.isnan(end) and trip_t > end
    )


def worst(row: Row, group: str) -> float:
    """The group's worst row in a case (NaN if the case has none of them)."""
    values = [row[m] for m in GROUPS[group] if m in row and not math.isnan(row[m])]
    return max(values) if values else math.nan


def kept_groups(campaign: Campaign) -> list[str]:
    return [g for g, names in GROUPS.items() if any(m in campaign.metrics for m in names)]


def _fmt(x: float) -> str:
    if math.isnan(x):
        return "-"
    return f"{x:.2g}" if abs(x) < 1e-3 else f"{x:.4f}"


def varied_axes(rows: Sequence[Row]) -> list[str]:
    """The axes that take more than one value in ``rows``, in the id order."""
    return [a for a in AXES if len({r[a] for r in rows}) > 1]


def axis_labels(rows: Sequence[Row], axis: str) -> dict[str, str]:
    """Case id -> the axis's value as a table label (a continuous axis: its bin)."""
    values = [r[axis] for r in rows]
    distinct = sorted(set(values), key=str)
    if isinstance(values[0], float) and len(distinct) > BIN_ABOVE:
        lo, hi = min(values), max(values)
        width = (hi - lo) / BINS or 1.0
        out = {}
        for r in rows:
            k = min(BINS - 1, int((r[axis] - lo) / width))
            out[r["case_id"]] = f"[{lo + k * width:.3g}, {lo + (k + 1) * width:.3g}]"
        return out
    return {
        r["case_id"]: (f"{r[axis]:g}" if isinstance(r[axis], float) else str(r[axis])) for r in rows
    }


def _sorted_labels(labels: Sequence[str]) -> list[str]:
    def key(text: str) -> tuple[int, float | str]:
        try:
            return (0, float(text.strip("[]").split(",")[0]))
        except ValueError:
            return (1, text)

    return sorted(set(labels), key=key)


def outcome_table(
    rows: Sequence[Row], controllers: Sequence[str], groups: Sequence[str]
) -> list[str]:
    head = "| controller | cases | ok | trip | never active | error | " + " | ".join(
        f"median {g} | max {g}" for g in groups
    )
    lines = [head + " |", "|" + "---|" * (6 + 2 * len(groups))]
    for name in controllers:
        mine = [r for r in rows if r["controller"] == name]
        count = Counter(r["status"] for r in mine)
        cells = [
            name,
            str(len(mine)),
            *(str(count[s]) for s in ("ok", "trip", "never_active", "error")),
        ]
        ok = [r for r in mine if complete(r)]
        for g in groups:
            values = np.array([worst(r, g) for r in ok])
            values = values[~np.isnan(values)]
            cells += (
                [_fmt(float(np.median(values))), _fmt(float(values.max()))]
                if values.size
                else ["-", "-"]
            )
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def by_axis_table(
    rows: Sequence[Row], controllers: Sequence[str], axis: str, group: str
) -> list[str]:
    labels = axis_labels(rows, axis)
    values = _sorted_labels(list(labels.values()))
    lines = [
        f"| {axis} | " + " | ".join(controllers) + " |",
        "|---|" + "---|" * len(controllers),
    ]
    for v in values:
        cells = [v]
        for name in controllers:
            mine = [r for r in rows if r["controller"] == name and labels[r["case_id"]] == v]
            ok = [worst(r, group) for r in mine if complete(r)]
            ok = [x for x in ok if not math.isnan(x)]
            trips = sum(r["status"] in ("trip", "never_active") and not complete(r) for r in mine)
            cell = _fmt(float(np.median(ok))) if ok else "-"
            if trips:
                cell += f" ({trips}/{len(mine)} trips)"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def pair_rows(rows: Sequence[Row], a: str, b: str) -> list[tuple[Row, Row]]:
    """The conditions that both ``a`` and ``b`` ran (neither raised), as (row of a, row of b)."""
    by: dict[str, dict[str, Row]] = defaultdict(dict)
    for r in rows:
        if r["controller"] in (a, b):
            by[r["condition"]][r["controller"]] = r
    return [
        (p[a], p[b])
        for p in by.values()
        if a in p and b in p and "error" not in (p[a]["status"], p[b]["status"])
    ]


def pair_table(rows: Sequence[Row], a: str, b: str, axes: Sequence[str]) -> list[str]:
    """How often ``a``'s tracking (dq) and sync (eps) errors are at or below ``b``'s where both
    covered their whole trajectory (:func:`complete`), how often only one of them did, overall and
    by each varied axis; the median ratio a / b."""
    ran = pair_rows(rows, a, b)
    lines = [
        f"| condition | both complete | only {a} | only {b} | {a} dq <= {b} dq | "
        f"{a} eps <= {b} eps | median dq ratio | median eps ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def line(label: str, both: Sequence[tuple[Row, Row]]) -> str:
        only_a = sum(complete(x) and not complete(y) for x, y in both)
        only_b = sum(not complete(x) and complete(y) for x, y in both)
        subset = [(x, y) for x, y in both if complete(x) and complete(y)]
        if not subset:
            return f"| {label} | 0 | {only_a} | {only_b} | - | - | - | - |"
        cells = [label, str(len(subset)), str(only_a), str(only_b)]
        for g in ("dq", "eps"):
            below = sum(worst(x, g) <= worst(y, g) for x, y in subset)
            cells.append(f"{below}/{len(subset)}")
        for g in ("dq", "eps"):
            ratios = [worst(x, g) / worst(y, g) for x, y in subset if worst(y, g) > 0]
            cells.append(f"{float(np.median(ratios)):.3g}" if ratios else "-")
        return "| " + " | ".join(cells) + " |"

    lines.append(line("all", ran))
    for axis in axes:
        labels = axis_labels([x for x, _ in ran], axis) if ran else {}
        for v in _sorted_labels(list(labels.values())):
            lines.append(
                line(f"{axis} = {v}", [(x, y) for x, y in ran if labels[x["case_id"]] == v])
            )
    return lines


def report_markdown(campaign: Campaign, rows: Sequence[Row], wall_s: float) -> str:
    controllers = [c for c in campaign.controllers if any(r["controller"] == c for r in rows)]
    groups = kept_groups(campaign)
    axes = varied_axes(rows) if rows else []
    count = Counter(r["status"] for r in rows)
    lines = [
        f"# Campaign {campaign.name}" + (" (quick)" if campaign.quick else ""),
        "",
        campaign.description or "",
        "",
        f"{len(rows)} cases ({count['ok']} ended normally, {count['trip']} tripped, "
        f"{count['never_active']} never active, {count['error']} raised); "
        f"{campaign.duration_s:g} s each on {campaign.profile}, metrics for t >= "
        f"{campaign.table2_from_s:g} s (Table 2's maximum absolute errors); wall time "
        f"{wall_s:.1f} s. Axes varied: {', '.join(axes) or 'none'}.",
        "",
        "## Per controller",
        "",
        *outcome_table(rows, controllers, groups),
        "",
    ]
    for entry in campaign.controllers.values():
        if entry.name in controllers:
            settings = ", ".join(f"{k} = {v}" for k, v in entry.settings.items()) or "defaults"
            lines.append(
                f"- {entry.name}: `{entry.controller}` with {settings}. {entry.description}"
            )
    for axis in axes:
        for g in [g for g in groups if g != "pose"]:
            lines += ["", f"## Median {GROUP_TITLES[g]} by {axis}", ""]
            lines += by_axis_table(rows, controllers, axis, g)
    for a, b in campaign.pairs:
        if a in controllers and b in controllers:
            lines += ["", f"## {a} against {b}", ""]
            lines += pair_table(rows, a, b, axes)
    trips = Counter(
        (r["controller"], r["trip_reason"].split(":")[0])
        for r in rows
        if r["status"] in ("trip", "never_active")
    )
    if trips:
        lines += [
            "",
            "## Trips (by controller and check)",
            "",
            "| controller | check | cases |",
            "|---|---|---|",
        ]
        lines += [f"| {c} | {k} | {n} |" for (c, k), n in sorted(trips.items())]
    lines += ["", "## Worst cases (max dq of the complete cases)", ""]
    for name in controllers:
        ok = [r for r in rows if r["controller"] == name and complete(r)]
        ok = sorted(
            (r for r in ok if not math.isnan(worst(r, "dq"))), key=lambda r: -worst(r, "dq")
        )
        if ok:
            lines.append(
                f"- {name}: "
                + ", ".join(f"`{r['case_id']}` {_fmt(worst(r, 'dq'))}" for r in ok[:3])
            )
    errors = [r for r in rows if r["status"] == "error"]
    if errors:
        lines += ["", "## Cases that raised (tracebacks in results.parquet, column error)", ""]
        lines += [f"- `{r['case_id']}`: {r['trip_reason']}" for r in errors[:50]]
    return "\n".join(lines) + "\n"


def write_report(
    campaign: Campaign, rows: Sequence[Row], out_dir: Path, *, plots: bool, wall_s: float
) -> list[Path]:
    path = out_dir / "report.md"
    path.write_text(report_markdown(campaign, rows, wall_s), encoding="utf-8")
    files = [path]
    if plots and rows:
        from hil.sweep.plots import write_plots

        files += write_plots(campaign, rows, out_dir)
    return files
