"""``hil replay``: read a recorded run back; replay the drives' side against a controller;
export to / import from the log formats python-can reads and writes.

* :func:`read_log` reads an MCAP log written by :class:`~hil.logs.record.McapRecorder` and verifies
  all of it (:mod:`hil.logs.log_verify`: every record's opcode and length, every CRC, the indexes,
  the statistics, log times and sequence numbers per channel): the metadata records and every
  raw frame of the ``/can/<bus>/frames`` channels, in file order. A damaged file is read up to
  its first damage; :attr:`LogContents.error` then says where (byte offset, region), what was
  read there and how many frames before it. A crash loses at most the open chunk.
* :func:`replay_against_controller` is the firmware regression check: a fresh controller node,
  built from the run's configuration in the log's ``run`` metadata (optionally changed), gets
  the logged frames of the drives (every message whose DBC senders are all ``DRIVE_<i>``
  nodes: NMT answers/heartbeats, feedback) in lock-step, its SYNCs driven from the logged
  SYNC frames; every command frame it produces (COMMAND_i / UNIT_i) is compared with the
  logged one of the same cycle and leg. The controller's own frames reach its co-hosted units
  through a loopback, as on the bus with ``receive_own_messages``; the logged controller
  frames are only compared, never fed.
* :func:`export_log` writes the raw frames with python-can's ``can.Logger`` (``.log`` candump
  -L, ``.asc``, ``.blf``, ``.csv``, ...); :func:`import_log` reads any ``can.LogReader`` format
  into an MCAP with raw and decoded channels.
"""

from __future__ import annotations

import ast
import hashlib
import mmap
import os
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from mcap.records import Metadata

from hil.errors import HilError, LogDamagedError
from hil.logs.log_verify import LogDamage, VerifyingReader
from hil.logs.record import McapRecorder
from hil.protocol.codec import COMMAND, NMT, SYNC, SYNC_FD, UNIT, Decoded, Protocol
from hil.protocol.sync import CycleUnwrapper

FRAMES_TOPIC_SUFFIX = "/frames"
DEFAULT_BUS = "log"
FORMATS_WITHOUT_FD = (".csv",)
"""python-can's CSV has no FD/BRS columns: on import, a frame whose identifier and length match
a DBC message takes the DBC's FD and BRS flags (any other frame stays classical)."""


class DbcMismatchError(HilError):
    """The log was recorded with another DBC than the current one."""


@dataclass(frozen=True)
class ReadError:
    """Where reading a damaged log stopped, and what it read there
    (:class:`hil.logs.log_verify.LogDamage`)."""

    path: Path
    offset: int  # bytes: where the damage was read (the start of the record holding it)
    size: int  # bytes in the file
    frames: int  # raw frames read and verified before the damage (those of whole chunks)
    region: str
    detail: str
    not_mcap: bool = False  # the file is not an MCAP file at all (empty, another format)

    def __str__(self) -> str:
        if self.not_mcap:
            return (
                f"log '{self.path}' is not an MCAP file ({self.detail}); a python-can log "
                "(.log .asc .blf .csv) is converted with --import OUT.mcap"
            )
        return (
            f"log '{self.path}' is damaged at byte {self.offset} of {self.size}, in "
            f"{self.region}: {self.detail}; {self.frames} frames read and verified before it"
        )


