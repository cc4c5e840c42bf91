"""The emulator node as six CiA 402 drives: scripted exchanges on python-can's virtual bus.

Each test is a script: frames built by :class:`Protocol` are handed to ``node.handle``; what
the node sends is read back from a second bus on the same (unique) virtual channel.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import can
import numpy as np
import pytest

from hil.platform.params import PlatformParams
from hil.protocol.cia402 import EmcyCode, State, statusword
from hil.protocol.codec import NMT, Decoded, Protocol
from plant_emulator.brake import LegMode
from plant_emulator.drive import DrivenPlant, LegDrives
from plant_emulator.node import EmulatorNode, brake_release_periods
from plant_emulator.plant import Plant

PERIOD_S = 1e-3
LEGS = (1, 2, 3, 4, 5, 6)
S = State


class Rig:
    """A node on one virtual channel and a master's view of it."""

    def __init__(self, params: PlatformParams, twist: list[float] | None = None, **kw: Any) -> None:
        drive = {k: kw.pop(k) for k in list(kw) if hasattr(params.drive, k)}
        self.protocol = Protocol.load()
        channel = f"emu-{uuid.uuid4().hex}"
        self.node_bus = can.Bus(interface="virtual", channel=channel)
        self.master = can.Bus(interface="virtual", channel=channel)
        plant = Plant(params, substeps=2)
        plant.set_state(params.home_pose, twist)
        self.driven = DrivenPlant(plant, LegDrives(replace(params.drive, **drive)))
        self.node = EmulatorNode(
            self.driven, self.node_bus, self.protocol, fd=False, period_s=PERIOD_S, **kw
        )
        self.decoder = self.protocol.decoder()
        self.cmd_counter = dict.fromkeys(LEGS, 0)
        self.next_cycle = 0
        self.eq = plant.equilibrium_forces()
        self.raw: list[tuple[int, bytes]] = []  # every frame the master received

    def close(self) -> None:
        self.master.shutdown()
        self.node_bus.shutdown()

    def received(self) -> list[Decoded]:
        out = []
        while (msg := self.master.recv(timeout=0)) is not None:
            self.raw.append((msg.arbitration_id, bytes(msg.data)))
            result = self.decoder.decode(msg)
            assert isinstance(result, Decoded), str(result)
            out.append(result)
        return out

    def nmt(self, command: int, node_id: int = 0) -> list[Decoded]:
        self.node.handle(self.protocol.encode(NMT, {"command": command, "node_id": node_id}))
        return self.received()

    def command(
        self,
        controlword: int,
        force: np.ndarray | float = 0.0,
        *,
        mode: int = 10,
        legs: tuple[int, ...] = LEGS,
    ) -> None:
        forces = np.broadcast_to(np.asarray(force, dtype=float), (6,))
        for leg in legs:
            self.node.handle(
                self.protocol.encode_command(
                    leg,
                    force_n=float(forces[leg - 1]),
                    controlword=controlword,
                    mode=mode,
                    counter=self.cmd_counter[leg],
                )
            )
            self.cmd_counter[leg] = (self.cmd_counter[leg] + 1) % 16

    def sync(self, cycle: int | None = None) -> list[Decoded]:
        cycle = self.next_cycle if cycle is None else cycle
        self.node.handle(self.protocol.encode_sync(cycle))
        self.next_cycle = cycle + 1
        return self.received()

    def statuses(self, frames: list[Decoded]) -> list[int]:
        fb = {f.leg: int(f["status"]) for f in frames if f.name.startswith("FEEDBACK")}
        return [fb[leg] for leg in LEGS]

    def enable(self, force: np.ndarray | float = 0.0) -> None:
        """NMT start and the handshake; the drives report operation enabled at the last SYNC."""
        self.nmt(0x01)
        self.sync()
        for cw in (0x06, 0x07, 0x0F):
            self.command(cw, force)
            self.sync()
        assert self.node.drive_states() == (S.OPERATION_ENABLED,) * 6


@pytest.fixture
def rig_factory(params: PlatformParams) -> Iterator[Any]:
    rigs: list[Rig] = []

    def make(**kw: Any) -> Rig:
        rig = Rig(params, **kw)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.close()


