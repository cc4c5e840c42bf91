"""``hil demo`` end to end (short), and refusal of a configuration over its bus budget."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from hil.analysis.metrics import ROWS
from hil.cli import main


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--out", str(out), "--duration-s", "1.2"]) == 0
    return out


def test_demo_writes_results_in_the_documented_format(demo_dir: Path) -> None:
    results = json.loads((demo_dir / "results.json").read_text())
    assert list(results) == ["fafs"]
    assert list(results["fafs"]) == list(ROWS)
    assert all(isinstance(v, float) and v >= 0 for v in results["fafs"].values())
    assert "| Z (m) | 0.0056 |" in (demo_dir / "table2.md").read_text()


def test_demo_writes_the_figures(demo_dir: Path) -> None:
    names = sorted(p.name for p in demo_dir.glob("fig*.png"))
    assert [n.split("_")[0] for n in names] == [
        "fig2",
        "fig3",
        "fig4",
        "fig5",
        "fig6",
        "fig7",
        "fig8",
    ]
    assert all((demo_dir / n).stat().st_size > 10_000 for n in names)


def test_demo_log_holds_every_frame_raw_and_decoded(demo_dir: Path) -> None:
    stats = json.loads((demo_dir / "stats.json").read_text())
    with open(demo_dir / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        counts = {
            ch.topic: summary.statistics.channel_message_counts[cid]  # type: ignore[union-attr]
            for cid, ch in summary.channels.items()
        }
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    beats = sum(v for k, v in counts.items() if k.startswith("/can/virtual/HEARTBEAT_"))
    assert beats >= 6  # 10 Hz per drive over 1.2 s
    # start-up: one NMT start answered by six drive and six leg-unit heartbeats; end of run:
    # one NMT stop (answered by the drives' heartbeats, counted in beats)
    assert counts["/can/virtual/NMT"] == 2
    assert sum(v for k, v in counts.items() if k.startswith("/can/virtual/UNIT_HEARTBEAT_")) == 6
    # every SYNC cycle (enable handshake, trajectory, safe stop): SYNC, 6 feedback, 6 commands
    sync_cycles = stats["sync_cycles"]
    lifecycle = stats["lifecycle"]
    assert [(t["from"], t["to"]) for t in lifecycle] == [
        ("inactive", "active"),
        ("active", "stopping"),
        ("stopping", "inactive"),
    ]
    assert lifecycle[0]["cycle"] == stats["active_cycle"] > 0  # after the enable handshake
    assert lifecycle[1]["cycle"] == stats["active_cycle"] + stats["cycles"]  # end of trajectory
    assert lifecycle[2]["cycle"] == sync_cycles - 1  # stop complete: the master's last SYNC
    assert counts["/can/virtual/SYNC_FD"] == sync_cycles
    assert counts["/can/virtual/UNIT_1"] == counts["/can/virtual/FEEDBACK_FD_1"] == sync_cycles
    total = 13 * sync_cycles + beats + 2 + 6
    assert counts["/can/virtual/frames"] == stats["frames_on_bus"] == total
    decoded = sum(
        v for k, v in counts.items() if k.startswith("/can/virtual/") and k != "/can/virtual/frames"
    )
    assert decoded == stats["frames_on_bus"]  # every frame decoded (none rejected here)
    assert counts["/emulator/truth"] == sync_cycles  # the plant's pose at every SYNC
    assert "BO_ 385 FEEDBACK_1" in metadata["dbc"]["text"]
    assert metadata["run"]["controller"] == "fafs"


def test_configuration_over_the_bus_budget_is_refused_at_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status = main(["demo", "--out", str(tmp_path), "--profile", "fd-1M-5M", "--rate-hz", "1000"])
    assert status == 2
    err = capsys.readouterr().err
    assert "76.5" in err and "70 %" in err and "rate_hz" in err
    assert not (tmp_path / "results.json").exists()
