"""A Foxglove WebSocket server inside a node: live topics without a bridge (foxglove-sdk).

``foxglove_port`` > 0 on the simulator (or the bag player) starts one. Foxglove
(app or web) connects to ``ws://HOST:PORT`` ("Open connection", "Foxglove
WebSocket") and sees each served topic as a channel with message encoding
``cdr`` and a ``ros2msg`` schema: the same schema text the recording carries
(truck_drivetrain.msgdefs.full_definition) and the same CDR bytes the node
publishes over DDS, so a layout made on a recording works live and back.

Never slows the caller. :meth:`LiveChannel.log` only appends (channel, bytes,
time) to a bounded deque, pure Python that neither blocks nor lets go of the
GIL; a thread of the server's own (``foxglove-live``) takes the deque every
``period`` (5 ms) and hands the bytes to the SDK, whose server (Rust, its own
threads) queues them per client and drops the oldest when a client falls
behind (``message_backlog_size``). Calling the SDK from the loop itself
would release and re-take the GIL on every message, and re-taking it waits
for whichever thread holds it (measured: up to milliseconds). When the
deque is full (the thread starved) the oldest entries go and are counted in
:attr:`LiveServer.dropped`. Without a subscribed client nothing is queued.
bench/bench_realtime.py --foxglove measures the cost on the 1 kHz loop.

Timestamps: the log time of each message is the simulation stamp it carries
(as in the recording), so Foxglove's timeline shows simulation time.
"""
from __future__ import annotations

import threading
from collections import deque

from ..errors import TruckDrivetrainError
from ..msgdefs import full_definition, normalize_type

__all__ = ['LiveServer', 'LiveChannel', 'LiveServerError']


class LiveServerError(TruckDrivetrainError, OSError):
    """The server could not start (port taken, bad address, foxglove-sdk missing); says which."""


class LiveChannel:
    """One topic served live; :meth:`log` is what a publishing loop calls."""

    __slots__ = ('_ch', '_server', 'topic', 'type_name', 'wanted')

    def __init__(self, channel, server: 'LiveServer', topic: str, type_name: str):
        self._ch = channel
        self._server = server
        self.topic = topic
        self.type_name = type_name
        self.wanted = False   # a client is subscribed (refreshed by the server's thread)

    def log(self, data: bytes, log_time_ns: int) -> None:
        """Queue ``data`` (serialised CDR bytes) stamped ``log_time_ns`` for the subscribed clients.

        Never blocks: a full queue drops its oldest entry.
        """
        if self.wanted:
            q = self._server._queue
            if len(q) == q.maxlen:
                self._server.dropped += 1
            q.append((self._ch, data, log_time_ns))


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
        Messages queued (here, and per client in the SDK) before the oldest are dropped.
    period : float
        Seconds between two hand-overs to the SDK (the live view's added latency).
    on_start : callable, optional
        Called first in the hand-over thread (the simulator sets its priority there).

    Attributes
    ----------
    port : int
        The port it listens on.
    dropped : int
        Messages dropped because the hand-over thread fell behind.
    """

    def __init__(self, host: str, port: int, name: str = 'truck_drivetrain', backlog: int = 4096,
                 period: float = 0.005, on_start=None):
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
        self.dropped = 0
        self.period = float(period)
        self._queue: deque = deque(maxlen=backlog)
        self._stop = threading.Event()
        self._on_start = on_start
        self._thread = threading.Thread(target=self._hand_over, name='foxglove-live', daemon=True)
        self._thread.start()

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
        live = LiveChannel(ch, self, topic, type_name)
        live.wanted = ch.has_sinks()
        self.channels = {**self.channels, topic: live}   # replaced whole: the thread iterates it
        return live

    def _hand_over(self) -> None:
        if self._on_start is not None:
            self._on_start()
        q = self._queue
        while not self._stop.wait(self.period):
            self._flush(q)
            self.refresh()
        self._flush(q)

    def refresh(self) -> None:
        """Update each channel's ``wanted`` (a client subscribed) now, not at the next hand-over."""
        for ch in self.channels.values():
            ch.wanted = ch._ch.has_sinks()

    @staticmethod
    def _flush(q: deque) -> None:
        while q:
            ch, data, t = q.popleft()
            ch.log(data, log_time=t)

    def close(self) -> None:
        """Hand over what is queued, stop the server (clients are disconnected)."""
        server, self.server = self.server, None
        if server is None:
            return
        self._stop.set()
        self._thread.join(2.0)
        for ch in self.channels.values():
            ch.wanted = False
            ch._ch.close()
        server.stop()
