"""The runtime control channel: JSON lines on a TCP port of 127.0.0.1.

    -> {"arm":0,"fault":"joint_err","joint":3,"bits":8}
    <- {"ok":true}
    -> {"arm":"all","fault":"reboot","down_s":2}
    <- {"ok":true}
    -> {"query":"arms"}
    <- {"ok":true,"arms":[{"arm":0,"tcp_port":...,"push_target":...,...}]}
    -> {"fault":"nope"}
    <- {"ok":false,"error":"..."}

Lines end in ``\\n`` (a ``\\r`` before it is ignored); replies end in ``\\n``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Any, Protocol

import orjson

from simulator.errors import FaultError

_logger = logging.getLogger(__name__)
MAX_CONTROL_LINE = 64 * 1024


class Controllable(Protocol):
    """What the control channel drives: implemented by ``Simulator``."""

    def inject(self, arm: int | str, kind: str, **params: Any) -> None: ...

    def snapshot(self) -> list[dict[str, Any]]: ...


class ControlServer:
    """Serves the control channel for one simulator while in ``async with``."""

    def __init__(self, target: Controllable, *, host: str, port: int) -> None:
        self._target = target
        self._host = host
        self.port = port
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()

    async def __aenter__(self) -> ControlServer:
        self._server = await asyncio.start_server(
            self._serve, self._host, self.port, limit=MAX_CONTROL_LINE
        )
        self.port = self._server.sockets[0].getsockname()[1]
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.close()
        for writer in list(self._writers):
            writer.close()
        if server is not None:
            await server.wait_closed()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writers.add(writer)
        try:
            while line := await reader.readline():
                if line.strip():
                    writer.write(orjson.dumps(self.handle(line)) + b"\n")
                    await writer.drain()
        except (ValueError, ConnectionError, OSError):  # ValueError: line over the limit
            pass
        finally:
            self._writers.discard(writer)
            writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await writer.wait_closed()

    def handle(self, line: bytes) -> dict[str, Any]:
        """One request line -> its reply. Never raises."""
        try:
            request = orjson.loads(line)
        except orjson.JSONDecodeError as exc:
            return {"ok": False, "error": f"malformed JSON: {exc}"}
        if not isinstance(request, dict):
            return {"ok": False, "error": "request must be a JSON object"}
        if request.get("query") == "arms":
            return {"ok": True, "arms": self._target.snapshot()}
        params = dict(request)
        arm = params.pop("arm", None)
        kind = params.pop("fault", None)
        if arm is None or not isinstance(kind, str):
            return {"ok": False, "error": "need 'arm' (index or 'all') and 'fault'"}
        try:
            self._target.inject(arm, kind, **params)
        except FaultError as exc:
            return {"ok": False, "error": str(exc)}
        _logger.info("control: arm %s fault %s %s", arm, kind, params)
        return {"ok": True}
