"""``hil compare`` end to end (short), and the beyond-paper machinery: plant overrides (payload,
noise) that leave the controllers alone, and seeded frame loss that the nodes count."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.analysis.metrics import PAPER_TABLE2, ROWS, comparison_markdown
from hil.cli import main
from hil.errors import ConfigError
from hil.logs.runlog import RunLog
from hil.node.monitor import LOSSY_BUS
from hil.platform.errors import ParameterError
from hil.platform.params import PlatformParams
from hil.runs.case import CaseSpec, loop_config, noise_overrides, payload_overrides, run_case
from hil.runs.compare import CONTROLLERS, CompareResult, Run, run_compare
from hil.runs.compare_report import beyond_markdown, ordering
from hil.runs.lockstep import (
    LoopConfig,
    RunResult,
    make_controller,
    make_driven_plant,
    prepare,
    run_lockstep,
)
from hil.runs.outcome import Outcome


@pytest.fixture(scope="module")
def compare_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("compare")
    assert (
        main(["compare", "--out", str(out), "--duration-s", "1.2", "--jobs", "2", "--record"]) == 0
    )
    return out


def test_compare_writes_every_file_with_four_entries(compare_dir: Path) -> None:
    results = json.loads((compare_dir / "results.json").read_text())
    assert list(results) == list(CONTROLLERS) == ["fafs", "as", "ccc", "pid"]
    for table in results.values():
        assert list(table) == list(ROWS)
        assert all(isinstance(v, float) and v >= 0 for v in table.values())
    stats = json.loads((compare_dir / "stats.json").read_text())
    assert list(stats) == list(CONTROLLERS)
    assert all(s["cycles"] == 1201 and s["emulator_missing_commands"] == {} for s in stats.values())
    table2 = (compare_dir / "table2.md").read_text()
    head = table2.splitlines()[0]
    for name in CONTROLLERS:
        assert f"ours {name}" in head
    assert "| Z (m) | 0.0056 |" in table2 and "| 0.0170 |" in table2 and "| 0.0095 |" in table2
    report = (compare_dir / "report.md").read_text()
    assert "## The paper's ordering, on our numbers" in report
    assert "A-S estimates at t = 1.20 s" in report
    figures = sorted(p.name.split("_")[0] for p in compare_dir.glob("fig*.png"))
    assert figures == ["fig2", "fig3", "fig4", "fig5", "fig6", "fig7", "fig8", "fig9"]
    assert (compare_dir / "fig9_estimates_as.png").stat().st_size > 10_000


def test_compare_results_are_those_of_single_runs(compare_dir: Path) -> None:
    """A run in a worker process gives the same numbers as the same run in this process."""
    results = json.loads((compare_dir / "results.json").read_text())
    alone = run_lockstep(LoopConfig(controller="pid", duration_s=1.2)).log.table2()
    assert results["pid"] == alone


def test_ordering_and_paper_columns() -> None:
    order = ordering(PAPER_TABLE2)  # the paper's own Table 2 satisfies the paper's claims
    assert order["fafs_sync_vs_pid"]["below"] == 6
    assert order["as_sync_vs_pid"]["below"] == 6
    assert order["fafs_at_or_below_as_rows"] == 18
    md = comparison_markdown({"fafs@500Hz": PAPER_TABLE2["fafs"]}, {"fafs@500Hz": "fafs"})
    assert "| paper fafs | ours fafs@500Hz | ratio |" in md
    assert "| X (m) | 0.0030 | 0.0030 | 1.00 |" in md
    assert "| eps1 | - | 2.1e-05 | - |" in comparison_markdown({"ccc": {r: 2.1e-5 for r in ROWS}})


def test_payload_override_changes_the_plant_not_the_controllers(
    params: PlatformParams,
) -> None:
    overrides = payload_overrides(params, 0.5)
    cfg = LoopConfig(controller="pid", duration_s=0.05, plant_overrides=overrides)
    setup = prepare(cfg)
    assert setup.params.platform_mass_kg == params.platform_mass_kg  # the controllers' file
    assert setup.plant_params is not None
    assert setup.plant_params.platform_mass_kg == pytest.approx(1.5 * 1216.9)
    assert np.allclose(
        setup.plant_params.platform_inertia_kg_m2, 1.5 * np.asarray(params.platform_inertia_kg_m2)
    )
    plant = make_driven_plant(setup, cfg).plant
    nominal = make_driven_plant(prepare(LoopConfig(duration_s=0.05)), cfg).plant
    assert plant.equilibrium_forces().sum() > nominal.equilibrium_forces().sum() + 5000
    # the controllers are built from the nominal configuration, payload or not
    pid = make_controller(setup, cfg).ports[1].unit.state()
    nominal_setup = prepare(LoopConfig(controller="pid", duration_s=0.05))
    pid_nominal = make_controller(nominal_setup, cfg).ports[1].unit.state()
    assert pid["integral_force_n"] == pid_nominal["integral_force_n"]
    # A-S's truth for Fig. 9 is the plant's, its start and model the nominal ones
    run = run_lockstep(LoopConfig(controller="as", duration_s=0.05, plant_overrides=overrides))
    assert run.log.estimate_truth is not None
    assert run.log.estimate_truth[0] == pytest.approx(1825.35)
    assert run.log.estimates is not None and run.log.estimates[0, 0] < 1300


def test_mismatch_scales_the_plants_leg_bodies_not_the_controllers(
    params: PlatformParams,
) -> None:
    """The campaigns' ``mismatch`` axis: the plant's leg masses and inertias x (1 + m), the
    controllers' file untouched; a case with it runs to a row."""
    spec = CaseSpec("m", "pid", duration_s=0.05, mismatch=0.25)
    setup = prepare(loop_config(spec))
    assert setup.plant_params is not None
    for part in ("lower", "upper"):
        nominal, plant = getattr(params, part), getattr(setup.plant_params, part)
        assert getattr(setup.params, part) == nominal  # the controllers' file
        assert plant.mass_kg == pytest.approx(1.25 * nominal.mass_kg)
        assert plant.inertia_transverse_kg_m2 == pytest.approx(
            1.25 * nominal.inertia_transverse_kg_m2
        )
        assert plant.inertia_axial_kg_m2 == pytest.approx(1.25 * nominal.inertia_axial_kg_m2)
        assert plant.com_from_joint_m == nominal.com_from_joint_m
    row = run_case(spec).row
    assert row["status"] != "error" and row["sync_cycles"] > 0, row


