"""``hil replay``: replay the drives' side of a recorded run against a controller, or the
logged frames onto a bus.

* :func:`replay_against_controller` is the firmware regression check: a fresh controller node,
  built from the run's configuration in the log's ``run`` metadata (optionally changed), gets
  the logged frames of the drives (every message whose DBC senders are all ``DRIVE_<i>``
  nodes: NMT answers/heartbeats, feedback) in lock-step, its SYNCs driven from the logged
  SYNC frames; every command frame it produces (COMMAND_i / UNIT_i) is compared with the
  logged one of the same cycle and leg. The controller's own frames reach its co-hosted units
  through a loopback, as on the bus with ``receive_own_messages``; the logged controller
  frames are only compared, never fed.

Reading a log is :mod:`hil.logs.log_read` (:func:`read_log`), exporting and importing
python-can's formats :mod:`hil.logs.log_formats`, sending logged frames onto a bus
:mod:`hil.logs.onto_bus`; their names are importable from here too.
"""

from __future__ import annotations

import ast
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import can

from hil.errors import HilError
from hil.logs.log_formats import DEFAULT_BUS, FORMATS_WITHOUT_FD, export_log, import_log
from hil.logs.log_read import (
    FRAMES_TOPIC_SUFFIX,
    LogContents,
    ReadError,
    current_dbc_sha256,
    dbc_sha256,
    message_from_record,
    read_log,
)
from hil.logs.onto_bus import replay_onto_bus, select_frames
from hil.protocol.codec import COMMAND, NMT, SYNC, SYNC_FD, UNIT, Protocol
from hil.protocol.sync import CycleUnwrapper

__all__ = [  # the names of the module before it was split, importable from here
    "DEFAULT_BUS",
    "FORMATS_WITHOUT_FD",
    "FRAMES_TOPIC_SUFFIX",
    "DbcMismatchError",
    "LogContents",
    "ReadError",
    "check_dbc",
    "current_dbc_sha256",
    "dbc_sha256",
    "drive_frame_ids",
    "export_log",
    "import_log",
    "loop_config_from_log",
    "message_from_record",
    "read_log",
    "replay_against_controller",
    "replay_onto_bus",
    "select_frames",
]


class DbcMismatchError(HilError):
    """The log was recorded with another DBC than the current one."""


# --- DBC version -----------------------------------------------------------------------------
def check_dbc(contents: LogContents, protocol: Protocol, *, accept_mismatch: bool) -> str | None:
    """Refuse a log recorded with another DBC (its hash from the ``run`` metadata, else from
    the ``dbc`` text); returns a warning when ``accept_mismatch`` let it through."""
    logged = contents.run.get("dbc_sha256")
    if logged is None and "text" in contents.metadata.get("dbc", {}):
        logged = dbc_sha256(contents.metadata["dbc"]["text"])
    current = current_dbc_sha256(protocol)
    if logged == current:
        return None
    what = (
        f"log '{contents.path}' was recorded with DBC sha256 {logged or '(none in the log)'}, "
        f"the current DBC {protocol.source} has sha256 {current}"
    )
    if not accept_mismatch:
        raise DbcMismatchError(f"{what}; refusing it (--accept-dbc-mismatch to go on anyway)")
    return f"warning: {what}; going on (--accept-dbc-mismatch)"


# --- replay against the controller -----------------------------------------------------------
@dataclass(frozen=True)
class Difference:
    cycle: int  # SYNC cycle (the trajectory step is the cycle minus the activation cycle)
    leg: int
    message: str
    logged: dict[str, float] | None  # None: no such frame in the log
    new: dict[str, float] | None  # None: the controller did not send it
    when: str = ""  # the replayed controller's phase then: "enable", "step 12", "stop: ramp"

    def __str__(self) -> str:
        where = f"cycle {self.cycle}" + (f" ({self.when})" if self.when else "")
        where += f" leg {self.leg} {self.message}"
        if self.logged is None:
            return f"{where}: not in the log, new {_brief(self.new)}"
        if self.new is None:
            return f"{where}: logged {_brief(self.logged)}, not sent by the controller"
        changed = [k for k in self.logged if self.logged[k] != self.new.get(k)]
        parts = [f"{k}: logged {self.logged[k]!r}, new {self.new.get(k)!r}" for k in changed]
        return f"{where}: " + ("; ".join(parts) if parts else "payload differs (same values)")