def emcys(frames: list[Decoded]) -> list[Decoded]:
    return [f for f in frames if f.name.startswith("EMCY")]


# --- the state machine on the wire ------------------------------------------------------------
def test_the_enable_handshake_takes_one_sync_per_step(rig_factory: Any) -> None:
    rig = rig_factory()
    boot = rig.nmt(0x01)
    assert [(f.name, f["state"]) for f in boot] == [(f"HEARTBEAT_{i}", 5) for i in LEGS]
    assert rig.statuses(rig.sync()) == [0x50] * 6  # SYNC 0: switch on disabled
    script = [(0x06, 0x31, S.READY_TO_SWITCH_ON), (0x07, 0x33, S.SWITCHED_ON)]
    script.append((0x0F, 0x37, S.OPERATION_ENABLED))
    for cw, status, state in script:  # SYNC 1, 2, 3
        rig.command(cw)
        assert rig.node.drive_states() != (state,) * 6  # nothing happens before the SYNC
        assert rig.statuses(rig.sync()) == [status] * 6
        assert rig.node.drive_states() == (state,) * 6


def test_before_the_nmt_start_the_drives_are_not_ready(rig_factory: Any) -> None:
    rig = rig_factory()
    rig.command(0x06)
    assert rig.statuses(rig.sync()) == [statusword(S.NOT_READY_TO_SWITCH_ON)] * 6
    rig.nmt(0x01)
    rig.command(0x06)
    assert rig.statuses(rig.sync()) == [0x31] * 6


def test_drives_start_disabled_and_braked(rig_factory: Any) -> None:
    rig = rig_factory()
    assert rig.node.drive_states() == (S.NOT_READY_TO_SWITCH_ON,) * 6
    assert rig.node.brake_engaged() == (True,) * 6
    start = rig.driven.plant.pose
    rig.nmt(0x01)
    for _ in range(300):  # no commands at all: the brakes hold the platform
        rig.sync()
    assert np.abs(rig.driven.plant.pose - start).max() < 1e-6


def test_a_missing_command_sets_the_warning_bit(rig_factory: Any) -> None:
    rig = rig_factory()
    rig.nmt(0x01)
    rig.sync()
    rig.command(0x06, legs=(1, 2, 3, 4, 5))
    status = rig.statuses(rig.sync())
    assert status[:5] == [0x31] * 5
    assert status[5] == 0x50 | 0x80  # leg 6 got nothing: still disabled, warning
    assert rig.node.missing_commands[6] == 1


def test_auto_enable_is_the_old_behaviour(rig_factory: Any) -> None:
    rig = rig_factory(auto_enable=True)
    assert rig.node.drive_states() == (S.OPERATION_ENABLED,) * 6
    assert rig.node.brake_engaged() == (False,) * 6
    assert rig.statuses(rig.sync()) == [0x37] * 6
    rig.command(0x0F, rig.eq)
    rig.sync()
    assert rig.driven.drives.force_n == pytest.approx(rig.eq, abs=0.01)  # at once, no brake
    assert rig.node.brake_engaged() == (False,) * 6


# --- force, brake release, modes --------------------------------------------------------------
def test_brake_release_time_is_whole_periods_and_at_least_one() -> None:
    assert brake_release_periods(0.002, 1e-3) == 2
    assert brake_release_periods(0.0025, 1e-3) == 3
    assert brake_release_periods(0.0, 1e-3) == 1
    assert brake_release_periods(0.002, 2e-3) == 1


def test_force_applies_once_the_brake_is_released(rig_factory: Any) -> None:
    rig = rig_factory()
    start = rig.driven.plant.pose
    rig.enable(force=rig.eq)  # the 0x0F frame already carries the equilibrium force
    brakes = []
    for _ in range(5):
        brakes.append(rig.node.brake_engaged()[0])
        rig.command(0x0F, rig.eq)
        rig.sync()
    # entered OE at SYNC 3: braked over periods 3 and 4 (0.002 s), released from SYNC 5 on
    assert brakes == [True, True, False, False, False]
    assert rig.driven.drives.force_n == pytest.approx(rig.eq, abs=0.01)  # wire: 0.01 N
    assert np.abs(rig.driven.plant.pose - start).max() < 1e-6  # no drop at the hand-over
    for _ in range(50):  # now the drive force acts: 0 N lets it fall
        rig.command(0x0F, 0.0)
        rig.sync()
    assert start[2] - rig.driven.plant.pose[2] > 1e-3