def test_noise_override_and_unknown_keys(params: PlatformParams) -> None:
    noisy = prepare(LoopConfig(duration_s=0.05, plant_overrides=noise_overrides(params, 1)))
    assert noisy.plant_params is not None
    assert noisy.plant_params.drive.position_noise_m == params.drive.position_resolution_m == 1e-6
    assert noisy.plant_params.drive.velocity_noise_m_s == 1e-5
    with pytest.raises(ParameterError, match=r"platform\.mass_typo"):
        prepare(LoopConfig(plant_overrides={"platform.mass_typo": 1.0}))
    with pytest.raises(ParameterError, match=r"below the minimum 0\.001"):
        prepare(LoopConfig(plant_overrides={"platform.mass_kg": -1.0}))


@pytest.fixture(scope="module")
def lossy() -> RunResult:
    return run_lockstep(
        LoopConfig(duration_s=1.2, frame_loss=1e-3, frame_loss_seed=1, monitor=LOSSY_BUS)
    )


def test_frame_loss_is_counted_and_the_run_completes(lossy: RunResult) -> None:
    stats = lossy.stats
    dropped = stats["frames_dropped_by_message"]
    assert stats["frames_dropped"] == sum(dropped.values()) > 5
    assert "SYNC_FD" not in dropped
    assert len(lossy.log.t_s) == stats["cycles"] == 1201
    assert lossy.log.table2()["Z"] < 0.01  # the loop kept running
    ports = stats["ports"]
    held = stats["emulator_missing_commands"]
    for leg in range(1, 7):
        fb = dropped.get(f"FEEDBACK_FD_{leg}", 0)
        cmd = dropped.get(f"UNIT_{leg}", 0)
        # a lost feedback: the unit sends nothing that cycle; either loss: the drive holds
        assert ports[leg]["feedback_missing"] == fb
        assert fb + cmd - 1 <= held.get(leg, 0) <= fb + cmd
    assert sum(p["neighbour_stale"] for p in ports.values()) > 0
    assert stats["lost_frames_controller"] > 0  # the E2E counters saw the gaps


def test_frame_loss_is_seeded(lossy: RunResult) -> None:
    again = run_lockstep(
        LoopConfig(duration_s=1.2, frame_loss=1e-3, frame_loss_seed=1, monitor=LOSSY_BUS)
    )
    assert again.frames == lossy.frames
    other = run_lockstep(
        LoopConfig(duration_s=1.2, frame_loss=1e-3, frame_loss_seed=2, monitor=LOSSY_BUS)
    )
    assert other.stats["frames_dropped_by_message"] != lossy.stats["frames_dropped_by_message"]
    lossless = run_lockstep(LoopConfig(duration_s=0.1))
    assert "frames_dropped" not in lossless.stats


def test_compare_records_every_run_with_every_frame(compare_dir: Path) -> None:
    import json

    from mcap.reader import make_reader

    stats = json.loads((compare_dir / "stats.json").read_text())
    for name in ("fafs", "as", "ccc", "pid"):
        path = compare_dir / "logs" / f"nominal-{name}.mcap"
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {
            ch.topic: summary.statistics.channel_message_counts[cid]
            for cid, ch in summary.channels.items()
        }
        run = stats[name]  # the run's own counters
        assert counts["/can/virtual/frames"] == run["frames_recorded"] == run["frames_on_bus"]
        assert run["frames_on_bus"] > 13 * 1200


