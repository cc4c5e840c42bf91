"""100 000 seeded fuzz frames through a fresh Decoder: it never raises, counts every frame, and
accepts forged frames only at the rate an 8-bit CRC with a 4-bit alive counter allows.

The expectation of every count below is computed from the DBC layouts (lengths, formats,
signal ranges), not typed in: a random payload on an E2E identifier with the right length and
format is accepted with probability 1/256 (CRC) * 3/16 (alive counter deltas 1..3) * the
share of raw values inside every signal's DBC range; on a message without E2E (NMT,
heartbeats) with probability "share inside the range" alone.
"""

from __future__ import annotations

import math
from collections import Counter

import can
import pytest

from hil.protocol.codec import Decoded, Protocol, Reason, Rejected
from hil.protocol.fuzz import CLASSICAL_SIZES, FD_SIZES, Category, Fuzzed, random_frames
from hil.protocol.layout import CRC_SIGNAL, MessageLayout

N = 100_000
SEED = 0
PROTOCOL = Protocol.load()
BY_ID = {layout.frame_id: layout for layout in PROTOCOL.messages}
CRC_PASSED = {Reason.STALE, Reason.COUNTER_JUMP, Reason.OUT_OF_RANGE}
"""Rejections after the CRC check: the frame passed it."""
MOVES_COUNTER = {Reason.COUNTER_JUMP, Reason.OUT_OF_RANGE}
"""Rejections that still set the receiver's last alive counter (an E2E message's range is
checked after its counter)."""


def in_range_share(layout: MessageLayout) -> float:
    """Share of random raw values for which every signal is inside its DBC range."""
    share = 1.0
    for sig in layout.signals:
        if sig.name != CRC_SIGNAL:
            share *= (sig.raw_max - sig.raw_min + 1) / (1 << sig.length)
    return share


def acceptance(layout: MessageLayout) -> float:
    """Probability that a random payload of the right length and format is accepted."""
    e2e = 1 / 256 * 3 / 16 if layout.is_e2e else 1.0
    return e2e * in_range_share(layout)


def target(msg: can.Message) -> MessageLayout | None:
    """The DBC message a frame would be decoded as, if its shape is right."""
    if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
        return None
    layout = BY_ID.get(msg.arbitration_id)
    if layout is None or len(msg.data) != layout.length or bool(msg.is_fd) != layout.is_fd:
        return None
    return layout


def band(expected: float, sigmas: float = 4.0) -> tuple[float, float]:
    """Poisson band around an expected count."""
    spread = sigmas * math.sqrt(expected) + 1
    return max(0.0, expected - spread), expected + spread


@pytest.fixture(scope="module")
def run() -> tuple[list[Fuzzed], list[Decoded | Rejected], dict[str, int]]:
    frames = list(random_frames(N, SEED, protocol=PROTOCOL))
    decoder = PROTOCOL.decoder()
    results = [decoder.decode(f.msg) for f in frames]  # must not raise
    counts = {"accepted": decoder.accepted, "rejected": sum(decoder.rejections.values())}
    return frames, results, counts


def test_corpus_is_seeded_and_labelled() -> None:
    a = [
        (f.msg.arbitration_id, bytes(f.msg.data), f.category)
        for f in random_frames(2000, 7, protocol=PROTOCOL)
    ]
    b = [
        (f.msg.arbitration_id, bytes(f.msg.data), f.category)
        for f in random_frames(2000, 7, protocol=PROTOCOL)
    ]
    c = [
        (f.msg.arbitration_id, bytes(f.msg.data)) for f in random_frames(2000, 8, protocol=PROTOCOL)
    ]
    assert a == b and [x[:2] for x in a] != c
    assert len(a) == 2000
    assert {cat for _, _, cat in a} == set(Category)


def test_corpus_covers_every_shape(run: tuple[list[Fuzzed], list[object], object]) -> None:
    frames = run[0]
    msgs = [f.msg for f in frames]
    assert any(m.is_extended_id for m in msgs) and any(not m.is_extended_id for m in msgs)
    assert any(m.is_error_frame for m in msgs) and any(m.is_remote_frame for m in msgs)
    fd_lengths = {len(m.data) for m in msgs if m.is_fd}
    classical_lengths = {len(m.data) for m in msgs if not m.is_fd and not m.is_remote_frame}
    assert fd_lengths == set(FD_SIZES) and classical_lengths == set(CLASSICAL_SIZES)
    assert any(m.bitrate_switch for m in msgs if m.is_fd)
    assert any(not m.bitrate_switch for m in msgs if m.is_fd)
    assert max(m.arbitration_id for m in msgs if m.is_extended_id) > 0x7FF
    dbc_hits = sum(1 for f in frames if f.category is Category.AIMED_ID)
    assert dbc_hits > 0.05 * N


def test_every_frame_is_counted_and_every_rejection_has_a_reason(
    run: tuple[list[Fuzzed], list[Decoded | Rejected], dict[str, int]],
) -> None:
    frames, results, counts = run
    assert counts["accepted"] + counts["rejected"] == len(frames) == N
    assert sum(1 for r in results if isinstance(r, Decoded)) == counts["accepted"]
    for result in results:
        if isinstance(result, Rejected):
            assert isinstance(result.reason, Reason)
            assert str(result).startswith("rejected frame 0x")
        else:
            assert isinstance(result, Decoded)


