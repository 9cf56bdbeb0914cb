"""A real Alertmanager, a webhook receiver it notifies, and a notifier on its own loop.

Alertmanager is Debian's ``prometheus-alertmanager`` on a free loopback port, without
gossip (``--cluster.listen-address=`` empty: otherwise it listens on 0.0.0.0:9094 and looks
for peers), storage in ``tmp_path``. Its config has tiny group timings, a webhook receiver
on 127.0.0.1, and the shipped ``inhibit_rules`` of config/alertmanager/alertmanager.yml
verbatim. Without the binary these tests skip, except in CI (``CI=true``): there they fail.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import threading
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from armada.contract.payloads import AlarmEvent
from fleet.alertmanager import AlertmanagerNotifier
from testbed.gateway import free_tcp_port, require_tool
from testbed.paths import CONFIG

SHIPPED_CONFIG = CONFIG / "alertmanager" / "alertmanager.yml"

TEST_CONFIG = """\
global:
  resolve_timeout: 5m
route:
  receiver: webhook
  group_by: [arm, alertname]
  group_wait: 200ms
  group_interval: 300ms
  repeat_interval: 1h
receivers:
  - name: webhook
    webhook_configs:
      - url: {webhook_url}
        send_resolved: true
"""


def shipped_inhibit_rules() -> str:
    """The ``inhibit_rules:`` block of the shipped config, as written (the last top-level key)."""
    lines = SHIPPED_CONFIG.read_text().splitlines()
    start = lines.index("inhibit_rules:")
    block = [lines[start]]
    for line in lines[start + 1 :]:
        if line and not line[0].isspace() and not line.startswith("#"):
            break
        block.append(line)
    return "\n".join(block) + "\n"


def http_json(url: str, body: object | None = None, timeout_s: float = 5.0) -> Any:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, headers={"content-type": "application/json"})
    with urllib.request.urlopen(request, timeout=timeout_s) as reply:
        raw = reply.read()
    return json.loads(raw) if raw else None


class WebhookReceiver:
    """A small HTTP server on 127.0.0.1 recording every notification Alertmanager posts."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._notifications: list[dict[str, Any]] = []
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                length = min(int(self.headers.get("content-length", "0")), 10_000_000)
                body = json.loads(self.rfile.read(length))
                with receiver._lock:
                    receiver._notifications.append(body)
                self.send_response(200)
                self.send_header("content-length", "0")
                self.end_headers()

            def log_message(self, format: str, *args: Any) -> None:
                pass

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self._server.server_address[1]}/hook"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    def __enter__(self) -> WebhookReceiver:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(5)

    def notifications(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self._notifications)

    def alerts(self, alarm_id: str | None = None, status: str | None = None) -> list[Any]:
        """Every alert of every notification, oldest first, optionally of one alarm/status."""
        return [
            alert
            for note in self.notifications()
            for alert in note["alerts"]
            if (alarm_id is None or alert["labels"].get("alarm_id") == alarm_id)
            and (status is None or alert["status"] == status)
        ]

    def last_status(self, alarm_id: str) -> str | None:
        found = self.alerts(alarm_id)
        return str(found[-1]["status"]) if found else None


