"""The wire protocol built from the DBC: typed encoders and a checking decoder.

:class:`Protocol` is shared and not modified after loading: it loads ``dbc/stewart_hil.dbc``
with cantools (strict), derives a :class:`~hil.protocol.layout.MessageLayout` per message,
compiles its fast pack/unpack/CRC functions (:mod:`hil.protocol.fastpath`) and encodes
``can.Message`` objects. :class:`Decoder` holds the receiver state (last alive counter per
identifier) and the rejection counts of one receiving node; every node owns one.

:meth:`Decoder.decode` checks, in this order, and never raises for any frame:

1. unknown identifier (11-bit id not in the DBC, an extended id, or an error frame),
2. payload length equal to the DBC length (a remote frame has none), and the DLC equal to it
   (python-can's ``dlc`` is the payload length in bytes, at most 8 on a classical frame, as
   python-can's own message check has it),
3. frame format: the CAN FD flag as in the DBC, and the bit-rate-switch flag as the DBC's
   ``CANFD_BRS`` of the message (the FD profiles' data phase; never on a classical frame),
4. E2E CRC with the message's data id,
5. every signal within the DBC minimum/maximum (before the counter, so that a refused frame
   never moves the receiver's counter state),
6. alive counter (:mod:`hil.protocol.e2e`: a jump of up to ``MAX_LOST`` lost frames is
   accepted and counted, a repeat or an older value is rejected as stale, a larger jump is
   rejected and the receiver resynchronises on it).

A rejected frame is returned as :class:`Rejected`, never as data, and counted per
:class:`Reason`.
"""

from __future__ import annotations

import enum
import functools
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import can
import cantools
import cantools.database.can as cdb

from hil.errors import EncodeError, ProtocolError
from hil.protocol.contract_check import check_contract as _check_contract
from hil.protocol.e2e import MAX_LOST, STALE_WINDOW, CounterVerdict, check_counter
from hil.protocol.fastpath import (
    CrcFunction,
    Packer,
    Receiver,
    Unpacker,
    compile_crc,
    compile_framer,
    compile_packer,
    compile_receiver,
    compile_unpacker,
)
from hil.protocol.layout import COUNTER_SIGNAL, MessageLayout, Number, message_layout
from hil.protocol.names import (  # the message names, re-exported: the codec's public names
    COMMAND,
    EMCY,
    EXCHANGE,
    FEEDBACK,
    FEEDBACK_FD,
    HEARTBEAT,
    SYNC,
    SYNC_FD,
    UNIT,
    default_dbc_path,
)
from hil.protocol.names import DBC_NAME as DBC_NAME
from hil.protocol.names import NMT as NMT
from hil.protocol.names import UNIT_HEARTBEAT as UNIT_HEARTBEAT
from hil.protocol.sync import sync_counter

# Argument order of each typed encoder, by signal name: the DBC may order its signals freely.
_SYNC_ARGS = (COUNTER_SIGNAL, "cycle_counter")
_TYPED_ARGS: dict[str, tuple[str, ...]] = {
    SYNC: _SYNC_ARGS,
    SYNC_FD: _SYNC_ARGS,
    FEEDBACK: (COUNTER_SIGNAL, "status", "position_m", "velocity_m_s"),
    FEEDBACK_FD: (COUNTER_SIGNAL, "status", "position_m", "velocity_m_s"),
    COMMAND: (COUNTER_SIGNAL, "mode", "controlword", "force_n"),
    EXCHANGE: (COUNTER_SIGNAL, "c_dq", "c_dq_rate"),
    UNIT: (COUNTER_SIGNAL, "mode", "controlword", "force_n", "c_dq", "c_dq_rate"),
    HEARTBEAT: ("state",),
    EMCY: (
        COUNTER_SIGNAL,
        "error_code",
        "error_register",
        "drive_status",
        "reason",
        "cycle_counter",
    ),
}


class Reason(enum.Enum):
    """Why :meth:`Decoder.decode` rejected a frame (in the order the checks run)."""

    UNKNOWN_ID = "unknown_id"
    WRONG_LENGTH = "wrong_length"
    WRONG_FORMAT = "wrong_format"
    BAD_CRC = "bad_crc"
    STALE = "stale"
    COUNTER_JUMP = "counter_jump"
    OUT_OF_RANGE = "out_of_range"


