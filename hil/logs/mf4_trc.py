"""python-can's MF4 (ASAM MDF 4) and PEAK TRC writers, with what a round trip of a run's log
needs.

* :class:`Mf4Writer`: python-can's ``MF4Writer`` (asammdf), its measurement starting at the
  first frame. python-can's starts it when the file is opened and stores each time as a float64
  offset from there: a lock-step log (simulated times from 0) would lie some 1.7e9 s before
  its start, at float64's 0.24 us steps there, and a viewer would show those negative times.
* :class:`TrcWriter`: python-can's ``TRCWriter`` (version 2.1), writing the CAN FD frames
  (types ``FD``, ``FB``, ``FE``, ``BI``) and remote frames (``RR``) that python-can's
  ``TRCReader`` reads but its writer skips with a warning; its time offsets count from the
  first frame written (python-can's from the first frame given, skipped or not). Error frames
  are left out and counted (:attr:`TrcWriter.error_frames_left_out`): python-can's reader has
  no TRC error frame type.

MF4 needs the optional ``asammdf`` package (:func:`mf4_problem`).
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Any

import can
import can.io.mf4
from can.io.trc import TRCWriter
from can.util import channel2int, len2dlc

from hil.mf4_deferred import load_mf4

MF4_INSTALL = "pip install 'stewart-hil[mf4]' (asammdf, as python-can[mf4])"


def mf4_problem() -> str | None:
    """Why MF4 cannot be read or written here (asammdf missing), with the fix; else None."""
    if not load_mf4():
        return f"MF4 needs the asammdf package, which is not installed: {MF4_INSTALL}"
    return None


class Mf4Writer(can.io.mf4.MF4Writer):
    """python-can's MF4 writer whose measurement starts at the first frame (to the whole
    microsecond below it, as a ``datetime`` holds it): times keep float64's resolution."""

    def __init__(self, file: Any, **kwargs: Any) -> None:
        super().__init__(file, **kwargs)
        self._started = False

    def on_message_received(self, msg: can.Message) -> None:
        if not self._started and msg.timestamp is not None:
            start = datetime.fromtimestamp(math.floor(msg.timestamp * 1e6) / 1e6, UTC)
            self._mdf.header.start_time = start
            self.last_timestamp = self._start_time = start.timestamp()
            self._started = True
        super().on_message_received(msg)


class TrcWriter(TRCWriter):
    """python-can's TRC 2.1 writer with CAN FD and remote frames (module doc)."""

    LINE = "{msgnr:>7} {time:13.3f} {type} {channel:>2} {id:>8} {dir:>2} -  {dlc:<4} {data}"
    """python-can's line (columns ``N,O,T,B,I,d,R,L,D`` of its header), the type a field."""

    def __init__(self, file: Any, channel: int = 1, **kwargs: Any) -> None:
        super().__init__(file, channel=channel, **kwargs)
        self.error_frames_left_out = 0

    @staticmethod
    def frame_type(msg: can.Message) -> str:
        """The TRC 2.x message type of a frame (PEAK's TRC format, python-can's reader)."""
        if msg.is_remote_frame:
            return "RR"
        if not msg.is_fd:
            return "DT"
        if msg.error_state_indicator:
            return "FE" if msg.bitrate_switch else "BI"
        return "FB" if msg.bitrate_switch else "FD"

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.error_frames_left_out += 1
            return
        if self.first_timestamp is None:
            self.first_timestamp = msg.timestamp
        channel = channel2int(msg.channel)
        channel = self.channel if channel is None else channel + 1  # TRC buses count from 1
        dlc = len2dlc(len(msg.data)) if msg.is_fd else msg.dlc  # L: the data length code
        line = self.LINE.format(
            msgnr=self.msgnr,
            time=(msg.timestamp - self.first_timestamp) * 1000,
            type=self.frame_type(msg),
            channel=channel,
            id=f"{msg.arbitration_id:07X}" if msg.is_extended_id else f"{msg.arbitration_id:04X}",
            dir="Rx" if msg.is_rx else "Tx",
            dlc=dlc,
            data="" if msg.is_remote_frame else " ".join(f"{b:02X}" for b in msg.data),
        )
        self.msgnr += 1
        self.log_event(line.rstrip(), msg.timestamp)
