"""Bus load: frame bits from the formulas, per-cycle budgets, limits, profiles, schedule, CLI."""

from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.errors import ConfigError
from hil.protocol.busload import (
    LOAD_LIMIT,
    FrameBits,
    bus_load,
    check_budget,
    classical_frame_bits,
    fd_frame_bits,
)
from hil.protocol.codec import Protocol
from hil.protocol.profiles import load_profile, profile_from_dict, shipped_profile_names
from hil.protocol.schedule import (
    cycle_messages,
    heartbeat_due,
    heartbeat_period_cycles,
    heartbeats_per_cycle_worst,
)

PROTOCOL = Protocol.load()


# --- frame bits ------------------------------------------------------------------------------
@pytest.mark.parametrize("n", range(9))
def test_classical_bits_are_55_plus_10n(n: int) -> None:
    assert classical_frame_bits(n) == 55 + 10 * n
    assert classical_frame_bits(n, extended_id=True) == 80 + 10 * n


def test_classical_8_byte_frame_is_135_bits() -> None:
    assert classical_frame_bits(8) == 135
    with pytest.raises(ConfigError, match=r"0\.\.8"):
        classical_frame_bits(9)


def canframelen_fd(n: int) -> tuple[int, int]:
    """can-utils' canframelen CFL_WORSTCASE for FD with BRS: (nominal, data) bits, floored."""
    crc = 21 if n >= 16 else 17  # sic: canframelen switches at 16, ISO 11898-1 above 16
    total = (1 + 11 + crc + 5 + 12 + 8 * n) * 5 // 4
    data = (1 + 1 + 4 + crc + 8 * n) * 5 // 4
    return total - data, data


@pytest.mark.parametrize(
    ("n", "nominal", "data"),
    [
        # nominal: ceil(23 * 5/4) = 29; data: ceil((6 + 17 + 8n) * 5/4)
        (4, 29, 69),  # 55 -> 68.75
        (8, 29, 109),  # 87 -> 108.75
        (12, 29, 149),  # 119 -> 148.75
        (16, 29, 189),  # 151 -> 188.75 (CRC-17 up to 16 bytes)
        (20, 29, 234),  # 6 + 21 + 160 = 187 -> 233.75 (CRC-21 above 16 bytes)
    ],
)
def test_fd_bits_from_the_formula(n: int, nominal: int, data: int) -> None:
    bits = fd_frame_bits(n)
    assert (bits.nominal_bits, bits.data_bits) == (nominal, data)
    # within one bit per phase of canframelen, and never below it
    cfl_nominal, cfl_data = canframelen_fd(n)
    if n != 16:  # canframelen's CRC length differs at exactly 16 bytes
        assert 0 <= bits.nominal_bits - cfl_nominal <= 1
        assert 0 <= bits.data_bits - cfl_data <= 1


def test_fd_8_byte_frame_at_1_and_5_mbit_is_about_51_us() -> None:
    time_s = fd_frame_bits(8).time_s(1e6, 5e6)
    assert time_s == pytest.approx(29e-6 + 109 / 5e6)  # 50.8 us
    assert 50e-6 < time_s < 52e-6