@dataclass(slots=True)
class Decoded:
    """An accepted frame: physical values of every signal except ``crc``, by DBC signal name.

    ``counter`` is the alive counter (``None`` for a message without E2E); ``lost`` the number of
    frames of this identifier lost just before this one (0, or 1..MAX_LOST on an accepted jump).
    """

    ok: ClassVar[bool] = True
    name: str
    frame_id: int
    leg: int | None
    values: dict[str, Number]
    counter: int | None
    lost: int = 0
    timestamp: float = 0.0

    def __getitem__(self, signal: str) -> Number:
        return self.values[signal]


@dataclass(slots=True)
class Rejected:
    """A refused frame; ``str()`` is the human-readable reason, with the identifier."""

    ok: ClassVar[bool] = False
    reason: Reason
    frame_id: int
    name: str | None
    detail: str
    timestamp: float = 0.0

    def __str__(self) -> str:
        what = f"0x{self.frame_id:03X}" + (f" ({self.name})" if self.name else "")
        return f"rejected frame {what}: {self.reason.value}: {self.detail}"


class MessageCodec:
    """One message's layout and its compiled fast functions."""

    __slots__ = ("_receivers", "crc", "crc_index", "layout", "packer", "unpacker")

    def __init__(self, layout: MessageLayout) -> None:
        self.layout = layout
        self.packer: Packer = compile_packer(layout)
        self.unpacker: Unpacker = compile_unpacker(layout)
        self.crc: CrcFunction | None = compile_crc(layout) if layout.is_e2e else None
        self.crc_index = layout.crc_index or 0
        self._receivers: dict[tuple[str, ...], Callable[[Decoder], Receiver]] = {}

    def receiver_factory(self, order: tuple[str, ...]) -> Callable[[Decoder], Receiver]:
        """The compiled hot-path receiver of this message for the signals ``order`` (cached)."""
        make = self._receivers.get(order)
        if make is None:
            make = self._receivers[order] = compile_receiver(self.layout, order)
        return make

    def frame(self, *values: Number) -> can.Message:
        """``can.Message`` from values in ``layout.signal_names`` order (CRC computed)."""
        return self.message(self.packer(*values))

    def message(self, payload: bytearray) -> can.Message:
        layout = self.layout
        return can.Message(
            arbitration_id=layout.frame_id,
            data=payload,
            is_extended_id=False,
            is_fd=layout.is_fd,
            bitrate_switch=layout.bitrate_switch,
        )


