"""A Foxglove WebSocket server inside a node: live topics without a bridge (foxglove-sdk).

``foxglove_port`` > 0 on the simulator (or the bag player) starts one. Foxglove
(app or web) connects to ``ws://HOST:PORT`` ("Open connection", "Foxglove
WebSocket") and sees each served topic as a channel with message encoding
``cdr`` and a ``ros2msg`` schema: the same schema text the recording carries
(truck_drivetrain.msgdefs.full_definition) and the same CDR bytes the node
publishes over DDS, so a layout made on a recording works live and back.

Never slows the caller. :meth:`LiveChannel.log` hands the bytes to the SDK,
whose server (Rust, its own threads) queues them per client and drops the
oldest when a client falls behind (``message_backlog_size``); it never waits
for a socket. Without a subscribed client the bytes are not even copied
(``has_sinks``). bench/bench_realtime.py --foxglove measures the cost on the
1 kHz real-time loop.

Timestamps: the log time of each message is the simulation stamp it carries
(as in the recording), so Foxglove's timeline shows simulation time.
"""
from __future__ import annotations

from ..msgdefs import full_definition, normalize_type

__all__ = ['LiveServer', 'LiveChannel', 'LiveServerError']


class LiveServerError(OSError):
    """The server could not start (port taken, bad address, foxglove-sdk missing); says which."""


class LiveChannel:
    """One topic served live; :meth:`log` is what a publishing loop calls."""

    __slots__ = ('_ch', 'topic', 'type_name')

    def __init__(self, channel, topic: str, type_name: str):
        self._ch = channel
        self.topic = topic
        self.type_name = type_name

    def log(self, data, log_time_ns: int) -> None:
        """Serve ``data`` (serialised CDR bytes) stamped ``log_time_ns`` to subscribed clients."""
        ch = self._ch
        if ch.has_sinks():   # a client is subscribed: otherwise nothing to hand over
            ch.log(data, log_time=log_time_ns)


class LiveServer:
    """A foxglove-sdk WebSocket server with its own context (so two in a process never mix).

    Parameters
    ----------
    host : str
        Address to listen on ('127.0.0.1': this machine only; '0.0.0.0': all).
    port : int
        TCP port (1-65535; 0 lets the system pick one, see :attr:`port`).
    name : str
        Server name Foxglove shows.
    backlog : int
        Messages queued per client before the oldest are dropped.

    Attributes
    ----------
    port : int
        The port it listens on.
    """

    def __init__(self, host: str, port: int, name: str = 'truck_drivetrain', backlog: int = 4096):
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise LiveServerError(f'foxglove_port = {port!r}; expected an integer port in 1-65535')
        try:
            import foxglove
        except ImportError as exc:  # pragma: no cover - a dependency of the package
            raise LiveServerError(f'foxglove_port = {port}: the foxglove-sdk package is not '
                                  f'installed ({exc}); pip install foxglove-sdk') from None
        self._fg = foxglove
        self.host = host
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context,
                                                message_backlog_size=backlog)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types
            raise LiveServerError(f'foxglove_port = {port}, foxglove_host = {host!r}: the Foxglove '
                                  f'server could not start: {exc}') from None
        self.port = int(self.server.port)
        self.channels: dict[str, LiveChannel] = {}

    @property
    def url(self) -> str:
        """``ws://HOST:PORT`` to give Foxglove."""
        return f'ws://{self.host}:{self.port}'

    def channel(self, topic: str, type_name: str) -> LiveChannel:
        """The channel of ``topic`` (absolute name) carrying ``type_name`` (``pkg/msg/Type``)."""
        type_name = normalize_type(type_name)
        known = self.channels.get(topic)
        if known is not None:
            return known
        schema = self._fg.Schema(name=type_name, encoding='ros2msg',
                                 data=full_definition(type_name).encode())
        ch = self._fg.Channel(topic, message_encoding='cdr', schema=schema, context=self.context)
        self.channels[topic] = LiveChannel(ch, topic, type_name)
        return self.channels[topic]

    def close(self) -> None:
        """Stop the server (clients are disconnected)."""
        server, self.server = self.server, None
        if server is not None:
            for ch in self.channels.values():
                ch._ch.close()
            server.stop()
