"""A minimal Foxglove WebSocket protocol client, for tests and benchmarks (no Foxglove code).

Speaks the protocol on the ``websockets`` package: reads ``serverInfo`` and
``advertise`` (JSON text frames), sends ``subscribe``, and splits the binary
message-data frames: opcode 1 (u8), subscription id (u32 LE), log time
(u64 LE, ns), then the payload (here CDR). ``FoxgloveClient(url, topics)``
as a context manager returns once the server has taken its subscription to
every topic named (``topics=None``: every channel advertised at first):
after each ``subscribe`` it sends a request the server must answer
(``getParameters``, refused with a ``status`` by a server without the
parameters capability, as the nodes' are), and a server answers a client's
requests in the order they came.
"""
from __future__ import annotations

import asyncio
import json
import socket
import struct
import threading
import time

import websockets

__all__ = ['FoxgloveClient', 'free_port', 'SUBPROTOCOL']

SUBPROTOCOL = 'foxglove.sdk.v1'
_DATA = struct.Struct('<BIQ')   # opcode, subscription id, log time (ns)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


class FoxgloveClient:
    """A minimal Foxglove WebSocket client in a background thread (its own asyncio loop).

    ``channels`` holds the advertised channels by topic; ``messages[topic]`` the
    (log time ns, payload bytes) received on each subscribed topic.
    """

    def __init__(self, url: str, topics=None, timeout: float = 20.0, keep: bool = True):
        self.url, self.timeout, self.keep = url, timeout, keep
        self.every = topics is None          # subscribe to every advertised channel
        self.topics = [] if topics is None else list(topics)
        self.channels: dict[str, dict] = {}
        self.server_info: dict = {}
        self.messages: dict[str, list] = {t: [] for t in self.topics}
        self.received = 0
        self.subscribed = threading.Event()
        self._cond = threading.Condition()   # notified on every message received
        self.error: BaseException | None = None
        self.closed_by_server = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        if not self.subscribed.wait(self.timeout):
            raise TimeoutError(f'no subscription to {self.topics} at {self.url} within {self.timeout:g} s; '
                               f'advertised: {list(self.channels)}; error: {self.error!r}')
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)

    def wait_for(self, topic: str, count: int = 1, timeout: float = 20.0, where=None) -> bool:
        """Wait until ``count`` messages on ``topic`` (those for which ``where((log time, payload))``
        is true, if given) have come; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                got = self.messages.get(topic, [])
                if (len(got) if where is None else sum(1 for m in got if where(m))) >= count:
                    return True
                left = deadline - time.monotonic()
                if left <= 0 or self.error is not None or self.closed_by_server:
                    return False
                self._cond.wait(min(left, 0.05))

    def _run(self):
        try:
            asyncio.run(self._session())
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    async def _connect(self):
        deadline = time.monotonic() + self.timeout
        while True:   # the node may still be starting
            try:
                return await websockets.connect(self.url, subprotocols=[SUBPROTOCOL], max_size=None)
            except OSError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.1)

    async def _session(self):
        ws = await self._connect()
        try:
            assert ws.subprotocol == SUBPROTOCOL
            sub_of = {}
            pings = answered = 0   # requests sent after a subscribe, and answered
            while not self._stop.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.1)
                except asyncio.TimeoutError:
                    continue
                except websockets.ConnectionClosed:
                    with self._cond:
                        self.closed_by_server = True   # the node exited: the end of the session
                        self._cond.notify_all()
                    return
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg['op'] == 'serverInfo':
                        self.server_info = msg
                    elif msg['op'] in ('status', 'parameterValues') and pings > answered:
                        answered += 1   # the subscribes sent before it are in effect
                        if answered == pings and all(t in sub_of.values() for t in self.topics):
                            self.subscribed.set()
                    elif msg['op'] == 'advertise':
                        for ch in msg['channels']:
                            self.channels[ch['topic']] = ch
                            if self.every and ch['topic'] not in self.topics:
                                self.topics.append(ch['topic'])
                                self.messages[ch['topic']] = []
                        wanted = [t for t in self.topics if t in self.channels and t not in sub_of.values()]
                        if wanted:
                            subs = [{'id': len(sub_of) + i + 1, 'channelId': self.channels[t]['id']}
                                    for i, t in enumerate(wanted)]
                            for s, t in zip(subs, wanted):
                                sub_of[s['id']] = t
                            await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))
                            await ws.send(json.dumps({'op': 'getParameters', 'parameterNames': [],
                                                      'id': f'subscribed-{pings}'}))
                            pings += 1
                    continue
                op, sub, log_time = _DATA.unpack_from(frame)
                if op == 1 and sub in sub_of:
                    with self._cond:
                        self.received += 1
                        if self.keep:
                            self.messages[sub_of[sub]].append((log_time, bytes(frame[_DATA.size:])))
                        self._cond.notify_all()
        finally:
            await ws.close()