class Protocol:
    """Every message of the DBC, with fast encoders. Build with :meth:`load`."""

    def __init__(self, database: cdb.Database, source: str = "<memory>") -> None:
        self.database = database
        self.source = source
        codecs = [MessageCodec(message_layout(message)) for message in database.messages]
        self._by_name: dict[str, MessageCodec] = {c.layout.name: c for c in codecs}
        self._by_id: dict[int, MessageCodec] = {c.layout.frame_id: c for c in codecs}
        if len(self._by_id) != len(codecs):
            raise ProtocolError(f"DBC {source}: two messages share an identifier")
        data_ids = [c.layout.data_id for c in codecs if c.layout.data_id is not None]
        if len(set(data_ids)) != len(data_ids):
            raise ProtocolError(f"DBC {source}: two messages share an E2EDataId")
        self.legs: tuple[int, ...] = tuple(
            sorted({c.layout.leg for c in codecs if c.layout.leg is not None})
        )
        self._typed: dict[tuple[str, int | None], tuple[MessageCodec, Packer]] = {}

    @classmethod
    def load(cls, path: str | Path | None = None, *, check_contract: bool = True) -> Protocol:
        """Load and check a DBC; ``None``: the shipped one, parsed and checked once, cached.

        The DBC must match the protocol contract ``dbc/contract.json``
        (:func:`hil.protocol.contract_check.check_contract`): a changed wire format is refused
        with a :class:`ProtocolError`. ``check_contract=False`` skips that (the contract
        generator, and tests of the codec on deliberately modified DBCs); ``path=None`` is
        always checked.
        """
        if path is None:
            return _default_protocol()
        return cls._load(Path(path), check_contract=check_contract)

    @classmethod
    def _load(cls, path: Path, *, check_contract: bool = True) -> Protocol:
        try:
            database = cantools.database.load_file(str(path), strict=True)
        except OSError as exc:
            raise ProtocolError(f"DBC '{path}': cannot be read ({exc.strerror})") from exc
        except Exception as exc:  # cantools raises several types for a malformed file
            raise ProtocolError(f"DBC '{path}': not a valid DBC ({exc})") from exc
        if not isinstance(database, cdb.Database):
            raise ProtocolError(f"DBC '{path}': not a CAN database")
        protocol = cls(database, source=str(path))
        if check_contract:
            _check_contract(protocol)
        return protocol

    # --- lookup ------------------------------------------------------------------------------
    @property
    def messages(self) -> tuple[MessageLayout, ...]:
        """All message layouts, by identifier."""
        return tuple(self._by_id[fid].layout for fid in sorted(self._by_id))

    def message(self, name: str) -> MessageLayout:
        return self.codec(name).layout

    def codec(self, name: str) -> MessageCodec:
        try:
            return self._by_name[name]
        except KeyError:
            raise EncodeError(f"DBC {self.source}: no message named {name!r}") from None

    def by_id(self, frame_id: int) -> MessageLayout | None:
        codec = self._by_id.get(frame_id)
        return None if codec is None else codec.layout

    def expand(self, pattern: str) -> tuple[MessageLayout, ...]:
        """``"FEEDBACK_{leg}"`` -> the six FEEDBACK messages; a plain name -> that message."""
        if "{leg}" in pattern:
            return tuple(self.message(pattern.format(leg=leg)) for leg in self.legs)
        return (self.message(pattern),)

    def _typed_packer(self, pattern: str, leg: int | None) -> tuple[MessageCodec, Packer]:
        """Codec and packer (arguments in ``_TYPED_ARGS`` order) of a typed encoder, cached."""
        try:
            return self._typed[pattern, leg]
        except KeyError:
            pass
        if leg is not None and leg not in self.legs:
            raise EncodeError(f"leg {leg!r} is not one of the DBC's legs {self.legs}")
        codec = self.codec(pattern.format(leg=leg))
        order = _TYPED_ARGS[pattern]
        if sorted(order) != sorted(codec.layout.signal_names):
            raise ProtocolError(
                f"DBC {self.source}: message {codec.layout.label()} has signals "
                f"{list(codec.layout.signal_names)} (and crc); its encoder needs {list(order)}"
            )
        entry = (codec, compile_packer(codec.layout, order))
        self._typed[pattern, leg] = entry
        return entry

    def framer(self, pattern: str, leg: int | None, **fixed: Number) -> Callable[..., can.Message]:
        """The typed encoder of ``pattern`` for ``leg`` as one compiled call: the values in the
        order of :data:`_TYPED_ARGS` (counter first) less the signals given constant values in
        ``fixed`` (range-checked now), the ``can.Message`` out -- the same frame as the
        ``encode_*`` method gives with those values (for the hot path)."""
        codec, _ = self._typed_packer(pattern, leg)
        return compile_framer(codec.layout, _TYPED_ARGS[pattern], can.Message, fixed)

    # --- encoding ----------------------------------------------------------------------------
    def encode(self, name: str, values: Mapping[str, Number]) -> can.Message:
        """Generic encoder: ``values`` holds every signal except ``crc`` (incl. the counter)."""
        codec = self.codec(name)
        names = codec.layout.signal_names
        unknown = sorted(set(values) - set(names))
        missing = [n for n in names if n not in values]
        if unknown or missing:
            raise EncodeError(
                f"message {codec.layout.label()}: unknown signal(s) {unknown}, missing {missing}"
                f" (needs {', '.join(names)})"
            )
        return codec.frame(*(values[n] for n in names))

    def encode_sync(self, cycle: int, *, fd: bool = False) -> can.Message:
        """SYNC (or SYNC_FD) of control cycle ``cycle`` >= 0.

        The cycle counter is CiA 301's synchronous counter, ``cycle mod 240 + 1``
        (:func:`hil.protocol.sync.sync_counter`), and the alive counter ``cycle mod 16``: the
        frame repeats every 240 cycles (:func:`hil.protocol.sync.sync_sequence`).
        """
        codec, packer = self._typed_packer(SYNC_FD if fd else SYNC, None)
        if isinstance(cycle, bool) or not isinstance(cycle, int) or cycle < 0:
            raise EncodeError(
                f"message {codec.layout.label()}: cycle {cycle!r} must be an int >= 0"
            )
        alive = cycle % (codec.layout.signal(COUNTER_SIGNAL).raw_max + 1)  # mod 16
        return codec.message(packer(alive, sync_counter(cycle)))

    def encode_feedback(
        self,
        leg: int,
        *,
        position_m: float,
        velocity_m_s: float,
        status: int,
        counter: int,
        fd: bool = False,
    ) -> can.Message:
        """FEEDBACK_<leg> (FEEDBACK_FD_<leg> if ``fd``) from drive ``leg``."""
        codec, packer = self._typed_packer(FEEDBACK_FD if fd else FEEDBACK, leg)
        return codec.message(packer(counter, status, position_m, velocity_m_s))

    def encode_command(
        self, leg: int, *, force_n: float, controlword: int, mode: int, counter: int
    ) -> can.Message:
        """COMMAND_<leg> (classical profile) from leg unit ``leg`` to drive ``leg``."""
        codec, packer = self._typed_packer(COMMAND, leg)
        return codec.message(packer(counter, mode, controlword, force_n))

    def encode_exchange(
        self, leg: int, *, c_dq: float, c_dq_rate: float, counter: int
    ) -> can.Message:
        """EXCHANGE_<leg> (classical profile): c_i*dq_i of eq. (9) and its derivative (11)."""
        codec, packer = self._typed_packer(EXCHANGE, leg)
        return codec.message(packer(counter, c_dq, c_dq_rate))

    def encode_unit_frame(
        self,
        leg: int,
        *,
        force_n: float,
        controlword: int,
        mode: int,
        c_dq: float,
        c_dq_rate: float,
        counter: int,
    ) -> can.Message:
        """UNIT_<leg> (CAN FD profile): COMMAND and EXCHANGE of leg unit ``leg`` in one frame."""
        codec, packer = self._typed_packer(UNIT, leg)
        return codec.message(packer(counter, mode, controlword, force_n, c_dq, c_dq_rate))

    def encode_heartbeat(self, leg: int, *, state: int) -> can.Message:
        """HEARTBEAT_<leg>: NMT state of drive ``leg`` (0x00, 0x04, 0x05 or 0x7F)."""
        codec, packer = self._typed_packer(HEARTBEAT, leg)
        return codec.message(packer(state))

    def encode_emcy(
        self,
        leg: int,
        *,
        error_code: int,
        error_register: int,
        drive_status: int,
        reason: int,
        cycle: int,
        counter: int,
    ) -> can.Message:
        """EMCY_<leg>: CiA 301 emergency of drive ``leg`` (``cycle`` is sent mod 256)."""
        codec, packer = self._typed_packer(EMCY, leg)
        return codec.message(
            packer(counter, error_code, error_register, drive_status, reason, cycle % 256)
        )

    def decoder(self) -> Decoder:
        """A fresh receiver (own counter state and rejection counts) on this protocol."""
        return Decoder(self)