def _brief(values: Mapping[str, float] | None) -> str:
    if values is None:
        return "?"
    controlword = values.get("controlword")
    cw = "?" if controlword is None else f"0x{int(controlword):02X}"
    return f"force_n={values.get('force_n')!r} controlword={cw}"


@dataclass
class ReplayReport:
    cycles: int  # SYNC cycles replayed and compared (enable handshake, trajectory, stop)
    compared: int
    differences: list[Difference]
    frames_fed: int
    network_ready: bool
    controller: str
    controller_config: dict[str, object]
    logged_commands: int = 0  # command frames in the log, of the cycles compared
    active_cycle: int | None = None  # the replayed controller went ACTIVE here
    finished_cycle: int | None = None  # ... and finished (stop complete) here
    phase: str = ""  # its phase at the end
    lifecycle: list[dict[str, object]] = field(default_factory=list)  # its transitions
    problems: list[str] = field(default_factory=list)  # run-level mismatches (end of run, NMT)

    @property
    def steps(self) -> int:
        """Trajectory steps among the cycles replayed."""
        if self.active_cycle is None:
            return 0
        end = self.cycles if self.finished_cycle is None else self.finished_cycle + 1
        stop = next((int(t["cycle"]) for t in self.lifecycle if t["from"] == "active"), end)  # type: ignore[call-overload]
        return max(0, stop - self.active_cycle)

    def lifecycle_text(self) -> str:
        if not self.lifecycle:
            return "controller lifecycle: no transition (never activated)"
        return "controller lifecycle: " + "; ".join(
            f"cycle {t['cycle']} {t['from']} -> {t['to']} ({t['reason']})" for t in self.lifecycle
        )

    def summary(self) -> str:
        active = "never active" if self.active_cycle is None else (
            f"{self.steps} trajectory steps from cycle {self.active_cycle}"
        )  # fmt: skip
        problems = f", {len(self.problems)} problems" if self.problems else ""
        return (
            f"replayed {self.cycles} cycles ({active}, ends {self.phase}) against controller "
            f"{self.controller} {self.controller_config}: {self.frames_fed} drive frames fed, "
            f"{self.compared} command frames compared, {len(self.differences)} differences"
            f"{problems}"
        )


class _LoopbackBus(can.BusABC):
    """The replayed controller's bus: what it sends is kept and looped back to it."""

    def __init__(self, on_send: Callable[[can.Message], None]) -> None:
        super().__init__(channel="replay")
        self._on_send = on_send

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._on_send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


def drive_frame_ids(protocol: Protocol) -> frozenset[int]:
    """Identifiers of the messages sent by the drives (every DBC sender a DRIVE_<i> node):
    feedback (with the statusword the enable handshake and the stop follow), heartbeats, EMCY."""
    return frozenset(
        lay.frame_id
        for lay in protocol.messages
        if lay.senders and all(s.startswith("DRIVE_") for s in lay.senders)
    )


def _literal(contents: LogContents, key: str) -> Any:
    text = contents.run[key]
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError) as exc:
        raise HilError(f"log '{contents.path}': {key} {text!r} unreadable") from exc


