"""Faults the simulator cannot make, each a small server on 127.0.0.1: a TCP relay whose
links can be cut (:class:`TcpRelay`), controllers that misbehave on purpose
(:class:`HostileController`), a UDP sender from another source address, and the kernel's
count of a UDP socket's drops.
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import socket
import threading
from pathlib import Path
from typing import Any, Literal

import orjson

from testbed.gateway import free_tcp_port

# --- faults the simulator cannot make --------------------------------------------------------


class _LoopThread:
    """An asyncio loop on a daemon thread, for the servers below."""

    def __init__(self, name: str) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def call(self, coro: Any, timeout_s: float = 10.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def stop(self) -> None:
        async def cancel_all() -> None:
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        with contextlib.suppress(Exception):
            self.call(cancel_all(), 5)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5)
        if not self._thread.is_alive():
            self.loop.close()


class TcpRelay:
    """A TCP relay 127.0.0.1:port -> 127.0.0.1:target whose links can be cut.

    ``cut()`` resets every relayed connection and stops listening (connects are refused);
    ``restore()`` listens on the same port again. The UDP push does not pass through it.
    """

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.port = free_tcp_port()
        self.accepted = 0
        self._loop = _LoopThread(f"relay:{target_port}")
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()

    def __enter__(self) -> TcpRelay:
        self._loop.start()
        self.restore()
        return self

    def __exit__(self, *exc: object) -> None:
        with contextlib.suppress(Exception):
            self.cut()
        self._loop.stop()

    def restore(self) -> None:
        async def listen() -> None:
            self._server = await asyncio.start_server(self._serve, "127.0.0.1", self.port)

        self._loop.call(listen())

    def cut(self) -> None:
        async def close() -> None:
            server, self._server = self._server, None
            if server is not None:
                server.close()
            for writer in list(self._writers):
                writer.transport.abort()  # RST: the link is cut, not closed
            self._writers.clear()

        self._loop.call(close())

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.accepted += 1
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.target_port)
        except OSError:
            writer.transport.abort()
            return
        self._writers |= {writer, up_writer}
        try:
            await asyncio.gather(
                _pump(reader, up_writer), _pump(up_reader, writer), return_exceptions=True
            )
        except asyncio.CancelledError:
            pass  # the relay stops; Python 3.11 logs a handler task that ends cancelled
        finally:
            for w in (writer, up_writer):
                self._writers.discard(w)
                w.transport.abort()


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    while data := await reader.read(65536):
        writer.write(data)
        await writer.drain()


HostileMode = Literal["reset", "silent", "garbage", "oversized", "endless"]


class HostileController:
    """A TCP server in place of a controller that misbehaves in one way (``mode``):

    reset      accepts and resets at once (RST)
    silent     accepts, reads everything, never answers
    garbage    answers every line with non-JSON bytes and JSON that is no reply
    oversized  answers every line with one line of ``OVERSIZED_BYTES`` (terminated)
    endless    sends bytes without a line end for as long as the connection lasts
    """

    OVERSIZED_BYTES = 200 * 1024
    ENDLESS_CHUNK = 16 * 1024

    def __init__(self, mode: HostileMode) -> None:
        self.mode = mode
        self.port = free_tcp_port()
        self.accepted = 0
        self.bytes_sent = 0
        self._loop = _LoopThread(f"hostile:{mode}")
        self._server: asyncio.Server | None = None
        self._rng = random.Random(mode)

    def __enter__(self) -> HostileController:
        self._loop.start()

        async def listen() -> None:
            self._server = await asyncio.start_server(self._serve, "127.0.0.1", self.port)

        self._loop.call(listen())
        return self

    def __exit__(self, *exc: object) -> None:
        async def close() -> None:
            if self._server is not None:
                self._server.close()

        with contextlib.suppress(Exception):
            self._loop.call(close())
        self._loop.stop()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.accepted += 1
        try:
            if self.mode == "reset":
                writer.transport.abort()
                return
            if self.mode == "endless":
                while True:
                    writer.write(b"a" * self.ENDLESS_CHUNK)
                    self.bytes_sent += self.ENDLESS_CHUNK
                    await writer.drain()
            while line := await reader.readline():
                if self.mode == "silent":
                    continue
                reply = self._reply(line)
                writer.write(reply)
                self.bytes_sent += len(reply)
                await writer.drain()
        except (OSError, asyncio.IncompleteReadError, ValueError, asyncio.CancelledError):
            pass  # cancelled: the server stops (Python 3.11 logs a handler ending cancelled)
        finally:
            writer.transport.abort()

    def _reply(self, line: bytes) -> bytes:
        """Oversized: one huge line. Garbage: random bytes, then the right command name with
        values of the wrong type (``state`` a string, ``cycle`` text)."""
        if self.mode == "oversized":
            return b'{"command":"' + b"x" * self.OVERSIZED_BYTES + b'"}\r\n'
        junk = bytes(self._rng.randrange(256) for _ in range(self._rng.randrange(1, 200)))
        try:
            command = orjson.loads(line).get("command", "")
        except (orjson.JSONDecodeError, AttributeError):
            command = ""
        wrong = orjson.dumps({"command": command, "state": "yes", "cycle": "fast", "ip": 7})
        return junk.replace(b"\n", b"").replace(b"\r", b"") + b"\r\n" + wrong + b"\r\n"


def udp_sender(source_ip: str = "127.0.0.1") -> socket.socket:
    """A UDP socket bound to ``source_ip`` (another loopback address spoofs a source)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((source_ip, 0))
    return sock


def udp_socket_drops(port: int) -> int:
    """Datagrams the kernel dropped on the UDP socket bound to ``port`` (/proc/net/udp)."""
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if int(fields[1].rsplit(":", 1)[1], 16) == port:
            return int(fields[-1])
    return 0