@functools.cache
def _default_protocol() -> Protocol:
    return Protocol._load(default_dbc_path())


class Decoder:
    """Receiver side of one node: checks and decodes frames, keeps alive-counter state per id.

    ``rejections`` counts rejected frames per :class:`Reason` (``rejected`` is their total);
    ``accepted`` counts accepted ones; ``jumps_accepted`` the accepted counter jumps and
    ``lost_frames`` the frames they lost.

    :meth:`receiver` gives a message's hot path: the common good frame decoded straight into a
    tuple, every other frame left to :meth:`decode`.
    """

    def __init__(self, protocol: Protocol) -> None:
        self.protocol = protocol
        self.rejections: Counter[Reason] = Counter()
        self.accepted = 0
        self.jumps_accepted = 0
        self.lost_frames = 0
        self.rejected = 0
        self._last: dict[int, int] = {}
        self._by_id = protocol._by_id

    def receiver(self, name: str, order: tuple[str, ...]) -> Receiver:
        """``receive(msg) -> values | None`` for the E2E message ``name``: the values of the
        signals ``order`` (``alive_counter`` among them) of a frame that passes every check of
        :meth:`decode` with the alive counter the last + 1 -- counted and recorded as
        :meth:`decode` would. Any other frame gives ``None`` and changes nothing: pass it to
        :meth:`decode` for the verdict (rejection reason, counter jump, first frame)."""
        return self.protocol.codec(name).receiver_factory(order)(self)

    def reset(self, frame_id: int | None = None) -> None:
        """Forget the last alive counter of one identifier (or of all): the next frame is
        accepted with any counter, e.g. after the sender's heartbeat reported a boot-up."""
        if frame_id is None:
            self._last.clear()
        else:
            self._last.pop(frame_id, None)

    def expect(self, frame_id: int, counter: int) -> None:
        """The next frame on ``frame_id`` must carry alive counter ``counter`` (a node's own
        frame, sent now, that comes back to it): as if the one before it had been received."""
        self._last[frame_id] = (counter - 1) % 16

    def _reject(self, msg: can.Message, reason: Reason, name: str | None, detail: str) -> Rejected:
        self.rejections[reason] += 1
        self.rejected += 1
        return Rejected(reason, msg.arbitration_id, name, detail, msg.timestamp)

    def _out_of_range(
        self, msg: can.Message, layout: MessageLayout, values: dict[str, Number], bad: str
    ) -> Rejected:
        sig = layout.signal(bad)
        unit = f" {sig.unit}" if sig.unit else ""
        return self._reject(
            msg,
            Reason.OUT_OF_RANGE,
            layout.name,
            f"signal '{bad}' = {values[bad]!r}{unit} is outside the DBC range "
            f"[{sig.minimum}, {sig.maximum}]",
        )

    def decode(self, msg: can.Message) -> Decoded | Rejected:
        """Check and decode one received frame; never raises for a malformed frame."""
        frame_id = msg.arbitration_id
        codec = None if msg.is_extended_id or msg.is_error_frame else self._by_id.get(frame_id)
        if codec is None:
            kind = (
                "error frame"
                if msg.is_error_frame
                else ("extended identifier" if msg.is_extended_id else "identifier")
            )
            return self._reject(msg, Reason.UNKNOWN_ID, None, f"{kind} not in the DBC")
        layout = codec.layout
        data = msg.data
        if msg.is_remote_frame or len(data) != layout.length:
            got = "remote frame" if msg.is_remote_frame else f"{len(data)} bytes"
            return self._reject(
                msg, Reason.WRONG_LENGTH, layout.name, f"{got}, the DBC says {layout.length} bytes"
            )
        if msg.dlc != len(data):
            return self._reject(
                msg,
                Reason.WRONG_LENGTH,
                layout.name,
                f"DLC {msg.dlc} with {len(data)} data bytes: the DLC must give the data length",
            )
        if bool(msg.is_fd) is not layout.is_fd:
            got, want = ("CAN FD", "classical CAN") if msg.is_fd else ("classical CAN", "CAN FD")
            return self._reject(
                msg, Reason.WRONG_FORMAT, layout.name, f"{got} frame, the DBC says {want}"
            )
        if bool(msg.bitrate_switch) is not layout.bitrate_switch:
            got = "on" if msg.bitrate_switch else "off"
            want = (
                f"CANFD_BRS {int(layout.bitrate_switch)} for it"
                if layout.is_fd
                else "a classical frame, which has no data phase"
            )
            return self._reject(
                msg, Reason.WRONG_FORMAT, layout.name, f"bit-rate switch {got}, the DBC says {want}"
            )
        lost = 0
        counter: int | None = None
        crc_of = codec.crc
        if crc_of is not None:
            crc = crc_of(data)
            if crc != data[codec.crc_index]:
                return self._reject(
                    msg,
                    Reason.BAD_CRC,
                    layout.name,
                    f"crc 0x{data[codec.crc_index]:02X}, expected 0x{crc:02X} "
                    f"(data id 0x{layout.data_id or 0:04X})",
                )
            values, bad = codec.unpacker(data)
            if bad is not None:  # before the counter: a frame refused must not move its state
                return self._out_of_range(msg, layout, values, bad)
            counter = int(values[COUNTER_SIGNAL])
            last = self._last.get(frame_id)
            if last is None or (counter - last) % 16 != 1:
                verdict, delta = check_counter(last, counter)
                if verdict is CounterVerdict.STALE:
                    return self._reject(
                        msg,
                        Reason.STALE,
                        layout.name,
                        f"alive counter {counter} after {last} (a repeat or one of the "
                        f"{STALE_WINDOW} values behind it: a replayed or delayed frame)",
                    )
                self._last[frame_id] = counter
                if verdict is CounterVerdict.JUMP:
                    return self._reject(
                        msg,
                        Reason.COUNTER_JUMP,
                        layout.name,
                        f"alive counter {counter} after {last}: {delta - 1} frames lost, more "
                        f"than the {MAX_LOST} tolerated (receiver resynchronised on it)",
                    )
                if verdict is CounterVerdict.LOST:
                    lost = delta - 1
                    self.jumps_accepted += 1
                    self.lost_frames += lost
            else:
                self._last[frame_id] = counter
        else:
            values, bad = codec.unpacker(data)
        if bad is not None:
            return self._out_of_range(msg, layout, values, bad)
        self.accepted += 1
        return Decoded(layout.name, frame_id, layout.leg, values, counter, lost, msg.timestamp)