class Alertmanager:
    """One Alertmanager process; ``stop()`` and ``start()`` again keep port and storage."""

    def __init__(self, binary: str, tmp_path: Path, webhook_url: str, port: int = 0) -> None:
        self.binary = binary
        self.port = port or free_tcp_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.config = tmp_path / "alertmanager.yml"
        self.config.write_text(
            TEST_CONFIG.format(webhook_url=webhook_url) + shipped_inhibit_rules()
        )
        self.storage = tmp_path / "alertmanager-data"
        self.log = tmp_path / "alertmanager.log"
        self._process: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        assert self._process is None
        with self.log.open("ab") as log:
            self._process = subprocess.Popen(
                [
                    self.binary,
                    f"--config.file={self.config}",
                    f"--web.listen-address=127.0.0.1:{self.port}",
                    "--cluster.listen-address=",
                    f"--storage.path={self.storage}",
                    "--log.level=info",
                ],
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        deadline = time.monotonic() + 15
        while not self.ready():
            assert time.monotonic() < deadline, "alertmanager not ready in 15 s"
            time.sleep(0.02)

    def stop(self) -> None:
        process, self._process = self._process, None
        if process is None:
            return
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5)

    def ready(self) -> bool:
        if self._process is not None and self._process.poll() is not None:
            raise AssertionError(f"alertmanager exited: {self.log.read_text()[-2000:]}")
        try:
            with urllib.request.urlopen(f"{self.url}/-/ready", timeout=2):
                return True
        except OSError:
            return False

    def alerts(self) -> list[Any]:
        """``GET /api/v2/alerts``: active alerts (inhibited and silenced included)."""
        found: list[Any] = http_json(f"{self.url}/api/v2/alerts")
        return found

    def alert(self, alarm_id: str) -> dict[str, Any] | None:
        for alert in self.alerts():
            if alert["labels"].get("alarm_id") == alarm_id:
                found: dict[str, Any] = alert
                return found
        return None

    def stored(self, alarm_id: str) -> dict[str, Any]:
        """The alarm's active alert; fails when Alertmanager has none."""
        found = self.alert(alarm_id)
        assert found is not None, f"{alarm_id} not active in alertmanager"
        return found

    def active_ids(self) -> set[str]:
        return {a["labels"]["alarm_id"] for a in self.alerts() if "alarm_id" in a["labels"]}

    def post_alerts(self, alerts: list[dict[str, Any]]) -> None:
        """Send alerts as another sender would (Prometheus' backstop rules)."""
        http_json(f"{self.url}/api/v2/alerts", alerts)


@contextmanager
def alertmanager_with_webhook(
    tmp_path: Path, port: int = 0
) -> Iterator[tuple[Alertmanager, WebhookReceiver]]:
    binary = require_tool("prometheus-alertmanager")
    with WebhookReceiver() as webhook:
        manager = Alertmanager(binary, tmp_path, webhook.url, port)
        manager.start()
        try:
            yield manager, webhook
        finally:
            manager.stop()


class NotifierThread:
    """Runs ``notifier.run()`` on its own event loop; leaving the block cancels it."""

    def __init__(self, notifier: AlertmanagerNotifier) -> None:
        self.notifier = notifier
        self._loop = asyncio.new_event_loop()
        self._task: asyncio.Task[None] | None = None
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._main, name="notifier", daemon=True)
        self.error: BaseException | None = None

    def _main(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._task = self._loop.create_task(self.notifier.run())
        self._loop.call_soon(self._started.set)
        try:
            self._loop.run_until_complete(self._task)
        except asyncio.CancelledError:
            pass
        except BaseException as exc:
            self.error = exc
        finally:
            self._loop.close()

    def __enter__(self) -> NotifierThread:
        self._thread.start()
        assert self._started.wait(5)
        return self

    def stop(self) -> None:
        if self._thread.is_alive():
            assert self._task is not None
            self._loop.call_soon_threadsafe(self._task.cancel)
            self._thread.join(10)
        assert not self._thread.is_alive(), "notifier did not stop"
        if self.error is not None:
            raise AssertionError(f"notifier.run() failed: {self.error!r}") from self.error

    def __exit__(self, *exc: object) -> None:
        self.stop()


def alarm(
    alarm_id: str,
    *,
    arm: str = "arm1",
    kind: str = "arm_error",
    state: str = "raised",
    severity: str = "critical",
    raised_at: float | None = None,
    **fields: Any,
) -> AlarmEvent:
    """An alarm event as the engine makes them (arm_error 0x1001 by default)."""
    if kind == "arm_error":
        fields.setdefault("code", 4097)
        fields.setdefault("hex", "0x1001")
    fields.setdefault("text", "Joint communication error")
    if state == "cleared":
        fields.setdefault("cleared_at", time.time())
    return AlarmEvent.model_validate(
        {
            "id": alarm_id,
            "arm": arm,
            "kind": kind,
            "state": state,
            "severity": severity,
            "raised_at": time.time() - 5 if raised_at is None else raised_at,
            "fleet": "fleet-test",
            **fields,
        }
    )