def test_operation_enabled_in_another_mode_keeps_the_brake(rig_factory: Any) -> None:
    rig = rig_factory()
    rig.nmt(0x01)
    rig.sync()
    for cw in (0x06, 0x07, 0x0F, 0x0F, 0x0F, 0x0F):
        rig.command(cw, rig.eq * 2, mode=8)  # CSP: not a force mode
        rig.sync()
    assert rig.node.drive_states() == (S.OPERATION_ENABLED,) * 6
    assert rig.node.brake_engaged() == (True,) * 6
    assert np.array_equal(rig.driven.drives.force_n, np.zeros(6))
    for _ in range(3):  # back to CST: released after the release time
        rig.command(0x0F, rig.eq, mode=10)
        rig.sync()
    assert rig.node.brake_engaged() == (False,) * 6


# --- quick stop -------------------------------------------------------------------------------
def test_quick_stop_from_motion_ends_disabled_at_rest_and_braked(rig_factory: Any) -> None:
    decel = 2.0
    rig = rig_factory(twist=[0.0, 0.0, 0.1, 0.0, 0.0, 0.0], auto_enable=True)
    rig.driven.drives.force_n = rig.eq.copy()
    rig.command(0x0F, rig.eq)
    rig.sync()
    rates = [rig.driven.plant.leg_velocities]
    assert np.abs(rates[0]).min() > 0.05  # moving
    rig.command(0x02, rig.eq)
    states = []
    for _ in range(100):
        rig.sync()
        states.append(rig.node.drive_states()[0])
        rig.command(0x02, rig.eq)
        rates.append(rig.driven.plant.leg_velocities)
    assert states[0] is S.QUICK_STOP_ACTIVE
    assert states[-1] is S.SWITCH_ON_DISABLED
    assert rig.node.drive_states() == (S.SWITCH_ON_DISABLED,) * 6
    assert rig.node.brake_engaged() == (True,) * 6
    assert np.abs(rig.driven.plant.leg_velocities).max() < 1e-3
    dv = np.abs(np.diff(np.array(rates), axis=0))
    assert dv.max() <= decel * PERIOD_S * (1 + 1e-3)
    assert rig.node.emcy_sent == []  # a commanded quick stop is no emergency


# --- watchdogs --------------------------------------------------------------------------------
def test_command_timeout_faults_with_an_emcy(rig_factory: Any) -> None:
    rig = rig_factory()
    rig.enable(rig.eq)  # SYNC 3: operation enabled
    rig.command(0x0F, rig.eq)
    rig.sync()  # 4
    statuses, found = [], []
    for _ in range(3):  # SYNC 5, 6, 7 without commands
        frames = rig.sync()
        statuses.append(rig.statuses(frames)[0])
        found += emcys(frames)
    assert statuses == [0x37 | 0x80, 0x37 | 0x80, statusword(S.FAULT_REACTION_ACTIVE, warning=True)]
    assert [f.leg for f in found] == list(LEGS)
    e = found[0]
    assert e["error_code"] == 0x8250 and e["error_register"] == 0x11 and e["reason"] == 1
    assert e["cycle_counter"] == 7 and e["drive_status"] == 0x9F
    assert rig.node.emcy_sent == [(7, leg, 0x8250) for leg in LEGS]
    rig.sync()  # the legs were at rest: the fault reaction ends at once
    assert rig.node.drive_states() == (S.FAULT,) * 6
    assert rig.node.brake_engaged() == (True,) * 6


def test_command_timeout_can_be_a_quick_stop(rig_factory: Any) -> None:
    rig = rig_factory(abort_connection="quick_stop", command_timeout_periods=1)
    rig.enable(rig.eq)
    frames = rig.sync()
    assert rig.node.drive_states() == (S.QUICK_STOP_ACTIVE,) * 6
    assert {int(f["error_code"]) for f in emcys(frames)} == {0x8250}
    rig.sync()
    assert rig.node.drive_states() == (S.SWITCH_ON_DISABLED,) * 6