@dataclass
class LogContents:
    """What a log holds: metadata by record name, raw frames by bus in file order.

    ``error``: the log is damaged, and ``frames`` are those before the damage (whole chunks,
    in file order); ``warnings``: harmless findings (bytes after the end of the MCAP file)."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    frames: list[tuple[str, can.Message]] = field(default_factory=list)  # (bus, frame)
    error: ReadError | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def run(self) -> dict[str, str]:
        return self.metadata.get("run", {})


def message_from_record(record: Mapping[str, Any]) -> can.Message:
    """A ``can.Message`` from a ``/can/<bus>/frames`` record
    (:func:`hil.logs.record.frame_record`)."""
    return can.Message(
        timestamp=float(record["timestamp"]),
        arbitration_id=int(record["id"]),
        is_extended_id=bool(record["extended"]),
        is_fd=bool(record["fd"]),
        bitrate_switch=bool(record["brs"]),
        is_error_frame=bool(record["error"]),
        is_remote_frame=bool(record["remote"]),
        dlc=int(record["dlc"]),
        data=bytes.fromhex(record["data"]),
    )


def _frame_bus(topic: str) -> str | None:
    """The bus of a ``/can/<bus>/frames`` topic, else None."""
    if topic.startswith("/can/") and topic.endswith(FRAMES_TOPIC_SUFFIX):
        return topic[len("/can/") : -len(FRAMES_TOPIC_SUFFIX)]
    return None


def read_log(path: str | Path) -> LogContents:
    """Read an MCAP log and verify it (:mod:`hil.logs.log_verify`): every record, CRC, index and
    statistic. A damaged log is read up to its first damage: ``error`` says where and what,
    ``frames`` holds the frames of the whole chunks before it."""
    import json

    path = Path(path)
    contents = LogContents(path)
    try:
        raw = open(path, "rb")  # noqa: SIM115 - closed below
        size = os.fstat(raw.fileno()).st_size
    except OSError as exc:
        raise HilError(f"log '{path}': cannot be read ({exc.strerror})") from exc
    with raw, mmap.mmap(raw.fileno(), 0, access=mmap.ACCESS_READ) if size else _Empty() as data:
        reader = VerifyingReader(data)  # type: ignore[arg-type]
        buses: dict[int, str | None] = {}
        try:
            for item in reader.read():
                if isinstance(item, Metadata):
                    contents.metadata[item.name] = dict(item.metadata)
                    continue
                frames = []
                for channel, message in item.messages:
                    bus = buses.get(channel.id, "")
                    if bus == "":
                        bus = buses[channel.id] = _frame_bus(channel.topic)
                    if bus is None:
                        continue
                    try:
                        msg = message_from_record(json.loads(message.data))
                    except (ValueError, KeyError, TypeError) as exc:
                        raise LogDamage(
                            item.offset,
                            item.region,
                            f"message {message.sequence} on '{channel.topic}' is not a frame "
                            f"record ({type(exc).__name__}: {exc})",
                        ) from None
                    frames.append((bus, msg))
                contents.frames.extend(frames)
        except LogDamage as damage:
            contents.error = ReadError(
                path, damage.offset, size, len(contents.frames), damage.region, damage.detail,
                damage.not_mcap,
            )  # fmt: skip
        contents.warnings = [f"warning: log '{path}': {w}" for w in reader.warnings]
    return contents


class _Empty(bytes):
    """An empty file's contents (mmap cannot map 0 bytes), as a context manager."""

    def __enter__(self) -> bytes:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


# --- DBC version -----------------------------------------------------------------------------
def dbc_sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def current_dbc_sha256(protocol: Protocol) -> str:
    return dbc_sha256(Path(protocol.source).read_text(encoding="utf-8"))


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


# --- export / import -------------------------------------------------------------------------
def export_log(frames: Iterable[tuple[str, can.Message]], out: str | Path) -> int:
    """Write raw frames with ``can.Logger`` (format from the suffix); returns the count."""
    count = 0
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with can.Logger(str(out)) as logger:  # type: ignore[abstract]
        for bus, msg in frames:
            msg.channel = bus
            logger.on_message_received(msg)
            count += 1
    return count


def import_log(
    source: str | Path,
    out: str | Path,
    *,
    protocol: Protocol | None = None,
    bus_name: str | None = None,
) -> int:
    """Read any ``can.LogReader`` format into an MCAP with raw and decoded channels (bus name:
    ``bus_name``, else the frame's channel as the format gives it, else ``log``); returns the
    number of frames. A source that python-can cannot read to its end, or a BLF file whose
    size is not the one its header gives, raises :class:`~hil.errors.LogDamagedError` naming
    the frames read (they are in ``out``). (The text formats carry no check of their own: a
    file cut at the end of a line reads as a shorter log.)"""
    protocol = protocol or Protocol.load()
    decoder = protocol.decoder()
    units = {lay.name: {s.name: s.unit for s in lay.signals} for lay in protocol.messages}
    dbc_text = Path(protocol.source).read_text(encoding="utf-8")
    count = 0
    suffix = Path(source).suffix.lower()
    infer_fd = suffix in FORMATS_WITHOUT_FD
    # ASC stores times relative to a start given to the millisecond: absolute ones from it
    options: dict[str, Any] = {"relative_timestamp": False} if suffix == ".asc" else {}
    reader = can.LogReader(str(source), **options)  # before the output: an unknown format
    with (
        reader,
        McapRecorder(
            out,
            metadata={"imported_from": str(source), "dbc_sha256": dbc_sha256(dbc_text)},
            dbc_text=dbc_text,
        ) as recorder,
    ):
        for msg in _frames_of(reader, source, out):
            if infer_fd:
                layout = None if msg.is_extended_id else protocol.by_id(msg.arbitration_id)
                if layout is not None and len(msg.data) == layout.length:
                    msg.is_fd, msg.bitrate_switch = layout.is_fd, layout.bitrate_switch
            bus = bus_name or (str(msg.channel) if msg.channel is not None else DEFAULT_BUS)
            recorder.record_frame(bus, msg)
            result = decoder.decode(msg)
            if isinstance(result, Decoded):
                recorder.record_signals(
                    f"/can/{bus}/{result.name}",
                    msg.timestamp,
                    {k: float(v) for k, v in result.values.items()},
                    units.get(result.name),
                )
            count += 1
    declared = getattr(reader, "file_size", 0) if suffix == ".blf" else 0
    if declared and declared != os.path.getsize(source):
        raise LogDamagedError(
            f"log '{source}' is damaged: its BLF header gives {declared} bytes, the file has "
            f"{os.path.getsize(source)} (truncated, or bytes added); the {count} frames read "
            f"were imported into '{out}'"
        )
    return count


