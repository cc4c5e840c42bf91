"""A campaign's results: one row per case, kept as they come and written as one Parquet table.

``DIR/cases.jsonl`` gets each case's row the moment it finishes (one JSON line, flushed): an
interrupted campaign loses no finished case, and ``--resume`` reads it back and skips every case
whose row is there with the same specification (``spec_sha``, the sha256 of the case's
:class:`~hil.runs.case.CaseSpec`; a case whose conditions changed in the file runs again, and so
does a case that raised). At the end ``DIR/results.parquet`` (pyarrow) holds every case's latest
row in the campaign's order, with fixed column types:

- the case: ``case_id``, ``group``, ``controller`` (the campaign's name), ``law``, ``condition``,
  ``seed_index``, ``seed``;
- its axes: ``payload``, ``mismatch``, ``noise``, ``frame_loss``, ``rate_hz``, ``fault``,
  ``fault_cycle``, ``trajectory``;
- how it ended: ``status`` (ok, trip, never_active, error), ``trip_reason``, ``trip_cycle`` (SYNC
  cycle, -1: none), ``trip_t_s`` (trajectory time), ``t_end_s``, ``wall_s``;
- the bus: ``sync_cycles``, ``frames`` (on the bus), ``frames_dropped``, ``rejections``;
- the campaign's Table 2 metrics (NaN where the run did not reach ``table2_from_s``);
- ``error``: the traceback of a case that raised; ``spec_sha``.

Parquet rather than CSV: typed columns (a NaN stays a float, a traceback with commas and new lines
stays one cell), compressed, and read by pandas, polars, DuckDB and pyarrow alike.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.runs.case import CaseSpec
from hil.sweep.campaign import AXES, Campaign
from hil.sweep.cases import Case

ROWS_FILE = "cases.jsonl"
TABLE_FILE = "results.parquet"
CAMPAIGN_FILE = "campaign.json"

_CASE_COLUMNS: dict[str, str] = {
    "case_id": "string",
    "group": "string",
    "controller": "string",
    "law": "string",
    "condition": "string",
    "seed_index": "int64",
    "seed": "int64",
}
_AXIS_TYPES = {"fault": "string", "trajectory": "string", "fault_cycle": "int64"}
_RUN_COLUMNS: dict[str, str] = {
    "status": "string",
    "trip_reason": "string",
    "trip_cycle": "int64",
    "trip_t_s": "float64",
    "t_end_s": "float64",
    "wall_s": "float64",
    "sync_cycles": "int64",
    "frames": "int64",
    "frames_dropped": "int64",
    "rejections": "int64",
}


def columns(campaign: Campaign) -> dict[str, str]:
    """The table's columns and their Arrow types, in order."""
    return {
        **_CASE_COLUMNS,
        **{a: _AXIS_TYPES.get(a, "float64") for a in AXES},
        **_RUN_COLUMNS,
        **{m: "float64" for m in campaign.metrics},
        "error": "string",
        "spec_sha": "string",
    }


def spec_sha(spec: CaseSpec) -> str:
    text = json.dumps(dataclasses.asdict(spec), sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def case_row(case: Case, run_row: Mapping[str, Any], rate_hz: float) -> dict[str, Any]:
    """The table's row of ``case``: its identity and axes, and the worker's ``run_row``."""
    axes = dict(case.axes)
    if axes.get("rate_hz") is None:
        axes["rate_hz"] = rate_hz
    return {
        "case_id": case.case_id,
        "group": case.group,
        "controller": case.controller,
        "law": case.spec.controller,
        "condition": case.condition,
        "seed_index": case.seed_index,
        "seed": case.seed,
        **axes,
        **run_row,
        "spec_sha": spec_sha(case.spec),
    }


def _fingerprint(campaign: Campaign) -> dict[str, Any]:
    return {"name": campaign.name, "seed": campaign.seed, "quick": campaign.quick}


class ResultStore:
    """``DIR/cases.jsonl`` (appended as cases finish) and ``DIR/results.parquet`` (at the end)."""

    def __init__(self, out_dir: Path, campaign: Campaign, *, resume: bool) -> None:
        self.out_dir = out_dir
        self.campaign = campaign
        self.rows: dict[str, dict[str, Any]] = {}
        rows_path = out_dir / ROWS_FILE
        meta_path = out_dir / CAMPAIGN_FILE
        if rows_path.exists() and not resume:
            raise ConfigError(
                f"--out '{out_dir}': holds a campaign's results already ({ROWS_FILE}): "
                "--resume to go on with it, or name another directory"
            )
        if resume and meta_path.exists():
            held = json.loads(meta_path.read_text(encoding="utf-8"))
            if held != _fingerprint(campaign):
                raise ConfigError(
                    f"--resume: '{out_dir}' holds campaign {held.get('name')!r} (seed "
                    f"{held.get('seed')}, quick {held.get('quick')}), not {campaign.name!r} (seed "
                    f"{campaign.seed}, quick {campaign.quick}): name another --out"
                )
        if resume and rows_path.exists():
            for n, line in enumerate(rows_path.read_text(encoding="utf-8").splitlines(), 1):
                if not line.strip():
                    continue
                try:
                    row = json.loads(line)
                    self.rows[row["case_id"]] = row
                except (json.JSONDecodeError, KeyError, TypeError):
                    if n == len(rows_path.read_text(encoding="utf-8").splitlines()):
                        continue  # a line cut by the interrupt: that case runs again
                    raise ConfigError(
                        f"--resume: '{rows_path}' line {n} is not a case row: the file is damaged"
                    ) from None
        self._file: Any = None

    def start(self) -> None:
        """Create DIR and open ``cases.jsonl`` for the rows to come (after every check passed,
        the cluster included: a refused campaign leaves no directory)."""
        if self._file is not None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / CAMPAIGN_FILE).write_text(
            json.dumps(_fingerprint(self.campaign)) + "\n", encoding="utf-8"
        )
        self._file = (self.out_dir / ROWS_FILE).open("a", encoding="utf-8")

    def done(self, cases: Iterable[Case]) -> set[str]:
        """The cases whose row is here with the same specification and no error."""
        out = set()
        for case in cases:
            row = self.rows.get(case.case_id)
            if row and row.get("status") != "error" and row.get("spec_sha") == spec_sha(case.spec):
                out.add(case.case_id)
        return out

    def add(self, row: dict[str, Any]) -> None:
        self.rows[row["case_id"]] = row
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def write_table(self, cases: Sequence[Case]) -> Path:
        """``results.parquet``: the latest row of every case run, in the campaign's order."""
        self.start()
        rows = [self.rows[c.case_id] for c in cases if c.case_id in self.rows]
        return write_parquet(rows, columns(self.campaign), self.out_dir / TABLE_FILE)


def write_parquet(rows: Sequence[Mapping[str, Any]], cols: Mapping[str, str], path: Path) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema([(name, getattr(pa, kind)()) for name, kind in cols.items()])
    data = {name: [_cell(row.get(name), kind) for row in rows] for name, kind in cols.items()}
    pq.write_table(pa.table(data, schema=schema), path)
    return path


def _cell(value: Any, kind: str) -> Any:
    if kind == "float64":
        return math.nan if value is None else float(value)
    if kind == "int64":
        return -1 if value is None else int(value)
    return "" if value is None else str(value)


def read_table(path: Path) -> list[dict[str, Any]]:
    """The rows of a ``results.parquet`` (dicts, in order)."""
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()