def test_structurally_wrong_frames_are_all_rejected(
    run: tuple[list[Fuzzed], list[Decoded | Rejected], object],
) -> None:
    frames, results, _ = run
    reasons: dict[Category, Counter[str]] = {}
    for fuzzed, result in zip(frames, results, strict=True):
        outcome = result.reason.value if isinstance(result, Rejected) else "accepted"
        reasons.setdefault(fuzzed.category, Counter())[outcome] += 1
    assert set(reasons[Category.UNIFORM_EXTENDED]) == {"unknown_id"}
    assert set(reasons[Category.ERROR_FRAME]) == {"unknown_id"}
    assert set(reasons[Category.REMOTE_FRAME]) == {"unknown_id", "wrong_length"}
    # CRC-8 detects every single-bit error
    assert set(reasons[Category.NEAR_BIT_FLIP]) == {"bad_crc"}


def test_near_miss_acceptance_is_the_residual_rate_of_8_bit_e2e(
    run: tuple[list[Fuzzed], list[Decoded | Rejected], object],
) -> None:
    frames, results, _ = run
    near = [
        (f, r)
        for f, r in zip(frames, results, strict=True)
        if f.category is Category.NEAR_RANDOM_PAYLOAD
    ]
    expected = 0.0
    for fuzzed, _ in near:
        layout = target(fuzzed.msg)
        assert layout is not None and layout.is_e2e  # right id, length and format
        expected += acceptance(layout)
    accepted = sum(1 for _, r in near if isinstance(r, Decoded))
    crc_passed = sum(1 for _, r in near if isinstance(r, Decoded) or r.reason in CRC_PASSED)
    lo, hi = band(expected)
    print(
        f"\nnear_random_payload: {accepted} of {len(near)} accepted "
        f"(expected {expected:.1f}, rate {accepted / len(near):.2e}; upper bound of the "
        f"E2E alone 1/256*3/16 = {1 / 256 * 3 / 16:.2e}); {crc_passed} passed the CRC "
        f"(expected {len(near) / 256:.0f})"
    )
    assert accepted > 0, "an 8-bit CRC with a 4-bit counter cannot reject every random frame"
    assert lo <= accepted <= hi, (accepted, expected)
    crc_lo, crc_hi = band(len(near) / 256)
    assert crc_lo <= crc_passed <= crc_hi


def test_uniformly_random_frames_on_e2e_ids_are_not_accepted(
    run: tuple[list[Fuzzed], list[Decoded | Rejected], object],
) -> None:
    frames, results, _ = run
    uniform = (Category.UNIFORM_STANDARD, Category.AIMED_ID)
    expected_e2e = expected_plain = 0.0
    accepted_e2e: list[str] = []
    accepted_plain = 0
    for fuzzed, result in zip(frames, results, strict=True):
        if fuzzed.category not in uniform:
            continue
        layout = target(fuzzed.msg)
        if layout is None:
            assert isinstance(result, Rejected)
            continue
        if layout.is_e2e:
            expected_e2e += acceptance(layout)
            if isinstance(result, Decoded):
                accepted_e2e.append(str(fuzzed.msg))
        else:
            expected_plain += acceptance(layout)
            accepted_plain += isinstance(result, Decoded)
    print(
        f"\nuniform frames accepted on E2E ids: {len(accepted_e2e)} (expected "
        f"{expected_e2e:.3f}); on NMT/heartbeat ids (no E2E, CANopen): {accepted_plain} "
        f"(expected {expected_plain:.1f})"
    )
    assert expected_e2e < 0.5
    assert accepted_e2e == []  # for this seed; expected well below one per 100 000
    lo, hi = band(expected_plain)
    assert lo <= accepted_plain <= hi  # unprotected messages accept any in-range payload


def test_copies_and_replays_pass_only_after_a_forged_frame_disturbed_the_receiver(
    run: tuple[list[Fuzzed], list[Decoded | Rejected], object],
) -> None:
    """A replay inside the stale window, and a genuine frame, are judged against the last
    counter the receiver accepted. Only a forged frame that passed the CRC (1/256) can move
    that counter off the sender's sequence; until the sender's next accepted frame, genuine
    frames may be rejected as stale and replays accepted. Every such case must be explained by
    a disturbance of that identifier."""
    frames, results, _ = run
    disturbed: dict[int, bool] = {}
    outcome: Counter[str] = Counter()
    for fuzzed, result in zip(frames, results, strict=True):
        layout = target(fuzzed.msg)
        if layout is None or not layout.is_e2e:
            continue
        fid = layout.frame_id
        if fuzzed.category is Category.GENUINE:
            if isinstance(result, Decoded):
                disturbed[fid] = False
            else:
                assert disturbed.get(fid), f"genuine frame rejected: {result}"
                outcome["genuine rejected after a disturbance"] += 1
            continue
        if fuzzed.category is Category.NEAR_REPLAY:
            if isinstance(result, Decoded):
                assert disturbed.get(fid), f"replay accepted on an undisturbed receiver: {result}"
            outcome[
                f"replay {'accepted' if isinstance(result, Decoded) else result.reason.value}"
            ] += 1
        elif fuzzed.category is Category.NEAR_COPIED_ID:
            outcome[
                f"copy {'accepted' if isinstance(result, Decoded) else result.reason.value}"
            ] += 1
        if isinstance(result, Decoded) or result.reason in MOVES_COUNTER:
            disturbed[fid] = True
            outcome[f"disturbed by {fuzzed.category.value}"] += 1
    print("\n" + ", ".join(f"{k}: {v}" for k, v in sorted(outcome.items())))
    replays = sum(1 for f in frames if f.category is Category.NEAR_REPLAY)
    assert outcome["replay accepted"] < 0.01 * replays
    assert outcome["copy accepted"] < 0.01 * sum(
        1 for f in frames if f.category is Category.NEAR_COPIED_ID
    )
