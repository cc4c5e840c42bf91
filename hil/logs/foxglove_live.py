"""A recording served live over Foxglove's WebSocket protocol (``foxglove.websocket.v1``).

:class:`FoxgloveLive` is the ``live`` of a :class:`hil.logs.record.McapRecorder`: every channel the
recorder registers (raw frames, decoded signals, the truth, ``/tf`` and ``/scene``) is advertised
by a ``foxglove-sdk`` WebSocket server with the same topic, schema and encoding, and every message
written to the log is logged there too, at its log time. Foxglove (the app, "Open connection",
``ws://HOST:PORT``) then shows the run as it happens, with the layout the log opens with.

The server binds to loopback by default (``hil demo --foxglove 8765``); another host is named
(``--foxglove 0.0.0.0:8765``). It has its own SDK context, so two in one process do not mix.
A message no client subscribed to costs about 0.3 us (the SDK drops it).
"""

from __future__ import annotations

from typing import Any

import foxglove
from hil.errors import ConfigError

DEFAULT_HOST = "127.0.0.1"
SERVER_NAME = "stewart-hil"

Endpoint = tuple[str, int]
"""``(host, port)`` of a server still to be started, where the log is written (port 0: any)."""


def parse_endpoint(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> ``(host, port)`` (loopback when no host); a bad one is a
    :class:`ConfigError` naming the value and what is expected."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    host = host.strip("[]") or DEFAULT_HOST
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise ConfigError(
            f"--foxglove {text!r}: expected [HOST:]PORT with a port 0..65535 (e.g. 8765 or "
            "127.0.0.1:8765)"
        )
    return host, port


class FoxgloveLive:
    """A Foxglove WebSocket server mirroring one recorder's channels (see the module doc)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = 8765) -> None:
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name=SERVER_NAME, host=host, port=port, context=self.context
            )
        except RuntimeError as exc:  # the SDK's FoxgloveError: bind or lookup failed
            raise ConfigError(
                f"--foxglove {host}:{port}: cannot serve there ({exc}); choose another port or host"
            ) from None
        self.host = host
        self.port: int = self.server.port
        self._channels: dict[int, Any] = {}
        self.messages = 0
        self._closed = False

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def channel(
        self,
        channel_id: int,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        encoding: str,
    ) -> None:
        """Advertise a channel of the recorder (its id there is ``channel_id``)."""
        schema = foxglove.Schema(name=schema_name, encoding=schema_encoding, data=schema_data)
        self._channels[channel_id] = foxglove.Channel(
            topic, schema=schema, message_encoding=encoding, context=self.context
        )

    def log(self, channel_id: int, data: bytes, log_time_ns: int) -> None:
        """One message as written to the log."""
        self._channels[channel_id].log(data, log_time=log_time_ns)
        self.messages += 1

    def close(self) -> None:
        """Stop the server (idempotent); its clients see the connection close."""
        if self._closed:
            return
        self._closed = True
        for ch in self._channels.values():
            ch.close()
        self.server.stop()

    def __enter__(self) -> FoxgloveLive:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve(live: FoxgloveLive | Endpoint | None) -> tuple[FoxgloveLive | None, bool]:
    """The server for a recorder: ``live`` itself, or one started on an endpoint (printing
    where; the caller then owns it: ``True``)."""
    if live is None or isinstance(live, FoxgloveLive):
        return live, False
    server = FoxgloveLive(*live)
    print(f"serving Foxglove's WebSocket protocol on {server.url}", flush=True)
    return server, True