def loop_config_from_log(
    contents: LogContents, overrides: Mapping[str, object] | None = None
) -> Any:
    """The :class:`~hil.runs.lockstep.LoopConfig` of the logged run (controller config changed by
    ``overrides``). The run's [monitor] and [safe_stop] tables and ``stop_at_end`` are taken
    from the ``run`` metadata when it holds them (keys ``monitor``, ``safe_stop``,
    ``stop_at_end``), else the defaults."""
    from hil.runs.lockstep import LoopConfig

    run = contents.run
    missing = [k for k in ("controller", "controller_config", "profile", "rate_hz", "duration_s")
               if k not in run]  # fmt: skip
    if missing:
        raise HilError(f"log '{contents.path}': run metadata lacks {', '.join(missing)}")
    if run.get("trajectory", "paper") != "paper":
        raise HilError(
            f"log '{contents.path}': recorded with a custom trajectory, which the log does not "
            "hold; replay against the controller supports the paper's trajectory only"
        )
    config = _literal(contents, "controller_config")
    if not isinstance(config, dict):
        raise HilError(f"log '{contents.path}': controller_config is not a dict")
    config.update(overrides or {})
    tables: dict[str, Any] = {}
    for key in ("monitor", "safe_stop"):
        if key in run:
            value = _literal(contents, key)
            if not isinstance(value, dict):
                raise HilError(f"log '{contents.path}': {key} is not a dict")
            tables[key] = value
    if "stop_at_end" in run:
        tables["stop_at_end"] = run["stop_at_end"].strip().lower() in ("true", "1", "yes")
    params_path = run.get("params_path") or None
    return LoopConfig(
        controller=run["controller"],
        controller_config=config,
        profile=run.get("profile_arg", run["profile"]),
        rate_hz=float(run["rate_hz"]),
        duration_s=float(run["duration_s"]),
        params_path=params_path,
        blend_s=float(run.get("blend_s", "0.05")),
        **tables,
    )


def _command_values(protocol: Protocol, name: str, data: bytes) -> dict[str, float]:
    values, _ = protocol.codec(name).unpacker(bytearray(data))
    return {k: float(v) for k, v in values.items()}


def _when(controller: Any) -> str:
    """The controller's phase at its current cycle, for a difference's report."""
    from hil.node.lifecycle import Phase

    phase = controller.phase
    if phase is Phase.ACTIVE:
        return f"step {controller.step_of(controller.cycle)}"
    if phase is Phase.STOPPING:
        return f"stop: {controller.stop_phase}"
    if phase is Phase.INACTIVE:
        return "enable" if controller.lifecycle.active_cycle is None else "stopped"
    return phase.value


def replay_against_controller(
    contents: LogContents, overrides: Mapping[str, object] | None = None
) -> ReplayReport:
    """Feed the log's drive frames to a fresh controller in lock-step; compare its commands.

    The fresh controller runs the whole lifecycle from the logged drive frames: the enable
    handshake (its controlwords follow the logged statuswords), the trajectory from the
    activation cycle, the safe stop at the end of the run (ramp, quick stop, brake; also after
    a logged EMCY or a monitor trip). Every command frame of every SYNC cycle is compared, and
    at the run level (``problems``): the log's master sent its NMT stop exactly when the fresh
    controller finished (no SYNC after that, none missing), with the same payload."""
    from hil.runs.lockstep import make_controller, prepare

    cfg = loop_config_from_log(contents, overrides)
    setup = prepare(cfg)
    protocol = setup.protocol
    fd = setup.profile.fd
    command_ids = _command_ids(protocol, fd)
    nmt_id = protocol.message(NMT).frame_id
    queue: deque[can.Message] = deque()
    new: dict[tuple[int, int], bytes] = {}
    new_nmt: list[bytes] = []
    when: dict[int, str] = {}

    def on_send(msg: can.Message) -> None:
        fid = msg.arbitration_id
        leg = command_ids.get(fid)
        if leg is not None:
            new.setdefault((controller.cycle, leg), bytes(msg.data))
            when[controller.cycle] = _when(controller)
        elif fid == nmt_id:
            new_nmt.append(bytes(msg.data))
        queue.append(msg)  # receive_own_messages: co-hosted units hear each other

    controller = make_controller(setup, cfg)
    controller.bus = bus = _LoopbackBus(on_send)
    try:
        feed = _Feed(contents, controller, queue, setup, protocol, when)
        feed.run(new_nmt)
    finally:
        bus.shutdown()
    last = feed.cycle
    if contents.error is not None:
        last -= 1  # a cut log: its last cycle is incomplete, compare the ones before
    report = _report(cfg, last, protocol, fd, feed.logged, new, feed.fed, feed.ready, when)
    report.active_cycle = controller.lifecycle.active_cycle
    report.finished_cycle = feed.finished_cycle
    report.phase = controller.phase.value
    report.lifecycle = controller.transitions()
    report.problems = feed.problems
    return report