def test_commands_keep_the_watchdog_quiet(rig_factory: Any) -> None:
    rig = rig_factory()
    rig.enable(rig.eq)
    for k in range(20):
        if k % 3 != 2:  # two misses in a row at most
            rig.command(0x0F, rig.eq)
        rig.sync()
    assert rig.node.drive_states() == (S.OPERATION_ENABLED,) * 6
    assert rig.node.emcy_sent == []


def test_a_sync_gap_is_integrated_period_by_period(rig_factory: Any) -> None:
    rig = rig_factory()
    rig.enable(rig.eq)  # SYNC 0..3
    rig.command(0x0F, rig.eq)
    rig.sync()  # 4
    rig.command(0x0F, rig.eq)
    rig.sync(6)  # SYNC 5 lost: one missing period is tolerated
    assert rig.node.drive_states() == (S.OPERATION_ENABLED,) * 6
    assert rig.node.period == 7
    rig.command(0x0F, rig.eq)
    frames = rig.sync(9)  # SYNC 7 and 8 lost: the drive trips at period 8
    assert rig.node.period == 10
    assert rig.node.emcy_sent == [(8, leg, 0x8100) for leg in LEGS]
    e = emcys(frames)[0]
    assert e["reason"] == 2 and e["cycle_counter"] == 8 and e["error_register"] == 0x11
    assert rig.node.drive_states() == (S.FAULT,) * 6  # at rest: reaction done in period 8
    assert rig.driven.plant.time_s == pytest.approx(10 * PERIOD_S)


def test_a_sync_gap_across_the_counter_wrap_is_integrated_too(rig_factory: Any) -> None:
    """The SYNC counter runs 1..240 (CiA 301): the drives count its wraps. One SYNC lost at the
    wrap is one missing period; two lost across the next wrap trip the SYNC watchdog."""
    rig = rig_factory()
    rig.enable(rig.eq)  # SYNC 0..3
    for _ in range(4, 240):  # up to SYNC 239 (counter 240)
        rig.command(0x0F, rig.eq)
        rig.sync()
    rig.command(0x0F, rig.eq)
    rig.sync(241)  # SYNC 240 (counter 1) lost: counter 2 is cycle 241, not an old SYNC
    assert (rig.node.cycle, rig.node.period) == (241, 242)
    assert rig.node.drive_states() == (S.OPERATION_ENABLED,) * 6
    for _ in range(242, 479):  # up to SYNC 478 (counter 239)
        rig.command(0x0F, rig.eq)
        rig.sync()
    assert rig.node.emcy_sent == []
    rig.command(0x0F, rig.eq)
    frames = rig.sync(481)  # SYNC 479 (counter 240) and 480 (counter 1) lost: trip at 480
    assert (rig.node.cycle, rig.node.period) == (481, 482)
    assert rig.node.emcy_sent == [(480, leg, 0x8100) for leg in LEGS]
    assert all(e["cycle_counter"] == 480 % 256 for e in emcys(frames))
    assert rig.driven.plant.time_s == pytest.approx(482 * PERIOD_S)


def test_idle_periods_advance_the_plant_and_trip_the_sync_watchdog(rig_factory: Any) -> None:
    rig = rig_factory(heartbeat_due=lambda leg, cycle: cycle % 5 == 0 and leg == 1)
    rig.enable(rig.eq)  # up to SYNC 3
    rig.command(0x0F, rig.eq)
    rig.sync()  # 4
    rig.node.idle_period()  # period 5: heartbeat due, no feedback
    frames = rig.received()
    assert [f.name for f in frames] == ["HEARTBEAT_1"]
    rig.node.idle_period()  # period 6: second missing SYNC -> fault
    frames = rig.received()
    assert [f.name for f in frames] == [f"EMCY_{leg}" for leg in LEGS]
    assert all(f["cycle_counter"] == 6 and f["error_code"] == 0x8100 for f in frames)
    assert rig.driven.plant.time_s == pytest.approx(7 * PERIOD_S)
    assert rig.statuses(rig.sync(7)) == [statusword(S.FAULT, warning=True)] * 6


