"""One worker process of ``[gateway] workers = N``, started by gateway.supervisor.

The supervisor runs ``armada gateway`` again with two hidden options, ``--worker I`` and
``--control-fd FD`` (and every other option it was given, ``--debug`` included). The
worker reads its ``Hello`` from the control socket FD: its index and its share of the
configuration as the supervisor validated it at start (arms ``I::N``, ``[recording]`` in
the subdirectory ``w<I>``), so that a restarted worker serves exactly what it served
before even if the file changed meanwhile. It then runs a ``Gateway`` on those arms as a
single gateway does, without its own metrics endpoint; a thread answers each ``Collect``
with the arms' metric families (collected here, rendered by the supervisor), off the
event loop. EOF on the socket means the supervisor is gone: the worker stops itself.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading

from gateway.app import Gateway
from gateway.control import Collect, Families, Hello, Message, Ready, read_frame, write_frame
from gateway.errors import ControlChannelError
from gateway.merge import ExportedFamily, export_families
from gateway.metrics import GatewayCollector
from gateway.runner import run_gateway

_logger = logging.getLogger(__name__)

#: The supervisor sends Hello at once; a worker that does not get it gives up.
HELLO_TIMEOUT_S = 10.0
EXIT_FAILED = 1


def run_worker(index: int, control_fd: int, *, debug: bool = False) -> int:
    """Serve the arms the supervisor sends until a signal or the supervisor's EOF."""
    sock = socket.socket(fileno=control_fd)
    sock.settimeout(HELLO_TIMEOUT_S)
    try:
        hello = read_frame(sock)
    except (OSError, ControlChannelError) as exc:
        _logger.error("worker %d: no configuration from the supervisor: %s", index, exc)
        return EXIT_FAILED
    if not isinstance(hello, Hello) or hello.index != index:
        _logger.error("worker %d: expected its Hello first, got %r", index, hello)
        return EXIT_FAILED
    sock.settimeout(None)
    gateway = Gateway(hello.config, serve_metrics=False)
    control = WorkerControl(sock, gateway)
    control.start()
    try:
        return run_gateway(gateway, debug=debug)
    finally:
        control.close()


class WorkerControl:
    """The worker's end of the control channel: answers scrapes, stops on EOF."""

    def __init__(self, sock: socket.socket, gateway: Gateway) -> None:
        self._sock = sock
        self._gateway = gateway
        self._send_lock = threading.Lock()
        self._closed = threading.Event()
        self._collector: GatewayCollector | None = None

    def start(self) -> None:
        for target, name in ((self._serve, "control"), (self._announce_ready, "ready")):
            threading.Thread(target=target, name=f"armada-worker-{name}", daemon=True).start()

    def close(self) -> None:
        self._closed.set()
        self._sock.close()

    def _send(self, message: Message) -> None:
        with self._send_lock:
            write_frame(self._sock, message)

    def _announce_ready(self) -> None:
        while not self._gateway.ready.wait(0.1):
            if self._closed.is_set():
                return
        with contextlib.suppress(OSError):  # the supervisor is gone: _serve sees the EOF
            self._send(Ready())

    def _serve(self) -> None:
        try:
            while (message := read_frame(self._sock)) is not None:
                if isinstance(message, Collect):
                    self._send(Families(message.request_id, self._families()))
        except (OSError, ControlChannelError) as exc:
            if self._closed.is_set():
                return
            _logger.warning("control channel failed (%s); stopping", exc)
        else:
            _logger.warning("the supervisor is gone (control channel closed); stopping")
        self._gateway.stop()

    def _families(self) -> list[ExportedFamily]:
        """The arms' families, collected on this thread (not the event loop's)."""
        if not self._gateway.ready.is_set():
            return []
        if self._collector is None:
            self._collector = GatewayCollector(
                [a.monitor for a in self._gateway.arms.values()],
                self._gateway.config.zenoh.key_prefix,
                ports=self._gateway.ports,
            )
        return export_families(self._collector)