class _Feed:
    """The log, frame by frame, into the controller: drive frames queued and handled in log
    order; at each logged SYNC the previous cycle is closed (its deadline) and the controller
    sends its own SYNC of that cycle."""

    def __init__(
        self,
        contents: LogContents,
        controller: Any,
        queue: deque[can.Message],
        setup: Any,
        protocol: Protocol,
        when: dict[int, str],
    ) -> None:
        self.contents = contents
        self.controller = controller
        self.queue = queue
        self.setup = setup
        self.protocol = protocol
        self.when = when
        self.logged: dict[tuple[int, int], bytes] = {}
        self.fed = 0
        self.ready = False
        self.cycle = -1  # the last SYNC cycle sent
        self.closed = -1  # the last cycle closed (deadline)
        self.finished_cycle: int | None = None
        self.problems: list[str] = []

    def drain(self) -> None:
        while self.queue:
            self.controller.handle(self.queue.popleft())

    def close_cycle(self) -> None:
        self.drain()
        if self.cycle > self.closed:
            self.controller.on_deadline()
            self.drain()
            self.closed = self.cycle

    def _stop_expected(self) -> bool:
        """Would the log's master stop here? (The lock-step loop ends when the controller is
        finished or after ``max_cycles`` SYNCs.)"""
        return self.controller.finished or self.cycle + 1 >= self.controller.max_cycles

    def _state(self) -> str:
        c = self.controller
        stop = f", stop phase {c.stop_phase}" if c.stop_phase else ""
        return f"phase {c.phase.value}{stop}"

    def run(self, new_nmt: list[bytes]) -> None:
        from hil.node.controller_node import NMT_START, NMT_STOP

        protocol = self.protocol
        controller = self.controller
        fd = self.setup.profile.fd
        drive_ids = drive_frame_ids(protocol)
        sync_codec = protocol.codec(SYNC_FD if fd else SYNC)
        sync_id = sync_codec.layout.frame_id
        nmt_codec = protocol.codec(NMT)
        nmt_id = nmt_codec.layout.frame_id
        command_ids = _command_ids(protocol, fd)
        started = False
        stop_logged: bytes | None = None
        sync_cycles = CycleUnwrapper()
        for _bus, msg in self.contents.frames:
            fid = msg.arbitration_id
            if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                continue
            if fid in drive_ids:
                self.queue.append(msg)
                self.fed += 1
            elif fid == nmt_id:
                command = int(nmt_codec.unpacker(bytearray(msg.data))[0]["command"])
                if command == NMT_START and not started:
                    started = True  # a process master repeats it until every node answers
                    controller.start_network()
                elif command == NMT_STOP and stop_logged is None:
                    stop_logged = bytes(msg.data)
                    self.close_cycle()
                    if not self._stop_expected():
                        self.problems.append(
                            f"the log's master sent NMT stop after cycle {self.cycle}, where the "
                            f"controller is not finished ({self._state()})"
                        )
                    else:
                        sent = len(new_nmt)
                        controller.stop_network()
                        mine = new_nmt[sent:]
                        if mine != [stop_logged]:
                            self.problems.append(
                                f"NMT stop: logged {stop_logged.hex()}, the controller sent "
                                f"{', '.join(m.hex() for m in mine) or 'nothing'}"
                            )
            elif fid == sync_id:
                if stop_logged is not None:
                    self.problems.append(
                        f"the log has a SYNC after its NMT stop (cycle {self.cycle})"
                    )
                    break
                self.close_cycle()
                if self.cycle < 0 and started:
                    self.ready = controller.network_ready()
                values, bad = sync_codec.unpacker(bytearray(msg.data))
                if bad is not None:
                    self.problems.append(
                        f"a logged SYNC after cycle {self.cycle} has '{bad}' = {values[bad]} "
                        "outside its DBC range: skipped"
                    )
                    continue
                previous = self.cycle  # CiA 301's counter 1..240: unwrapped by counting wraps
                sync = sync_cycles.update(int(values["cycle_counter"]))
                if sync.stale:
                    self.problems.append(
                        f"the log has a stale SYNC (counter {int(values['cycle_counter'])}, "
                        f"cycle {sync.cycle}) after cycle {previous}: skipped"
                    )
                    continue
                cycle = sync.cycle
                if self._stop_expected() and previous >= 0:
                    why = (
                        f"finished at cycle {self.finished_cycle}"
                        if controller.finished
                        else f"reached its max_cycles {controller.max_cycles}"
                    )
                    self.problems.append(
                        f"the log goes on with SYNC cycle {cycle}: the controller {why} "
                        f"({self._state()}), its master would have sent NMT stop instead"
                    )
                    break
                controller.send_sync(cycle)
                self.cycle = cycle
                self.when.setdefault(cycle, _when(controller))
                if controller.finished and self.finished_cycle is None:
                    self.finished_cycle = cycle
            elif fid in command_ids and self.cycle >= 0:
                values, _ = protocol.codec(protocol.by_id(fid).name).unpacker(  # type: ignore[union-attr]
                    bytearray(msg.data)
                )
                counter = int(values.get("alive_counter", self.cycle % 16))
                cycle = self.cycle - ((self.cycle - counter) % 16)  # a late frame: its cycle
                self.logged.setdefault((cycle, command_ids[fid]), bytes(msg.data))
        self.close_cycle()
        if self.contents.error is not None or self.cycle < 0:
            return  # a cut log: its end is not the run's
        if stop_logged is None:
            self.problems.append(
                f"the log ends after cycle {self.cycle} without the master's NMT stop"
                + (
                    ""
                    if self._stop_expected()
                    else f"; the controller is not finished ({self._state()})"
                )
            )