def test_leaving_the_stroke_faults(rig_factory: Any, params: PlatformParams) -> None:
    rig = rig_factory()
    rig.enable(rig.eq)
    low = np.array(params.home_pose)
    low[2] -= 0.42  # every leg about 2.906 m long, stroke_min_m = 2.9
    rig.driven.plant.set_state(low)
    assert rig.driven.plant.leg_lengths.min() - params.stroke_min_m < 0.01
    eq = rig.driven.plant.equilibrium_forces()
    found: list[Decoded] = []
    for _ in range(200):  # push down until a leg is shorter than stroke_min_m
        rig.command(0x0F, eq - 3000.0)
        found += emcys(rig.sync())
        if found:
            break
    assert found and all(f["error_code"] == 0x8612 and f["reason"] == 4 for f in found)
    assert rig.driven.plant.leg_lengths.min() < params.stroke_min_m
    assert S.FAULT_REACTION_ACTIVE in rig.node.drive_states()


# --- fault reset ------------------------------------------------------------------------------
def test_fault_reset_needs_a_rising_edge_and_sends_an_error_reset(rig_factory: Any) -> None:
    rig = rig_factory()
    rig.enable(rig.eq)
    rig.node.inject_drive_fault(2, EmcyCode.OVER_CURRENT)
    rig.received()
    others = (1, 3, 4, 5, 6)
    for _ in range(2):
        rig.command(0x0F, rig.eq, legs=others)
        rig.command(0x0F, legs=(2,))
        rig.sync()
    assert rig.node.drive_states()[1] is S.FAULT
    rig.command(0x0F, rig.eq, legs=others)
    rig.command(0x80, legs=(2,))
    frames = rig.sync()
    assert rig.node.drive_states()[1] is S.SWITCH_ON_DISABLED
    reset = emcys(frames)
    assert [(f.leg, f["error_code"], f["error_register"]) for f in reset] == [(2, 0, 0)]
    assert reset[0]["alive_counter"] == 1  # the drive's second EMCY


def test_fault_reset_held_high_does_nothing(rig_factory: Any) -> None:
    rig = rig_factory()
    rig.nmt(0x01)
    rig.command(0x80, legs=(3,))
    rig.sync()  # bit 7 high in switch on disabled: an edge, but no fault to reset
    rig.node.inject_drive_fault(3, EmcyCode.OVER_CURRENT)
    rig.sync()  # fault reaction complete
    rig.command(0x80, legs=(3,))
    rig.sync()
    assert rig.node.drive_states()[2] is S.FAULT  # bit 7 was already high: no edge
    rig.command(0x00, legs=(3,))
    rig.sync()
    rig.command(0x80, legs=(3,))
    rig.sync()
    assert rig.node.drive_states()[2] is S.SWITCH_ON_DISABLED


# --- fault injection hooks ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("code", "register"),
    [(EmcyCode.OVER_CURRENT, 0x03), (EmcyCode.DRIVE_TEMPERATURE, 0x09), (EmcyCode.SENSOR, 0x81)],
)
def test_an_injected_fault_sends_its_emcy(rig_factory: Any, code: EmcyCode, register: int) -> None:
    rig = rig_factory()
    rig.enable(rig.eq)
    rig.node.inject_drive_fault(4, code)
    (e,) = rig.received()
    assert (e.name, e["error_code"], e["error_register"], e["reason"]) == (
        "EMCY_4",
        int(code),
        register,
        3,
    )
    assert rig.node.drive_states()[3] is S.FAULT_REACTION_ACTIVE
    rig.command(0x0F, rig.eq)
    assert rig.statuses(rig.sync())[3] == statusword(S.FAULT_REACTION_ACTIVE)  # seen once
    rig.command(0x0F, rig.eq)
    assert rig.statuses(rig.sync())[3] == statusword(S.FAULT)
    assert rig.node.brake_engaged()[3]