def _frames_of(
    reader: Iterable[can.Message], source: str | Path, out: str | Path
) -> Iterator[can.Message]:
    """The frames of a ``can.LogReader``; what its parser raises (each format's own errors:
    ValueError, UnicodeDecodeError, zlib.error, struct.error, ...) as a damaged log."""
    frames = iter(reader)
    count = 0
    while True:
        try:
            msg = next(frames)
        except StopIteration:
            return
        except Exception as exc:  # a third-party parser: any error of it is damage
            what = " ".join(f"{type(exc).__name__}: {exc}".split())
            raise LogDamagedError(
                f"log '{source}' is damaged after frame {count} (python-can's reader of its "
                f"format: {what}); the {count} frames before it were imported into '{out}'"
            ) from exc
        count += 1
        yield msg


# --- onto a bus ------------------------------------------------------------------------------
def select_frames(
    frames: Iterable[tuple[str, can.Message]],
    protocol: Protocol,
    *,
    senders: Iterable[str] | None = None,
    messages: Iterable[str] | None = None,
) -> list[tuple[str, can.Message]]:
    """The frames of the DBC messages sent by one of ``senders`` (DBC node names, e.g.
    ``DRIVE_1``) and named in ``messages``; None: no filter of that kind. Frames of no DBC
    message pass only when neither filter is given. An unknown name is refused."""
    layouts = list(protocol.messages)
    nodes = {s for lay in layouts for s in lay.senders}
    names = {lay.name for lay in layouts}
    keep: set[int] | None = None
    if senders is not None:
        wanted = set(senders)
        if unknown := sorted(wanted - nodes):
            known = ", ".join(sorted(nodes))
            raise HilError(f"--only-senders: no DBC node {', '.join(unknown)} (nodes: {known})")
        keep = {lay.frame_id for lay in layouts if wanted & set(lay.senders)}
    if messages is not None:
        wanted = set(messages)
        if unknown := sorted(wanted - names):
            raise HilError(f"--only-messages: no DBC message {', '.join(unknown)}")
        ids = {lay.frame_id for lay in layouts if lay.name in wanted}
        keep = ids if keep is None else keep & ids
    frames = list(frames)
    if keep is None:
        return frames
    return [(bus, m) for bus, m in frames if not m.is_extended_id and m.arbitration_id in keep]


def replay_onto_bus(
    frames: Iterable[tuple[str, can.Message]],
    bus: can.BusABC,
    *,
    speed: float | None = 1.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> int:
    """Send the frames on ``bus`` in log order with their logged timing: frame i goes out at
    ``start + (t_i - t_0) / speed`` (``speed`` None: as fast as possible). Error frames are
    not sent (a node cannot send one). Returns the number of frames sent."""
    count = 0
    t0: float | None = None
    start = clock()
    for _bus, logged in frames:
        if logged.is_error_frame:
            continue
        if speed is not None:
            if t0 is None:
                t0 = logged.timestamp
            wait = start + (logged.timestamp - t0) / speed - clock()
            if wait > 0:
                sleep(wait)
        msg = can.Message(
            arbitration_id=logged.arbitration_id,
            is_extended_id=logged.is_extended_id,
            is_fd=logged.is_fd,
            bitrate_switch=logged.bitrate_switch,
            is_remote_frame=logged.is_remote_frame,
            is_error_frame=logged.is_error_frame,
            dlc=logged.dlc,
            data=logged.data,
        )
        bus.send(msg)
        count += 1
    return count
