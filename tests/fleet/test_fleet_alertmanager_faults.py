"""The notifier against Alertmanagers that misbehave: answers that trickle, answers that are
huge, and a flood of alarms over ``queue_limit``.

A misbehaving answer cannot be had from the real Alertmanager, so ``FaultyAlertmanager`` is a
small socket server on 127.0.0.1 that answers the status probe and the POSTs as told (the
fault is in its answers only; the notifier's HTTP client is the real one). The flood runs
against Debian's real Alertmanager.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any, BinaryIO, Final, Literal

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from fleet.alertmanager import MAX_ANSWER_BYTES, AlertmanagerHealth, AlertmanagerNotifier
from fleet.metrics import FleetCollector, FleetSnapshot
from testbed.alertmanager import NotifierThread, alarm, alertmanager_with_webhook
from testbed.waiting import wait_until

Behaviour = Literal["ok", "slow", "trickle", "huge"]
STATUS_BODY: Final = b'{"uptime": "2026-01-01T00:00:00Z"}'
#: The issue's answer: 300 MB, sent lazily (as fast as the client reads it).
HUGE_BYTES: Final = 300 * 1024 * 1024
#: Trickled answers: one byte every TRICKLE_S, TRICKLE_BYTES in all (a minute).
TRICKLE_S: Final = 0.3
TRICKLE_BYTES: Final = 200
#: A slow answer: all of it, after this long.
SLOW_S: Final = 1.0


class FaultyAlertmanager:
    """Answers ``GET /api/v2/status`` as ``status`` says and ``POST /api/v2/alerts`` as
    ``alerts`` says; keeps the POSTs' alerts and counts the bytes of answer it got out."""

    def __init__(self, *, status: Behaviour = "ok", alerts: Behaviour = "ok") -> None:
        self.behaviour: dict[str, Behaviour] = {"GET": status, "POST": alerts}
        self.posts = 0
        #: the alerts of every POST, in order
        self.posted: list[list[dict[str, Any]]] = []
        self.sent_bytes = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.settimeout(0.1)
        self.url = f"http://127.0.0.1:{self._listener.getsockname()[1]}"
        self._thread = threading.Thread(target=self._accept, name="faulty-am", daemon=True)

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        with conn:
            conn.settimeout(30)
            reader = conn.makefile("rb")
            try:
                while not self._stop.is_set():
                    method = self._read_request(reader)
                    if method is None:
                        return
                    body = STATUS_BODY if method == "GET" else b""
                    self._answer(conn, self.behaviour[method], body)
            except OSError:
                return  # the client gave up on us: what the notifier should do

    def _read_request(self, reader: BinaryIO) -> str | None:
        line = reader.readline()
        if not line:
            return None
        method = line.split(b" ", 1)[0].decode()
        length = 0
        while (header := reader.readline()) not in (b"\r\n", b""):
            name, _, value = header.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        body = reader.read(length)
        if method == "POST":
            with self._lock:
                self.posts += 1
                self.posted.append(json.loads(body))
        return method

    def _answer(self, conn: socket.socket, behaviour: Behaviour, body: bytes) -> None:
        if behaviour == "slow" and self._stop.wait(SLOW_S):
            return
        if behaviour in ("ok", "slow"):
            head = f"HTTP/1.1 200 OK\r\nContent-Length: {len(body)}\r\n\r\n".encode()
            conn.sendall(head + body)
        elif behaviour == "trickle":
            conn.sendall(f"HTTP/1.1 200 OK\r\nContent-Length: {TRICKLE_BYTES}\r\n\r\n".encode())
            for _ in range(TRICKLE_BYTES):
                if self._stop.wait(TRICKLE_S):
                    return
                conn.sendall(b" ")
                self._count(1)
        else:
            conn.sendall(f"HTTP/1.1 200 OK\r\nContent-Length: {HUGE_BYTES}\r\n\r\n".encode())
            chunk = b" " * 65536
            for _ in range(HUGE_BYTES // len(chunk)):
                if self._stop.is_set():
                    return
                conn.sendall(chunk)
                self._count(len(chunk))

    def _count(self, n: int) -> None:
        with self._lock:
            self.sent_bytes += n

    @contextmanager
    def running(self) -> Iterator[FaultyAlertmanager]:
        self._thread.start()
        try:
            yield self
        finally:
            self._stop.set()
            self._thread.join(5)
            self._listener.close()


def ts(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def notifier(url: str, *, timeout_s: float, probe_interval_s: float = 0.3) -> AlertmanagerNotifier:
    return AlertmanagerNotifier(
        url=url,
        fleet_id="fleet-test",
        resend_interval_s=60.0,
        probe_interval_s=probe_interval_s,
        timeout_s=timeout_s,
        backoff_max_s=0.5,
    )


# --- one deadline per request ----------------------------------------------------------


def test_a_post_answer_trickling_is_a_failure_after_timeout_not_a_stall() -> None:
    """1 byte every 0.3 s never trips a 1 s per-read timeout; the request's deadline does."""
    with FaultyAlertmanager(alerts="trickle").running() as manager:
        sender = notifier(manager.url, timeout_s=1.0)
        with NotifierThread(sender):
            wait_until(lambda: sender.health.up, what="probe answered")
            sender.update(alarm("a1"))
            wait_until(lambda: sender.health.failed_total >= 2, timeout_s=8, what="failed POSTs")
            health = sender.health
            assert not health.up and health.sent_total == 0 and health.queued == 1
            assert manager.posts >= 2  # retried, each attempt cut at its deadline


def test_a_status_answer_trickling_turns_up_to_0_within_the_timeout() -> None:
    """The issue: a stalled probe left ``up`` at 1 for as long as the answer lasted."""
    with FaultyAlertmanager().running() as manager:
        sender = notifier(manager.url, timeout_s=1.0)
        with NotifierThread(sender):
            wait_until(lambda: sender.health.up, what="probe answered")
            manager.behaviour["GET"] = "trickle"
            wait_until(lambda: not sender.health.up, timeout_s=8, what="up 0")
            wait_until(lambda: sender.health.probe_failed_total >= 2, timeout_s=8, what="counted")


def exported(health: AlertmanagerHealth) -> dict[str, float]:
    """The notifier's families as a scrape of the fleet service reads them."""
    snapshot = FleetSnapshot(
        active=[],
        arms=[],
        transitions={},
        bad_payloads={},
        journal_up=True,
        journal_write_errors=0,
        publish_errors=0,
        alertmanager=health,
    )
    registry = CollectorRegistry()
    registry.register(FleetCollector(lambda: snapshot))
    text = generate_latest(registry).decode()
    return {
        s.name: s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
        if s.name.startswith("armada_fleet_alertmanager_")
    }


def test_a_trickling_alertmanager_shows_in_the_metrics_down_and_failing() -> None:
    with FaultyAlertmanager(status="trickle", alerts="trickle").running() as manager:
        sender = notifier(manager.url, timeout_s=1.0)
        with NotifierThread(sender):
            sender.update(alarm("a1"))
            wait_until(
                lambda: (
                    exported(sender.health)["armada_fleet_alertmanager_probe_failed_total"] >= 1
                    and exported(sender.health)["armada_fleet_alertmanager_failed_total"] >= 1
                ),
                timeout_s=8,
                what="both failures counted in the metrics",
            )
            metrics = exported(sender.health)
    assert metrics["armada_fleet_alertmanager_up"] == 0
    assert metrics["armada_fleet_alertmanager_sent_total"] == 0
    assert metrics["armada_fleet_alertmanager_queued"] == 1
    assert metrics["armada_fleet_alertmanager_waiting"] == 0


def test_a_severity_change_while_the_first_post_is_in_flight_resolves_the_old_labels() -> None:
    """Labels are the alert's identity: a change made while the POST carrying the old ones
    has not been answered yet must still resolve them (they may be in Alertmanager)."""
    with FaultyAlertmanager(alerts="slow").running() as manager:
        sender = notifier(manager.url, timeout_s=5.0)
        warm = alarm("t1", kind="joint_overtemp", severity="warning", joint=4, text="61.0 C")
        with NotifierThread(sender):
            sender.update(warm)
            wait_until(lambda: manager.posts == 1, what="the first POST sent")
            sender.update(warm.model_copy(update={"severity": "critical", "text": "71.0 C"}))
            wait_until(lambda: sender.health.queued == 0, timeout_s=10, what="all delivered")
        sent = [(a["labels"]["severity"], a["endsAt"]) for post in manager.posted for a in post]
        resolved_warning = [
            ends for severity, ends in sent if severity == "warning" and ts(ends) <= time.time()
        ]
        assert resolved_warning, sent


# --- bounded answers -------------------------------------------------------------------


def test_a_300_mb_post_answer_is_read_up_to_the_bound_and_the_delivery_counts() -> None:
    with FaultyAlertmanager(alerts="huge").running() as manager:
        sender = notifier(manager.url, timeout_s=30.0)
        with NotifierThread(sender):
            sender.update(alarm("a1"))
            wait_until(lambda: sender.health.sent_total == 1, timeout_s=20, what="delivered")
            time.sleep(0.5)  # whatever the server still gets out after the client closed
            health = sender.health
            assert health.up and health.failed_total == 0 and health.queued == 0
        # The bound plus what the sockets' buffers took: not the 300 MB.
        assert manager.sent_bytes < MAX_ANSWER_BYTES + 16 * 1024 * 1024, manager.sent_bytes


def test_a_300_mb_status_answer_fails_the_probe_without_being_read() -> None:
    with FaultyAlertmanager().running() as manager:
        sender = notifier(manager.url, timeout_s=30.0, probe_interval_s=0.5)
        with NotifierThread(sender):
            wait_until(lambda: sender.health.up, what="probe answered")
            manager.behaviour["GET"] = "huge"
            wait_until(lambda: not sender.health.up, timeout_s=20, what="up 0")
            time.sleep(0.5)  # whatever the server still gets out after the client closed
            assert sender.health.probe_failed_total >= 1
        assert manager.sent_bytes < MAX_ANSWER_BYTES + 16 * 1024 * 1024, manager.sent_bytes


# --- the queue holds state, and never drops a tracked firing alarm for a newer one -------


def test_a_flood_over_queue_limit_never_resolves_a_real_long_running_alarm(
    tmp_path: Path,
) -> None:
    """The issue's case: one real alarm, then 150 fake arms' alarms, ``queue_limit = 100``.

    Firing alerts live in Alertmanager only while re-sent (endsAt = 3 x 0.5 s here): an
    alarm dropped from the queue resolves there 1.5 s later while the fleet still holds it.
    """
    with alertmanager_with_webhook(tmp_path) as (manager, webhook):
        sender = AlertmanagerNotifier(
            url=manager.url,
            fleet_id="fleet-test",
            resend_interval_s=0.5,
            probe_interval_s=0.5,
            queue_limit=100,
        )
        real = alarm("real", arm="arm-real", raised_at=time.time() - 3600)
        fakes = [alarm(f"fake{n:03d}", arm=f"fake{n:03d}") for n in range(150)]
        with NotifierThread(sender):
            sender.update(real)
            wait_until(lambda: manager.active_ids() == {"real"}, what="the real alarm in AM")
            for fake in fakes:
                sender.update(fake)
            assert "real" in {e.id for e in sender.tracked()}
            time.sleep(3.0)  # two endsAt of 1.5 s: a dropped alarm would have resolved
            active = manager.active_ids()
            assert "real" in active and len(active) == 100
            assert webhook.alerts("real", "resolved") == []
            health = sender.health
            assert health.tracked == 100 and health.waiting == 51 and health.dropped_total == 0

            # Room again: 60 fakes clear, and the waiting ones are sent, oldest first.
            for fake in fakes[:60]:
                sender.update(
                    fake.model_copy(update={"state": "cleared", "cleared_at": time.time()})
                )
            expected = {"real"} | {f.id for f in fakes[60:]}
            wait_until(lambda: manager.active_ids() == expected, what="the waiting alarms in AM")
            assert sender.health.waiting == 0
            assert webhook.alerts("real", "resolved") == []
