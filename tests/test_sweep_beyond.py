"""``hil compare --beyond`` is a small campaign (hil/data/campaigns/beyond.toml) on the sweep's
Dask engine: its cases start from the comparison's configuration, and its files are written as
before."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import main
from hil.runs.case import run_case
from hil.runs.lockstep import LoopConfig
from hil.sweep.beyond import beyond_cases


def test_the_beyond_campaign_starts_from_the_comparisons_configuration() -> None:
    base = LoopConfig(duration_s=1.5, blend_s=0.02, substeps=3)
    _, cases = beyond_cases(base, ["pid", "fafs"], {"pid": {"Kd": 4500.0}}, 1000.0)
    keys = sorted((c.group, c.controller, c.axes["rate_hz"]) for c in cases if c.group == "rate")
    # fafs is compared at its nominal rate anyway; A-S is not in this comparison: all three
    assert keys == [
        ("rate", "as", 250.0), ("rate", "as", 500.0), ("rate", "as", 1000.0),
        ("rate", "fafs", 250.0), ("rate", "fafs", 500.0),
    ]  # fmt: skip
    others = {(c.group, c.controller) for c in cases if c.group != "rate"}
    assert others == {(g, n) for g in ("payload", "noise", "loss") for n in ("pid", "fafs")}
    pid = next(c for c in cases if (c.group, c.controller) == ("payload", "pid"))
    assert pid.spec.settings == {"Kd": 4500.0} and pid.spec.payload == 0.5
    from hil.runs.case import loop_config

    cfg = loop_config(pid.spec)
    assert (cfg.duration_s, cfg.blend_s, cfg.substeps) == (1.5, 0.02, 3)
    assert cfg.plant_overrides["platform.mass_kg"] == pytest.approx(1.5 * 1216.9)
    lossy = loop_config(next(c for c in cases if c.group == "loss").spec)
    assert lossy.frame_loss == 0.001 and lossy.monitor["counter_jump"] == {"reaction": "warn"}


def test_compare_beyond_runs_on_the_engine_and_writes_its_tables(tmp_path: Path) -> None:
    out = tmp_path / "c"
    args = ["compare", "--beyond", "--controller", "pid", "--duration-s", "1.0", "--no-plots"]
    assert main([*args, "--jobs", "2", "--out", str(out)]) == 0
    names = sorted(p.name for p in (out / "beyond").iterdir())
    assert names == ["loss.md", "noise.md", "payload.md", "rate.md", "results.json", "stats.json"]
    results = json.loads((out / "beyond" / "results.json").read_text())
    assert set(results) == {"payload", "noise", "loss", "rate", "rate_as"}
    assert set(results["rate"]) == {"fafs@1000Hz", "fafs@500Hz", "fafs@250Hz"}
    stats = json.loads((out / "beyond" / "stats.json").read_text())
    assert stats["loss"]["pid"]["frames_dropped"] > 0
    # a beyond run in a Dask worker is the same run as here, number for number
    _, cases = beyond_cases(LoopConfig(duration_s=1.0), ["pid"], {}, 1000.0)
    payload = next(c for c in cases if c.group == "payload")
    alone = run_case(payload.spec)
    assert results["payload"]["pid"] == {k: alone.row[k] for k in results["payload"]["pid"]}
    assert "payload +50% of the platform mass" in (out / "beyond" / "payload.md").read_text()