def test_on_cycle_runs_before_the_commands(rig_factory: Any) -> None:
    seen: list[tuple[int, tuple[State, ...]]] = []

    def on_cycle(cycle: int, node: EmulatorNode) -> None:
        seen.append((cycle, node.drive_states()))
        if cycle == 2:
            node.inject_drive_fault(1, EmcyCode.DRIVE_TEMPERATURE)

    rig = rig_factory(on_cycle=on_cycle)
    rig.nmt(0x01)
    rig.sync()
    rig.command(0x06)
    rig.sync()
    rig.command(0x07)
    frames = rig.sync()
    assert seen[1] == (1, (S.SWITCH_ON_DISABLED,) * 6)  # the 0x06 not processed yet
    assert rig.statuses(frames)[0] == statusword(S.FAULT_REACTION_ACTIVE)
    assert rig.statuses(frames)[1] == statusword(S.SWITCHED_ON)
    assert rig.node.emcy_sent == [(2, 1, 0x4310)]


def test_feedback_filter_transforms_what_is_sent(rig_factory: Any) -> None:
    def stuck(cycle: int, pos: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = pos.copy()
        pos[0] = 3.5
        return pos, vel + 0.01

    rig = rig_factory(feedback_filter=stuck)
    frames = rig.sync()
    fb = {f.leg: f for f in frames}
    truth = rig.driven.plant.leg_lengths
    assert fb[1]["position_m"] == pytest.approx(3.5)
    assert fb[2]["position_m"] == pytest.approx(truth[1], abs=1e-6)
    assert fb[2]["velocity_m_s"] == pytest.approx(0.01, abs=1e-5)


def test_a_killed_node_is_silent(rig_factory: Any) -> None:
    rig = rig_factory()
    rig.nmt(0x01)
    rig.sync()
    rig.node.kill()
    rig.command(0x06)
    assert rig.sync() == []
    rig.node.idle_period()
    rig.node.inject_drive_fault(1, EmcyCode.OVER_CURRENT)
    assert rig.received() == []
    assert rig.node.cycle == 0


@pytest.mark.parametrize("node_id", [0, 4])
def test_nmt_stop_disables_and_silences_the_node(rig_factory: Any, node_id: int) -> None:
    rig = rig_factory()
    rig.enable(rig.eq)
    rig.command(0x0F, rig.eq)
    frames = rig.nmt(0x02, node_id)
    assert [(f.name, f["state"]) for f in frames] == [(f"HEARTBEAT_{i}", 4) for i in LEGS]
    assert rig.node.stopped
    assert rig.node.drive_states() == (S.SWITCH_ON_DISABLED,) * 6
    assert rig.node.brake_engaged() == (True,) * 6
    assert rig.sync() == []
    assert rig.node.rejections_other["stopped"] == 1


def test_nmt_stop_for_another_node_is_ignored(rig_factory: Any) -> None:
    rig = rig_factory()
    rig.nmt(0x02, 9)
    assert not rig.node.stopped


def test_frames_not_subscribed_are_counted_by_reason(rig_factory: Any) -> None:
    rig = rig_factory()
    rig.node.handle(
        rig.protocol.encode_feedback(1, position_m=3.0, velocity_m_s=0.0, status=0, counter=0)
    )
    rig.node.handle(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
    assert rig.node.rejections_other == {"not_subscribed": 2}
    rig.node.handle(can.Message(arbitration_id=0x080, data=b"\x00", is_extended_id=False))
    assert sum(rig.node.decoder.rejections.values()) == 1  # SYNC of the wrong length


# --- determinism --------------------------------------------------------------------------------
def test_scripted_runs_are_bit_identical(rig_factory: Any) -> None:
    modes: set[LegMode] = set()

    def run() -> list[tuple[int, bytes]]:
        rig = rig_factory(twist=[0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
        rig.nmt(0x01)
        rig.sync()
        for k in range(60):
            cw = 0x06 if k == 0 else 0x07 if k == 1 else 0x02 if k == 30 else 0x0F
            if k != 40:
                rig.command(cw, rig.eq + 10.0 * k)
            rig.sync()
            modes.update(rig.driven.constraints.modes())
        return rig.raw

    a, b = run(), run()
    assert a == b and len(a) > 300
    assert modes == set(LegMode)  # the script crossed braked, free and ramp periods
