"""The operator's console: the fleet at a glance, alarms acknowledged from a browser.

An aiohttp server on a thread and event loop of its own, beside the fleet service's
(``[console]``, docs/console.md): the requests, the event streams and the pages' work run
there, off the loop the alarms go through; pages are rendered on the server from the
engine's state (:class:`~fleet.console.app.Sources`, taken on the service's loop when a
page asks: a few list copies)
and the journal (a read-only connection of its own, :mod:`fleet.console.journal_reader`),
kept live by server-sent events from :class:`~fleet.console.live.LiveState`, which the
service feeds with its decoded link and thermal samples and its delivered transitions.
Acknowledge and forget go through the service's own ``fleet/ack`` and ``fleet/forget``
checks and steps (:attr:`Sources.ack`, :attr:`Sources.forget`, run on the service's
loop), so the journal, the Zenoh event, ``armada alarms`` and
Alertmanager see one made here exactly as one made with ``armada ack``.

Why aiohttp rather than Starlette under uvicorn: the identity may be a TLS client
certificate's CN, and aiohttp hands the handler its connection's SSL object (uvicorn's
ASGI scope carries no peer certificate); and aiohttp's server is a plain asyncio server,
started and stopped on a loop of ours, without a second server's signal handling.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Final

from aiohttp import web

from armada.contract import payloads
from armada.runtime.errors import WebConfigError
from armada.runtime.http import is_loopback
from armada.runtime.webconfig import WebSecurity
from fleet.config import ConsoleConfig
from fleet.console.app import Pages, Sources, build_app
from fleet.console.auth import Guard, LoginLimiter
from fleet.console.journal_reader import JournalReader
from fleet.console.live import LiveState
from fleet.errors import ConsoleError

_logger = logging.getLogger(__name__)

#: An idle keep-alive connection is closed after this long.
KEEPALIVE_TIMEOUT_S: Final = 15.0
#: Bounds of a request's head (aiohttp refuses longer with 400 / 431).
MAX_LINE_BYTES: Final = 4096
MAX_HEADER_BYTES: Final = 8192
BACKLOG: Final = 64
#: How long closing waits for the console's loop to end its tasks.
LOOP_STOP_TIMEOUT_S: Final = 5.0

__all__ = ["Console", "ConsoleError", "Sources"]


class Console:
    """The console's server; :meth:`start` on the loop, :meth:`close` when done."""

    def __init__(
        self,
        config: ConsoleConfig,
        *,
        journal_path: object,
        sources: Sources,
        metrics_web_config: object = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``clock``: the failed-login limiter's (monotonic seconds)."""
        from pathlib import Path  # noqa: PLC0415

        self.config = config
        self.live = LiveState(max_clients=config.max_clients)
        web_config = config.web_config or metrics_web_config
        try:
            security = WebSecurity(Path(str(web_config))) if web_config else None
        except WebConfigError as exc:
            raise ConsoleError(str(exc)) from exc
        if (
            security is not None
            and not security.config.auth_required
            and (security.config.client_auth_type == "NoClientCert")
        ):
            _logger.warning(
                "console: the web config %s has neither basic_auth_users nor client "
                "certificates: everyone is anonymous, nobody can acknowledge",
                security.config.path,
            )
        self._guard = Guard(security, config.operators, logins=LoginLimiter(clock=clock))
        self._reader = JournalReader(Path(str(journal_path)))
        self._pages = Pages(sources, self.live, self._guard, self._reader)
        self._app = build_app(self._pages)
        self._runner: web.AppRunner | None = None
        #: the console's own event loop and its thread, while it serves
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        #: the bound port (``listen`` may ask for 0), once started
        self.port: int | None = None

    @property
    def url(self) -> str:
        scheme = "https" if self._guard.tls is not None else "http"
        host = self.config.listen_host
        shown = f"[{host}]" if ":" in host else host
        return f"{scheme}://{shown}:{self.port}/"

    async def start(self) -> None:
        """Serve, on a thread and event loop of the console's own (the service's loop,
        this one, keeps the alarm path: it only hands its state over when a page asks)."""
        service_loop = asyncio.get_running_loop()
        loop = asyncio.new_event_loop()
        thread = threading.Thread(
            target=_run_loop, args=(loop,), name="armada-console", daemon=True
        )
        thread.start()
        self._loop, self._thread = loop, thread
        self._pages.service_loop = service_loop
        try:
            await asyncio.wrap_future(asyncio.run_coroutine_threadsafe(self._serve(), loop))
        except BaseException:
            self._end_loop()
            raise

    async def _serve(self) -> None:
        """(the console's loop)"""
        runner = web.AppRunner(
            self._app,
            access_log=None,
            handle_signals=False,
            keepalive_timeout=KEEPALIVE_TIMEOUT_S,
            max_line_size=MAX_LINE_BYTES,
            max_field_size=MAX_HEADER_BYTES,
            shutdown_timeout=1.0,
        )
        await runner.setup()
        site = web.TCPSite(
            runner,
            self.config.listen_host,
            self.config.listen_port,
            ssl_context=self._guard.reloading_tls(),
            backlog=BACKLOG,
            reuse_address=True,
        )
        try:
            await site.start()
        except OSError as exc:
            await runner.cleanup()
            raise ConsoleError(
                f"console cannot listen on {self.config.listen_host}:{self.config.listen_port}:"
                f" {exc.strerror or exc}"
            ) from exc
        self._runner = runner
        server = site._server
        sockets = getattr(server, "sockets", None) or []
        self.port = sockets[0].getsockname()[1] if sockets else self.config.listen_port
        if not is_loopback(self.config.listen_host) and self._guard.tls is None:
            _logger.warning(
                "console on %s without TLS: passwords and pages cross the network in clear; "
                "set a web_config with tls_server_config (docs/security.md)",
                self.url,
            )
        _logger.info(
            "console %s (operators: %s)", self.url, ", ".join(self.config.operators) or "none"
        )

    async def close(self) -> None:
        runner, self._runner = self._runner, None
        loop = self._loop
        if runner is not None and loop is not None:
            cleanup = asyncio.run_coroutine_threadsafe(runner.cleanup(), loop)
            await asyncio.wrap_future(cleanup)  # (pending acks are answered meanwhile)
        self._end_loop()
        self._pages.close()
        self._reader.close()

    def _end_loop(self) -> None:
        loop, thread = self._loop, self._thread
        self._loop = self._thread = None
        if loop is not None and thread is not None:
            loop.call_soon_threadsafe(loop.stop)
            thread.join(LOOP_STOP_TIMEOUT_S)

    @property
    def logins_refused(self) -> int:
        """Requests refused (429) since the start: their client failed to log in too often."""
        return self._guard.logins.refused

    @property
    def renders(self) -> int:
        """Pages rendered since the start (cached and shared pages are not)."""
        return self._pages.renders

    # --- the service's notifications (event loop) ----------------------------------------

    def sample(self, name: str, message: payloads.Sample) -> None:
        self._to_live(self.live.sample, name, message)

    def transition(self, event: payloads.AlarmEvent) -> None:
        self._to_live(self.live.transition, event)

    def _to_live(self, step: Callable[..., None], *args: object) -> None:
        """The live state lives on the console's loop: the step is handed over to it."""
        loop = self._loop
        if loop is None:
            step(*args)
            return
        with contextlib.suppress(RuntimeError):  # the console's loop closed meanwhile
            loop.call_soon_threadsafe(step, *args)


def _run_loop(loop: asyncio.AbstractEventLoop) -> None:
    """The console's thread: its loop until stopped, then its tasks ended and it closed."""
    asyncio.set_event_loop(loop)
    try:
        loop.run_forever()
        tasks = asyncio.all_tasks(loop)
        for task in tasks:
            task.cancel()
        if tasks:
            loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
        loop.run_until_complete(loop.shutdown_asyncgens())
        loop.run_until_complete(loop.shutdown_default_executor())
    finally:
        loop.close()