def test_fd_without_brs_is_all_at_the_nominal_rate() -> None:
    assert fd_frame_bits(8, brs=False) == FrameBits(-(-(23 + 87) * 5 // 4), 0)
    with pytest.raises(ConfigError, match="not one of"):
        fd_frame_bits(10)


# --- per-profile budgets -------------------------------------------------------------------------
def test_shipped_profiles() -> None:
    assert shipped_profile_names() == ("classical-1M", "fd-1M-5M", "fd-1M-8M")
    for name in shipped_profile_names():
        check_budget(load_profile(name), protocol=PROTOCOL)  # every shipped profile fits


def test_classical_profile_figures() -> None:
    load = bus_load(load_profile("classical-1M"), protocol=PROTOCOL)
    # SYNC 4 B + 6 FEEDBACK 8 B + 6 EXCHANGE 8 B + 6 COMMAND 6 B + 1 heartbeat 1 B
    bits = 95 + 6 * 135 + 6 * 135 + 6 * 115 + 65
    assert bits == 2470
    assert load.frames_per_cycle == 20
    assert load.cycle_time_s == pytest.approx(bits / 1e6)
    assert load.rate_hz == 250
    assert load.load == pytest.approx(bits / 1e6 * 250)  # 61.75 %
    assert load.max_rate_hz == pytest.approx(0.70 / (bits / 1e6))  # 283.4 Hz
    # the estimate: 19 frames of 8 bytes without heartbeat, about 270 Hz
    assert pytest.approx(272.9, abs=0.1) == 0.70 / (19 * 135e-6)


def test_fd_1m_5m_cannot_reach_1_khz_and_its_shipped_rate_fits() -> None:
    profile = load_profile("fd-1M-5M")
    cycle_us = (29 + 69 / 5) + 6 * (29 + 109 / 5) + 6 * (29 + 149 / 5) + 65  # 765.4 us
    load = bus_load(profile, 1000.0, protocol=PROTOCOL)
    assert load.frames_per_cycle == 14  # 13 cyclic frames + 1 heartbeat
    assert load.cycle_time_s * 1e6 == pytest.approx(cycle_us)
    assert load.load == pytest.approx(cycle_us * 1e-3)
    assert load.load > LOAD_LIMIT
    assert (load.cycle_time_s - 65e-6) * 1000 > LOAD_LIMIT  # over even without a heartbeat
    assert load.max_rate_hz == pytest.approx(0.70 / (cycle_us * 1e-6))  # 914.5 Hz
    shipped = check_budget(profile, protocol=PROTOCOL)
    assert shipped.rate_hz == 900 and shipped.load <= LOAD_LIMIT


def test_fd_1m_8m_runs_1_khz_within_70_percent() -> None:
    cycle_us = (29 + 69 / 8) + 6 * (29 + 109 / 8) + 6 * (29 + 149 / 8) + 65  # 644.125 us
    load = check_budget(load_profile("fd-1M-8M"), 1000.0, protocol=PROTOCOL)
    assert load.cycle_time_s * 1e6 == pytest.approx(cycle_us)
    assert load.load == pytest.approx(0.644125)
    assert load.load <= 0.70


@pytest.mark.parametrize("bitrate", [50_000, 125_000, 250_000, 1_000_000])
def test_max_rate_is_the_highest_rate_within_the_limit(bitrate: int) -> None:
    # At low rates more heartbeats fall in one cycle (2 per cycle at 35 Hz, 125 kbit/s): the
    # highest rate must use the heartbeat count of that rate, not of the profile's rate.
    profile = load_profile("classical-1M").replace(bitrate_bit_s=bitrate, rate_hz=100.0)
    max_rate = bus_load(profile, protocol=PROTOCOL).max_rate_hz
    at_max = bus_load(profile, max_rate, protocol=PROTOCOL)
    assert at_max.load == pytest.approx(LOAD_LIMIT, rel=1e-9)
    for factor in (1.001, 1.05, 1.5, 3.0):
        assert bus_load(profile, max_rate * factor, protocol=PROTOCOL).load > LOAD_LIMIT
    if bitrate == 125_000:
        assert at_max.heartbeats_per_cycle == 2


def test_over_limit_configuration_is_refused_with_the_figures() -> None:
    with pytest.raises(ConfigError) as info:
        check_budget(load_profile("fd-1M-5M"), 1000.0, protocol=PROTOCOL)
    text = str(info.value)
    assert "cycle.rate_hz" in text and "1000 Hz" in text
    assert "76.54 %" in text and "70 % limit" in text and "914.5 Hz" in text
    with pytest.raises(ConfigError, match=r"classical-1M.*123\.50 %"):
        check_budget(load_profile("classical-1M").replace(bitrate_bit_s=500_000), protocol=PROTOCOL)


def test_fd_message_on_a_classical_profile_is_refused() -> None:
    data = profile_dict(fd=False)
    data["cycle"]["messages"] = ["SYNC", "UNIT_{leg}"]
    with pytest.raises(ConfigError, match=r"cycle\.messages.*UNIT_1 is a CAN FD frame"):
        bus_load(profile_from_dict(data), protocol=PROTOCOL)
    data["cycle"]["messages"] = ["SYNC", "NOPE_{leg}"]
    with pytest.raises(ConfigError, match=r"cycle\.messages.*NOPE"):
        bus_load(profile_from_dict(data), protocol=PROTOCOL)


# --- profiles ----------------------------------------------------------------------------------
def profile_dict(fd: bool = True) -> dict[str, Any]:
    bus: dict[str, object] = {"fd": fd, "bitrate_bit_s": 1_000_000}
    if fd:
        bus["data_bitrate_bit_s"] = 5_000_000
    return {
        "schema_version": 1,
        "name": "test",
        "bus": bus,
        "cycle": {"rate_hz": 500.0, "messages": ["SYNC_FD", "FEEDBACK_FD_{leg}", "UNIT_{leg}"]},
        "heartbeat": {"message": "HEARTBEAT_{leg}", "rate_hz": 10.0, "staggered": True},
    }


@pytest.mark.parametrize(
    ("section", "key", "value", "match"),
    [
        ("bus", "bitrate_bit_s", 2_000_000, "bus.bitrate_bit_s.*above"),
        ("bus", "data_bitrate_bit_s", 500_000, "bus.data_bitrate_bit_s.*>= bus.bitrate_bit_s"),
        ("cycle", "rate_hz", 0, "cycle.rate_hz.*minimum 5"),
        ("cycle", "rate_hz", "fast", "cycle.rate_hz.*number"),
        ("cycle", "messages", [], "cycle.messages"),
        ("heartbeat", "staggered", "yes", "heartbeat.staggered.*bool"),
        ("bus", "bitrate", 1, "bus.bitrate.*not a known key"),
    ],
)
def test_invalid_profiles_name_the_field(section: str, key: str, value: object, match: str) -> None:
    data = profile_dict()
    data[section][key] = value
    with pytest.raises(ConfigError, match=match):
        profile_from_dict(data)


def test_profile_files_and_names(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such shipped profile"):
        load_profile("nope")
    path = tmp_path / "p.toml"
    path.write_text("schema_version = 1\nname = 'x'\n[bus]\nfd = false\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"p\.toml.*bitrate_bit_s.*missing"):
        load_profile(path)
    data = profile_dict(fd=False)
    data["bus"]["data_bitrate_bit_s"] = 5e6
    with pytest.raises(ConfigError, match=r"only allowed with bus\.fd = true"):
        profile_from_dict(data)


# --- heartbeat schedule --------------------------------------------------------------------
@pytest.mark.parametrize("rate_hz", [60.0, 250.0, 283.0, 900.0, 1000.0])
def test_staggered_heartbeats_at_most_one_per_cycle_and_each_drive_at_10_hz(
    rate_hz: float,
) -> None:
    profile = load_profile("classical-1M").replace(rate_hz=rate_hz)
    period = heartbeat_period_cycles(profile)
    assert period == round(rate_hz / 10)
    per_cycle = [
        sum(heartbeat_due(profile, leg, cycle) for leg in range(1, 7)) for cycle in range(period)
    ]
    assert max(per_cycle) == 1 == heartbeats_per_cycle_worst(profile)
    assert sum(per_cycle) == 6  # each drive exactly once per period
    names = cycle_messages(profile, PROTOCOL, 0)
    assert names[0] == "SYNC" and names[-1] == "HEARTBEAT_1" and len(names) == 20


def test_heartbeat_worst_case_low_rate_and_unstaggered() -> None:
    profile = load_profile("classical-1M")
    assert heartbeats_per_cycle_worst(profile.replace(rate_hz=30.0)) == 2
    unstaggered = profile_from_dict(
        {
            **profile_dict(),
            "heartbeat": {"message": "HEARTBEAT_{leg}", "rate_hz": 10.0, "staggered": False},
        }
    )
    assert heartbeats_per_cycle_worst(unstaggered) == 6
    load = bus_load(unstaggered, protocol=PROTOCOL)
    assert load.heartbeats_per_cycle == 6
    assert load.frames_per_cycle == 13 + 6


# --- CLI -----------------------------------------------------------------------------------
def test_cli_busload_all_profiles(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["busload"]) == 0
    out = capsys.readouterr().out
    for name in shipped_profile_names():
        assert f"profile {name}" in out
    assert "FEEDBACK_{leg}" in out and "135" in out
    assert "2470.00 us" in out and "61.75 %" in out and "283.4 Hz" in out
    assert "765.40 us" in out and "914.5 Hz" in out
    assert "64.41 %" in out


def test_cli_busload_over_limit_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["busload", "--profile", "fd-1M-5M", "--rate-hz", "1000"]) == 1
    out = capsys.readouterr().out
    assert "76.54 %" in out and "OVER THE LIMIT" in out


def test_cli_busload_overrides_and_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["busload", "--profile", "fd-1M-5M", "--data-bitrate", "8e6"]) == 0
    assert "8 Mbit/s data" in capsys.readouterr().out
    assert main(["busload", "--profile", "classical-1M", "--data-bitrate", "5e6"]) == 2
    assert "only allowed with bus.fd = true" in capsys.readouterr().err
    assert main(["busload", "--profile", "nope"]) == 2
    capsys.readouterr()
    assert main(["busload", "--rate-hz", "-1"]) == 2  # argparse's refusal: one line, no exit
    assert capsys.readouterr().err.strip().splitlines() == [
        "hil busload: error: argument --rate-hz: '-1' must be a finite number > 0 "
        "(`hil busload --help` lists the options)"
    ]
