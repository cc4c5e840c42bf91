"""``hil sweep`` end to end on Dask's LocalCluster (short trajectories): every case a row, a case
that raises is an error row with its traceback and the campaign goes on, ``--resume`` skips the
cases DIR holds, ``--case ID`` gives the campaign row's metrics bit for bit."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

import cloudpickle
import pytest

from hil.analysis.metrics import ROWS
from hil.cli import main
from hil.runs.case import CaseSpec, run_case_row
from hil.sweep.campaign import load_campaign
from hil.sweep.results import ROWS_FILE, read_table
from hil.sweep.run import run_sweep

cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the tasks below, to the workers

CAMPAIGN = """
[campaign]
name = "tiny"
seed = 11
seeds = 2
duration_s = 0.3
table2_from_s = 0.1

[controllers.pid]
controller = "pid"
[controllers.fafs]
controller = "fafs"

[axes]
frame_loss = [0.0, 0.01]
rate_hz = [1000.0, 500.0]
"""
BROKEN = "fafs/frame_loss=0.01/rate_hz=500/seed=1"
LOST = "pid/frame_loss=0.01/rate_hz=1000/seed=0"


def breaking_task(spec: CaseSpec) -> dict[str, Any]:
    """The workers' task, but one case gets a trajectory file that does not exist: it raises
    inside the run, as a bug or a broken input would."""
    if spec.case_id == BROKEN:
        spec = dataclasses.replace(spec, trajectory="/nonexistent/trajectory.csv")
    return run_case_row(spec)


@pytest.fixture(scope="module")
def campaign_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("campaign") / "tiny.toml"
    path.write_text(CAMPAIGN, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def swept(campaign_file: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    out = tmp_path_factory.mktemp("sweep")
    result = run_sweep(load_campaign(campaign_file), out, workers=2, quiet=True, task=breaking_task)
    return out, result


def test_every_case_is_a_row_and_a_raising_case_is_an_error_with_its_traceback(
    swept: tuple[Path, Any],
) -> None:
    out, result = swept
    rows = read_table(out / "results.parquet")
    # frame loss 0: one copy; 0.01: two seeds; x 2 rates x 2 controllers
    assert result.cases == len(rows) == 2 * 2 * (1 + 2)
    assert result.errors == [BROKEN]
    by_id = {r["case_id"]: r for r in rows}
    broken = by_id[BROKEN]
    assert broken["status"] == "error"
    assert "Traceback (most recent call last)" in broken["error"]
    assert "/nonexistent/trajectory.csv" in broken["error"]
    assert all(math.isnan(broken[m]) for m in ROWS)
    others = [r for r in rows if r["case_id"] != BROKEN]
    assert all(r["status"] == "ok" and r["error"] == "" for r in others)
    assert all(r["dq1"] > 0 and r["eps6"] >= 0 and r["frames"] > 0 for r in others)
    assert by_id[LOST]["frames_dropped"] > 0 and by_id[LOST]["frame_loss"] == 0.01
    assert by_id["pid/frame_loss=0/rate_hz=500/seed=0"]["rate_hz"] == 500.0
    assert by_id["pid/frame_loss=0/rate_hz=1000/seed=0"]["frames_dropped"] == 0
    report = (out / "report.md").read_text()
    assert f"`{BROKEN}`: TrajectoryError" in report
    assert "| fafs | 6 | 5 | 0 | 0 | 1 |" in report
    assert (out / "plots" / "trips_frame_loss_rate_hz.png").stat().st_size > 0
    assert (out / "plots" / "dq_by_frame_loss.png").stat().st_size > 0


def test_a_rerun_of_one_case_gives_the_campaign_rows_metrics_bit_for_bit(
    swept: tuple[Path, Any], campaign_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = swept
    row = next(r for r in read_table(out / "results.parquet") if r["case_id"] == LOST)
    assert main(["sweep", str(campaign_file), "--case", LOST, "--out", str(tmp_path)]) == 0
    again = json.loads((tmp_path / "case.json").read_text())
    table = read_table(tmp_path / "case.parquet")[0]
    for metric in ROWS:
        assert again[metric] == row[metric] == table[metric], metric  # exact float equality
    for key in ("frames", "frames_dropped", "rejections", "sync_cycles", "seed", "status"):
        assert again[key] == row[key]
    assert (tmp_path / "case.mcap").stat().st_size > 0
    assert (tmp_path / "fig2_pose.png").exists() or list(tmp_path.glob("fig*.png"))
    printed = capsys.readouterr().out
    assert f"  dq1 = {row['dq1']!r}" in printed


def test_an_unknown_case_id_is_one_line(
    campaign_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sweep", str(campaign_file), "--case", "pid/seed=9", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--case 'pid/seed=9': no such case in the campaign" in err


def test_resume_skips_the_cases_held_and_runs_the_others(
    swept: tuple[Path, Any], campaign_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = swept
    held = (out / ROWS_FILE).read_text().splitlines()
    (tmp_path / ROWS_FILE).write_text("\n".join(held[:4]) + "\n" + held[4][:30])  # cut short
    kept = {json.loads(line)["case_id"]: json.loads(line) for line in held[:4]}
    (tmp_path / "campaign.json").write_text((out / "campaign.json").read_text())
    # without --resume, a directory with results is refused
    assert main(["sweep", str(campaign_file), "--out", str(tmp_path), "--quiet"]) == 2
    assert "--resume to go on with it" in capsys.readouterr().err
    result = run_sweep(load_campaign(campaign_file), tmp_path, workers=1, resume=True, quiet=True)
    broken_held = BROKEN in kept
    assert result.skipped == 4 - broken_held and result.ran == 12 - result.skipped
    assert result.errors == []  # the plain task: the formerly broken case runs now
    rows = {r["case_id"]: r for r in read_table(tmp_path / "results.parquet")}
    assert len(rows) == 12 and all(r["status"] == "ok" for r in rows.values())
    for case_id, row in kept.items():
        if row["status"] == "ok":  # not run again: the very row, its wall time included
            assert rows[case_id]["wall_s"] == row["wall_s"]
            assert rows[case_id]["dq1"] == row["dq1"]
    first = {r["case_id"]: r for r in read_table(out / "results.parquet")}
    for case_id, row in rows.items():  # the cases run again give the same metrics
        if first[case_id]["status"] == "ok":
            assert [row[m] for m in ROWS] == [first[case_id][m] for m in ROWS]


def dying_task(spec: CaseSpec) -> dict[str, Any]:
    """The workers' task, but the first attempt at one case kills its worker process (as an
    out-of-memory kill would): Dask's nanny restarts the worker and the scheduler runs the case
    again."""
    import os

    marker = Path(os.environ["HIL_SWEEP_TEST_MARKERS"]) / "died"
    if spec.case_id.startswith("pid/") and not marker.exists():
        marker.write_text(spec.case_id)
        os._exit(1)
    return run_case_row(spec)


def test_a_worker_that_dies_is_replaced_and_its_case_run_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HIL_SWEEP_TEST_MARKERS", str(tmp_path))  # before the workers start
    path = tmp_path / "c.toml"
    path.write_text(
        '[campaign]\nname = "die"\nseed = 1\nduration_s = 0.2\ntable2_from_s = 0.1\n'
        '[controllers.pid]\ncontroller = "pid"\n[axes]\nrate_hz = [1000.0, 500.0]\n'
    )
    result = run_sweep(load_campaign(path), tmp_path / "o", workers=1, quiet=True, task=dying_task)
    died = (tmp_path / "died").read_text()
    rows = {r["case_id"]: r for r in read_table(tmp_path / "o" / "results.parquet")}
    assert result.errors == [] and set(rows) == {
        "pid/rate_hz=1000/seed=0",
        "pid/rate_hz=500/seed=0",
    }
    assert rows[died]["status"] == "ok" and rows[died]["dq1"] > 0