def _command_ids(protocol: Protocol, fd: bool) -> dict[int, int]:
    return {
        protocol.message((UNIT if fd else COMMAND).format(leg=leg)).frame_id: leg
        for leg in protocol.legs
    }


def _report(
    cfg: Any,
    last_cycle: int,
    protocol: Protocol,
    fd: bool,
    logged: dict[tuple[int, int], bytes],
    new: dict[tuple[int, int], bytes],
    fed: int,
    ready: bool,
    when: Mapping[int, str],
) -> ReplayReport:
    differences: list[Difference] = []
    compared = 0
    pattern = UNIT if fd else COMMAND
    for key in sorted(set(logged) | set(new)):
        k, leg = key
        if k > last_cycle:
            continue  # the log goes on beyond what was replayed (cut short)
        name = pattern.format(leg=leg)
        old_data, new_data = logged.get(key), new.get(key)
        if old_data is not None and new_data is not None:
            compared += 1
            if old_data == new_data:
                continue
        differences.append(
            Difference(
                k,
                leg,
                name,
                None if old_data is None else _command_values(protocol, name, old_data),
                None if new_data is None else _command_values(protocol, name, new_data),
                when.get(k, ""),
            )
        )
    return ReplayReport(
        cycles=last_cycle + 1,
        compared=compared,
        differences=differences,
        frames_fed=fed,
        network_ready=ready,
        controller=cfg.controller,
        controller_config=dict(cfg.controller_config),
        logged_commands=sum(1 for k, _ in logged if k <= last_cycle),
    )
