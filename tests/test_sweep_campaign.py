"""``hil sweep``'s campaign file: every refusal names the field, the value and the limit; case ids
and seeds are stable and derive from the campaign seed and the case's condition."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.errors import ConfigError
from hil.sweep.campaign import load_campaign, parse_campaign
from hil.sweep.cases import derive_seed, expand

ROOT = Path(__file__).resolve().parents[1]


def _data(**extra: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "campaign": {"name": "t", "seed": 7, "seeds": 2, "duration_s": 0.3},
        "controllers": {"pid": {"controller": "pid"}, "fafs": {"controller": "fafs"}},
        "axes": {"noise": [0.0, 3.0], "rate_hz": [1000.0, 500.0]},
    }
    data.update(extra)
    return data


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"axes": {"noise": [0.0, -1.0]}},
            "config 'axes.noise[1]': value -1.0 is below the minimum 0",
        ),
        (
            {"axes": {"frame_loss": [0.6]}},
            "config 'axes.frame_loss[0]': value 0.6 is above the maximum 0.5",
        ),
        ({"axes": {"speed": [1.0]}}, "config 'axes.speed': value [1.0] is not a known axis"),
        (
            {"axes": {"payload": {"uniform": [0.5, 0.1]}}},
            "config 'axes.payload.uniform': value [0.5, 0.1] must have lo <= hi",
        ),
        (
            {"axes": {"fault": {"uniform": [0, 1]}}},
            "config 'axes.fault.uniform': value [0, 1] must be [lo, hi] of a numeric axis",
        ),
        (
            {"axes": {"noise": [1.0, 1.0]}},
            "config 'axes.noise': value [1.0, 1.0] names a value twice",
        ),
        (
            {"axes": {"fault": ["drop-all"]}},
            "config 'axes.fault': value 'drop-all' names no [faults.NAME] plan",
        ),
        (
            {"controllers": {"x": {"controller": "lqr"}}},
            "config 'controllers.x.controller': value 'lqr' is not one of",
        ),
        ({"controllers": {}}, "config 'controllers': value {} must name at least one controller"),
        ({"plots": {}}, "config 'plots': value {} is not a known table"),
        (
            {"group": [{"name": "g", "axes": {}}]},
            "config 'axes': value {'noise': [0.0, 3.0], 'rate_hz': [1000.0, 500.0]} and "
            "[[group]] exclude each other",
        ),
        ({"report": {"pairs": [["pid", "as"]]}}, "config 'report.pairs[0]': value ['pid', 'as']"),
    ],
)
def test_a_bad_campaign_names_field_value_and_limit(change: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_campaign(_data(**change), "c.toml")
    assert str(info.value).startswith("campaign 'c.toml': ")
    assert message in str(info.value)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("seeds", 0, "config 'campaign.seeds': value 0 is below the minimum 1"),
        ("seed", -3, "config 'campaign.seed': value -3 is below the minimum 0"),
        ("duration_s", 0.0, "config 'campaign.duration_s': value 0.0 must be > 0"),
        ("metrics", ["dq1", "dq7"], "config 'campaign.metrics[1]': value 'dq7' is not a Table 2"),
        ("colour", "red", "config 'campaign.colour': value 'red' is not a known key"),
    ],
)
def test_a_bad_campaign_table_is_refused(key: str, value: object, message: str) -> None:
    data = _data()
    data["campaign"][key] = value
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_campaign(data, "c.toml")


def test_controller_settings_and_fault_plans_are_checked_by_their_owners(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(
        '[campaign]\nname = "t"\nseed = 1\n'
        '[controllers.as]\ncontroller = "as"\nsettings = { model = "legs_only" }\n'
    )
    with pytest.raises(ConfigError, match=r"controllers\.as\.settings: as config 'model': value "):
        load_campaign(path)
    path.write_text(
        '[campaign]\nname = "t"\nseed = 1\n[controllers.pid]\ncontroller = "pid"\n'
        '[faults.bad]\nfault = [{ kind = "drop", messages = ["NO_SUCH_FRAME"], '
        'direction = "tx" }]\n'
        '[axes]\nfault = ["bad"]\n'
    )
    with pytest.raises(ConfigError, match=r"campaign '.*c\.toml': faults\.bad: .*NO_SUCH_FRAME"):
        load_campaign(path)


def test_the_command_line_refuses_a_bad_campaign_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "c.toml"
    path.write_text(
        '[campaign]\nname = "t"\nseed = 1\nseeds = 5000\n[controllers.p]\ncontroller = "pid"\n'
    )
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "config 'campaign.seeds': value 5000 is above the maximum 1000" in err
    assert not (tmp_path / "o").exists()
    assert main(["sweep", str(path), "--quick", "--out", str(tmp_path / "o")]) == 2
    assert "--quick needs the file's [quick] table" in capsys.readouterr().err


def test_case_ids_are_stable_and_seeds_derive_from_campaign_seed_and_condition() -> None:
    cases = expand(parse_campaign(_data(), "c.toml"))
    again = expand(parse_campaign(_data(), "c.toml"))
    assert [(c.case_id, c.seed, c.spec) for c in cases] == [
        (c.case_id, c.seed, c.spec) for c in again
    ]
    ids = [c.case_id for c in cases]
    # noise 0 draws nothing: one copy; noise 3 draws: two seeds; each for both controllers
    assert ids[:4] == [
        "pid/noise=0/rate_hz=1000/seed=0",
        "fafs/noise=0/rate_hz=1000/seed=0",
        "pid/noise=0/rate_hz=500/seed=0",
        "fafs/noise=0/rate_hz=500/seed=0",
    ]
    assert len(ids) == len(set(ids)) == 2 * (2 + 2 * 2)
    case = next(c for c in cases if c.case_id == "fafs/noise=3/rate_hz=500/seed=1")
    expected = int.from_bytes(hashlib.sha256(b"7/noise=3/rate_hz=500/seed=1").digest()[:8], "big")
    assert case.seed == expected % 2**32 == derive_seed(7, "noise=3/rate_hz=500/seed=1")
    twin = next(c for c in cases if c.case_id == "pid/noise=3/rate_hz=500/seed=1")
    assert (twin.seed, twin.spec.noise_seed) == (case.seed, case.spec.noise_seed)  # same draws
    assert (
        case.spec.noise_seed
        != next(c for c in cases if c.case_id == "fafs/noise=3/rate_hz=500/seed=0").spec.noise_seed
    )
    # another campaign seed: other case seeds; another axis value: the others' ids and seeds stay
    other = _data()
    other["campaign"]["seed"] = 8
    assert expand(parse_campaign(other, "c.toml"))[-1].seed != cases[-1].seed
    wider = _data(axes={"noise": [0.0, 3.0, 1.0], "rate_hz": [1000.0, 500.0]})
    by_id = {c.case_id: c.seed for c in expand(parse_campaign(wider, "c.toml"))}
    assert all(by_id[c.case_id] == c.seed for c in cases)


def test_random_axes_are_drawn_per_condition_from_the_case_seed() -> None:
    data = _data(axes={"payload": {"uniform": [0.0, 0.5]}, "frame_loss": {"choice": [0.0, 0.01]}})
    data["campaign"]["seeds"] = 4
    cases = expand(parse_campaign(data, "c.toml"))
    assert [c.case_id for c in cases][:2] == ["pid/seed=0", "fafs/seed=0"]
    payloads = [c.spec.payload for c in cases]
    assert all(0.0 <= p <= 0.5 for p in payloads)
    assert payloads[0] == payloads[1] and len(set(payloads)) == 4  # per condition, not per law
    assert payloads == [c.spec.payload for c in expand(parse_campaign(data, "c.toml"))]


def test_shipped_campaigns_validate_and_expand() -> None:
    full = load_campaign(ROOT / "campaigns" / "paper-ordering.toml")
    quick = load_campaign(ROOT / "campaigns" / "paper-ordering.toml", quick=True)
    assert len(expand(full)) == 6 * 3 * 3 * 2 * 3  # controllers x noise x rates x loss x seeds
    assert len(expand(quick)) == 6 * 2 * 2 * 2
    assert quick.duration_s == 1.2 and full.duration_s == 6.0
    settings = full.controllers["as-mismatch"].settings
    assert settings["model"] == "platform_only"
    assert full.controllers["fafs-cond20"].settings == {"K_G": 3600.0, "D_G_0": 1000.0}


def test_a_case_whose_run_is_refused_is_named_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "c.toml"
    path.write_text(
        '[campaign]\nname = "t"\nseed = 1\nduration_s = 0.5\n[controllers.p]\ncontroller = "pid"\n'
        "[axes]\nrate_hz = [1000.0, 9000.0]\n"
    )
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert (
        err.count("\n") == 1
        and "case p/rate_hz=9000/seed=0: " in err
        and "above the 70 % limit" in err
    )
    assert not (tmp_path / "o").exists()


def test_the_fault_axes_move_the_plans_cycles_and_seed_each_case() -> None:
    drop = {"kind": "drop", "messages": ["FEEDBACK_FD_2"], "direction": "tx"}
    event = {"kind": "drive_fault", "leg": 3, "cycle": 150, "code": "over_current"}
    plans = {"fb2": {"fault": [{**drop, "from_cycle": 100, "to_cycle": 119}, event]}}
    data = _data(faults=plans, axes={"fault": ["none", "fb2"], "fault_cycle": [200, 300]})
    cases = {c.case_id: c for c in expand(parse_campaign(data, "c.toml"))}
    assert cases["pid/fault=none/fault_cycle=200/seed=0"].spec.faults is None
    plan = cases["pid/fault=fb2/fault_cycle=300/seed=1"].spec.faults
    assert plan is not None
    drop, event = plan["fault"]
    assert (drop["from_cycle"], drop["to_cycle"], event["cycle"]) == (300, 319, 300)
    assert plan["seed"] == derive_seed(cases["pid/fault=fb2/fault_cycle=300/seed=1"].seed, "faults")
    assert plan["seed"] != cases["pid/fault=fb2/fault_cycle=300/seed=0"].spec.faults["seed"]
