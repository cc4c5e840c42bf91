"""``hil sweep``'s report: the pair tables compare the cases that covered their whole trajectory
(a trip in the end-of-run stop counts, a trip during the run does not), by axis."""

from __future__ import annotations

import math
from typing import Any

from hil.analysis.metrics import ROWS
from hil.sweep.campaign import parse_campaign
from hil.sweep.report import complete, pair_table, report_markdown


def _row(controller: str, rate: float, status: str, dq: float, **extra: Any) -> dict[str, Any]:
    condition = f"rate_hz={rate:g}/seed=0"
    metrics = {m: (dq if m.startswith("dq") else dq / 2) for m in ROWS}
    if status != "ok" and not extra.get("complete_metrics", False):
        metrics = dict.fromkeys(ROWS, math.nan)
    extra.pop("complete_metrics", None)
    row = {
        "case_id": f"{controller}/{condition}",
        "condition": condition,
        "controller": controller,
        "status": status,
        "rate_hz": rate,
        "trip_reason": "" if status == "ok" else "velocity: leg 2: speed",
        "trip_t_s": math.nan,
        "t_end_s": 5.999,
        **{a: 0.0 for a in ("payload", "mismatch", "noise", "frame_loss")},
        "fault": "none",
        "fault_cycle": -1,
        "trajectory": "paper",
        **metrics,
    }
    row.update(extra)
    return row


ROWS_OF_A_CAMPAIGN = [
    _row("f", 1000.0, "ok", 3e-3),
    _row("a", 1000.0, "ok", 2e-5),
    _row("f", 500.0, "ok", 3e-3),
    _row("a", 500.0, "trip", 5e-3, trip_t_s=6.5, complete_metrics=True),  # in the end stop
    _row("f", 250.0, "ok", 3e-3),
    _row("a", 250.0, "trip", 0.0, trip_t_s=0.088, t_end_s=0.3),  # during the trajectory
]


def test_a_trip_in_the_end_of_run_stop_is_complete_a_trip_during_the_run_is_not() -> None:
    assert [complete(r) for r in ROWS_OF_A_CAMPAIGN] == [True, True, True, True, True, False]


def test_the_pair_table_counts_where_each_is_at_or_below_the_other() -> None:
    lines = pair_table(ROWS_OF_A_CAMPAIGN, "f", "a", ["rate_hz"])
    assert lines[0].startswith("| condition | both complete | only f | only a | f dq <= a dq |")
    assert lines[2] == "| all | 2 | 1 | 0 | 1/2 | 1/2 | 75.3 | 75.3 |"  # median of 150 and 0.6
    assert "| rate_hz = 250 | 0 | 1 | 0 | - | - | - | - |" in lines
    assert "| rate_hz = 500 | 1 | 0 | 0 | 1/1 | 1/1 | 0.6 | 0.6 |" in lines
    assert "| rate_hz = 1000 | 1 | 0 | 0 | 0/1 | 0/1 | 150 | 150 |" in lines


def test_the_report_names_outcomes_axes_pairs_and_trips() -> None:
    campaign = parse_campaign(
        {
            "campaign": {"name": "r", "seed": 1},
            "controllers": {"f": {"controller": "fafs"}, "a": {"controller": "as"}},
            "axes": {"rate_hz": [1000.0, 500.0, 250.0]},
            "report": {"pairs": [["f", "a"]]},
        }
    )
    text = report_markdown(campaign, ROWS_OF_A_CAMPAIGN, 12.0)
    assert "| a | 3 | 1 | 2 | 0 | 0 |" in text
    assert "## Median max leg error dq (m) by rate_hz" in text
    assert "| 250 | 0.0030 | - (1/1 trips) |" in text
    assert "## f against a" in text
    assert "| a | velocity | 2 |" in text