# --- a run that does not end normally is a result ---------------------------------------------
FALLING_PID = ["--set", "pid.Kp=1", "--set", "pid.Ki=0.001", "--set", "pid.Kd=1"]
"""A PID that cannot hold the platform: tracking (50 mm) stops it at t = 0.154 s."""


def test_a_nominal_run_that_trips_is_a_row_and_the_rest_completes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "c"
    argv = ["compare", "--out", str(out), "--controller", "fafs,pid", "--duration-s", "1.2",
            "--jobs", "2", "--no-plots", *FALLING_PID]  # fmt: skip
    assert main(argv) == 1
    stdout, err = capsys.readouterr()
    assert err.splitlines() == [
        "hil compare: run pid: stopped on a trip at SYNC cycle 157 (t = 0.154 s): tracking: "
        "leg 1: tracking error -50.125 mm beyond 50 mm; the rest of the comparison is written"
    ]  # one line: the workers' lifecycle records go to stdout
    results = json.loads((out / "results.json").read_text())
    assert list(results["fafs"]) == list(ROWS)
    assert results["pid"] == {
        "trip": {
            "reason": "tracking: leg 1: tracking error -50.125 mm beyond 50 mm",
            "cycle": 157,
            "t_s": 0.154,
            "never_active": False,
            "phase": "fault",
        }
    }
    row = "| pid | trip | 157 | 0.154 | tracking: leg 1: tracking error -50.125 mm beyond 50 mm |"
    report = (out / "report.md").read_text()
    assert row in report and "ours fafs" in report and "ours pid" not in report
    assert row in (out / "table2.md").read_text()
    assert "- PID: stopped on a trip at SYNC cycle 157" in report
    assert "stopped -> fault" not in err and "wrote 4 files" in stdout


def _run(name: str, n: int, outcome: Outcome, controller: str | None = None) -> Run:
    t = np.arange(n) * 0.01
    z = np.zeros((n, 6))
    lag = np.arange(1, 7) * 1e-3  # a leg error per leg: non-zero eps
    log = RunLog(t, z + 0.001, z, z + 3.0, z + 3.0 + lag, z, np.ones((n, 6)))
    reached = n > 0 and t[-1] >= 1.0
    table = log.table2() if reached else {}
    return Run(name, controller or name.split("@")[0], table, log, {}, 0.1, outcome)


def test_beyond_tables_report_a_tripped_run_as_a_row() -> None:
    ok = Outcome("inactive", 3)
    tripped = Outcome("fault", 3, "force: leg 2: force at the limit for 20 cycles", 153, 0.6)
    never = Outcome("fault", None, "enable: not operation enabled", 200)
    runs = {
        "as@1000Hz": _run("as@1000Hz", 150, ok),
        "as@250Hz": _run("as@250Hz", 60, tripped),
        "as@500Hz": _run("as@500Hz", 0, never),
    }
    late = Outcome("fault", 3, "stop complete after: end of run; then velocity: leg 4", 160, 1.57)
    runs["as@750Hz"] = _run("as@750Hz", 150, late)  # its trip came after the trajectory
    runs["as@750Hz"].stats["trajectory_cycles"] = 150
    text = beyond_markdown("rate", "A-S at three rates", runs, {"as": runs["as@1000Hz"]})
    assert "ours as@750Hz" in text  # a complete trajectory: its rows count
    assert "| as@750Hz | trip after the trajectory (its rows are in the table) | 160 |" in text
    assert "ours as@1000Hz" in text and "ours as@250Hz" not in text  # only runs that ended
    assert (
        "| as@250Hz | trip | 153 | 0.600 | force: leg 2: force at the limit for 20 cycles |" in text
    )
    assert "| as@500Hz | never active | 200 | - | enable: not operation enabled |" in text
    assert "| as@250Hz | stopped on a trip at SYNC cycle 153 (t = 0.600 s): force: " in text
    assert "- as@250Hz: stopped on a trip at SYNC cycle 153" in text
    result = CompareResult({"as": runs["as@1000Hz"]}, {"rate_as": runs}, 1.0, [])
    assert result.failed == {}
    assert list(result.beyond_failed) == [
        "rate_as/as@250Hz",
        "rate_as/as@500Hz",
        "rate_as/as@750Hz",
    ]


def test_a_comparison_shorter_than_table2_is_refused_before_it_runs(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"--duration-s 0.05 is below 1 s"):
        run_compare(LoopConfig(duration_s=0.05), tmp_path / "c", controllers=["pid"])
    assert not (tmp_path / "c").exists()
