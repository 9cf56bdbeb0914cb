"""The exporter end to end: promtool on the exposition, the gateway's /metrics endpoint,
and a real Prometheus scraping a gateway fed by the simulator (all on 127.0.0.1).

promtool and prometheus come from Debian's ``prometheus`` package. Without them these tests
skip, except in CI (``CI=true``) where a missing tool is a failure.
"""

from __future__ import annotations

import gzip
import http.client
import shutil
import socket
import subprocess
import threading
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.openmetrics.exposition import generate_latest as generate_openmetrics
from prometheus_client.openmetrics.parser import text_string_to_metric_families
from prometheus_client.registry import Collector

from armada.contract.protocol import decode_datagram
from armada.runtime.errors import MetricsListenError, ServiceError
from armada.runtime.http import (
    DEFAULT_HTTP_LIMITS,
    GZIP_LEVEL,
    HttpLimits,
    MetricsServer,
    serve_collector,
)
from gateway.metrics import GatewayCollector, build_registry, start_metrics_server
from gateway.monitor import ArmMonitor
from simulator import ArmSpec
from testbed.gateway import require_tool
from testbed.paths import DATA
from testbed.threads import thread_stack
from testbed.waiting import wait_until
from tests.support.datagrams import fed, fixture_bytes, fixture_variant, make_monitor
from tests.support.prometheus import PrometheusServer


def every_fixture_monitors() -> list[ArmMonitor]:
    monitors = [fed(fixture_bytes(p.name), arm_id=p.stem) for p in sorted(DATA.glob("*.json"))]
    odd = fed(fixture_variant("legacy-7dof.json", arm_current_status='état "inconnu"\\'), "odd")
    never = make_monitor("never", host="arm-9.local")
    return [*monitors, odd, never]


# --- the exposition ----------------------------------------------------------------------


def test_promtool_accepts_the_exposition() -> None:
    promtool = require_tool("promtool")
    body = generate_latest(build_registry(every_fixture_monitors()))
    result = subprocess.run(
        [promtool, "check", "metrics"], input=body, capture_output=True, timeout=30, check=False
    )
    findings = (result.stdout + result.stderr).decode()
    assert result.returncode == 0, findings
    assert findings.strip() == "", findings  # no lint warnings either


def test_openmetrics_exposition_parses_back() -> None:
    # Prometheus asks for OpenMetrics first; the library's own parser checks the syntax.
    registry = build_registry(every_fixture_monitors())
    body = generate_openmetrics(registry).decode()  # type: ignore[no-untyped-call]
    parsed = text_string_to_metric_families(body)  # type: ignore[no-untyped-call]
    families = {f.name: f for f in parsed}
    assert families["armada_udp_datagrams"].type == "counter"
    temperatures = [
        s.value
        for s in families["armada_joint_temperature_celsius"].samples
        if s.labels["arm"] == "legacy-7dof"
    ]
    assert temperatures == [33.0, 35.0, 37.0, 36.0, 37.0, 39.0, 37.0]
    odd = [s for s in families["armada_arm_status"].samples if s.labels["arm"] == "odd"]
    assert {s.labels["status"] for s in odd if s.value == 1} == {'état "inconnu"\\'}


# --- the gateway's endpoint --------------------------------------------------------------


def fetch_metrics(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as reply:
        body: bytes = reply.read()
        return body.decode()


def test_gateway_serves_metrics_on_the_bound_port_and_releases_it() -> None:
    with thread_stack([ArmSpec(model="RM65-B", motion=False)]) as running:
        port = running.gateway.metrics_port
        assert port is not None and port > 0
        wait_until(
            lambda: 'armada_arm_up{arm="a1"} 1.0' in fetch_metrics(port), what="arm up on /metrics"
        )
        text = fetch_metrics(port)
        assert 'armada_controller_connected{arm="a1"} 1.0' in text
        assert 'armada_push_state{arm="a1",state="streaming"} 1.0' in text
        assert 'model="RM65-B"' in text  # read from the controller at connect
        assert 'armada_arm_push_period_seconds{arm="a1"} 0.005' in text
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), 1).close()


def test_a_taken_metrics_port_is_a_clear_service_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with (
            pytest.raises(MetricsListenError) as caught,
            thread_stack([ArmSpec(model="RM65-B")], metrics_listen=f"127.0.0.1:{port}"),
        ):
            pass
    assert isinstance(caught.value, ServiceError)  # the shared listener's, as the fleet's
    assert caught.value.port == port
    assert f"127.0.0.1:{port}" in str(caught.value) and "[metrics] listen" in str(caught.value)


# --- a real Prometheus -------------------------------------------------------------------

SCRAPE_CONFIG = """\
global:
  scrape_interval: 1s
  scrape_timeout: 1s
scrape_configs:
  - job_name: armada
    static_configs:
      - targets: ["127.0.0.1:{port}"]
"""


class Prometheus(PrometheusServer):
    """Prometheus scraping one gateway's metrics port."""

    def __init__(self, binary: str, tmp_path: Path, metrics_port: int) -> None:
        super().__init__(binary, tmp_path, SCRAPE_CONFIG.format(port=metrics_port))

    def query(self, promql: str) -> dict[str, float]:
        """Instant query; the values keyed by the ``joint`` label (or "" without one)."""
        return {r["metric"].get("joint", ""): float(r["value"][1]) for r in self.results(promql)}


def test_prometheus_scrapes_joint_temperatures_and_sees_the_arm_go_stale(
    tmp_path: Path,
) -> None:
    binary = require_tool("prometheus")
    spec = ArmSpec(model="RM75-6F", firmware="current", motion=False)
    with thread_stack([spec]) as running:
        sim, gateway = running.sim, running.gateway
        assert gateway.metrics_port is not None
        prometheus = Prometheus(binary, tmp_path, gateway.metrics_port)
        try:
            wait_until(prometheus.ready, timeout_s=15, what="prometheus ready")
            temperatures = 'armada_joint_temperature_celsius{arm="a1"}'
            wait_until(lambda: len(prometheus.query(temperatures)) == 7, what="7 temperatures")
            sent = sim.arms[0].last_datagram
            assert sent is not None
            expected = decode_datagram(sent).joints.temperature_c
            got = prometheus.query(temperatures)
            assert [got[str(j)] for j in range(1, 8)] == expected
            assert prometheus.query('armada_arm_up{arm="a1"}') == {"": 1.0}

            sim.inject(0, "stop_push")
            wait_until(
                lambda: prometheus.query('armada_arm_up{arm="a1"}') == {"": 0.0},
                what="armada_arm_up 0",
            )
            # The series left the scrape: Prometheus marks it stale, the query finds nothing.
            wait_until(lambda: prometheus.query(temperatures) == {}, what="temperatures stale")
            datagrams = prometheus.query('armada_udp_datagrams_total{arm="a1"}')
            assert datagrams[""] > 0  # counters stay
            info = prometheus.query('armada_arm_info{arm="a1",dof="7",firmware_format="current"}')
            assert info == {"": 1.0}
        finally:
            prometheus.stop()


def test_openmetrics_requests_get_the_cheaper_text_format() -> None:
    """Prometheus asks for OpenMetrics first; the exporter answers in text format 0.0.4."""
    server = start_metrics_server([], host="127.0.0.1", port=0)
    try:
        request = urllib.request.Request(
            f"http://127.0.0.1:{server.port}/metrics",
            headers={"Accept": "application/openmetrics-text; version=1.0.0,text/plain;q=0.5"},
        )
        with urllib.request.urlopen(request, timeout=5) as response:
            content_type = response.headers["Content-Type"]
            body = response.read().decode()
    finally:
        server.close()
    assert content_type.startswith("text/plain")
    assert "# EOF" not in body


# --- the endpoint under hostile or heavy load ----------------------------------------------


@contextmanager
def served(limits: HttpLimits | None = None) -> Iterator[MetricsServer]:
    """The exporter of one fed arm on 127.0.0.1 (default limits unless given)."""
    monitors = [fed(fixture_bytes("legacy-7dof.json"))]
    if limits is None:
        server = start_metrics_server(monitors, host="127.0.0.1", port=0)
    else:
        server = serve_collector(
            GatewayCollector(monitors), host="127.0.0.1", port=0, limits=limits
        )
    try:
        yield server
    finally:
        server.close()


def scrape(port: int, timeout_s: float = 5.0) -> tuple[int, str, float]:
    """Status, body and seconds taken of one GET /metrics."""
    started = time.monotonic()
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout_s)
    try:
        connection.request("GET", "/metrics")
        response = connection.getresponse()
        body = response.read().decode()
    finally:
        connection.close()
    return response.status, body, time.monotonic() - started


def idle_connections(port: int, count: int) -> list[socket.socket]:
    return [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(count)]


def closed_by_server(sock: socket.socket, within_s: float) -> bool:
    """True when the server closes ``sock`` (EOF or reset) within ``within_s``."""
    sock.settimeout(within_s)
    try:
        return sock.recv(1024) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def test_200_half_open_connections_hold_no_thread_and_a_scrape_still_answers() -> None:
    with served() as server:
        assert scrape(server.port)[0] == 200  # the render threads exist from here on
        baseline = threading.active_count()
        idle = idle_connections(server.port, 200)
        partial = idle_connections(server.port, 20)
        for sock in partial:  # a request line, then nothing: a slow or stuck client
            sock.sendall(b"GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        try:
            time.sleep(0.3)  # let the server accept them all
            status, body, took_s = scrape(server.port)
            assert status == 200 and 'armada_arm_up{arm="a1"} 1.0' in body
            assert took_s < 1.0, f"a scrape took {took_s:.2f} s behind 220 idle connections"
            assert threading.active_count() <= baseline
            # Closed by the server once the request timeout has passed, not held forever.
            deadline_s = DEFAULT_HTTP_LIMITS.request_timeout_s + 3.0
            started = time.monotonic()
            for sock in idle + partial:
                left_s = max(0.1, deadline_s - (time.monotonic() - started))
                assert closed_by_server(sock, left_s), "an idle connection was kept open"
            assert threading.active_count() <= baseline
        finally:
            for sock in idle + partial:
                sock.close()
        assert scrape(server.port)[0] == 200


def test_200_concurrent_scrapes_all_succeed() -> None:
    with served() as server:
        start = threading.Barrier(200)

        def one(_: int) -> tuple[int, str, float]:
            start.wait(timeout=10)
            return scrape(server.port, timeout_s=10.0)

        with ThreadPoolExecutor(max_workers=200) as pool:
            results = list(pool.map(one, range(200)))
    assert [status for status, _, _ in results] == [200] * 200
    assert all('armada_arm_up{arm="a1"} 1.0' in body for _, body, _ in results)
    slowest_s = max(took_s for _, _, took_s in results)
    assert slowest_s < 5.0, f"slowest of 200 concurrent scrapes: {slowest_s:.2f} s"


def test_the_listen_backlog_is_a_normal_one() -> None:
    ss = shutil.which("ss")
    if ss is None:
        pytest.skip("ss (iproute2) not found")
    with served() as server:
        listing = subprocess.run(
            [ss, "-ltnH", f"sport = :{server.port}"], capture_output=True, text=True, check=True
        ).stdout.split()
    # State Recv-Q Send-Q Local Peer: for a listening socket Send-Q is the backlog.
    assert listing[0] == "LISTEN"
    assert int(listing[2]) == DEFAULT_HTTP_LIMITS.backlog >= 128


def test_a_request_trickling_in_is_closed_at_the_request_timeout() -> None:
    with served(HttpLimits(request_timeout_s=1.0)) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as sock:
            started = time.monotonic()
            closed = False
            for byte in b"GET /metrics HTTP/1.1\r\nHost: x\r\n":  # one byte every 0.2 s
                try:
                    sock.sendall(bytes([byte]))
                except (BrokenPipeError, ConnectionResetError):
                    closed = True
                    break
                time.sleep(0.2)
            closed = closed or closed_by_server(sock, 2.0)
            took_s = time.monotonic() - started
        assert closed and 0.9 < took_s < 3.0, took_s
        assert scrape(server.port)[0] == 200


def test_over_the_connection_limit_the_oldest_idle_connection_makes_room() -> None:
    with served(HttpLimits(max_connections=10, request_timeout_s=30.0)) as server:
        idle = idle_connections(server.port, 10)
        try:
            time.sleep(0.3)
            status, _, took_s = scrape(server.port)
            assert status == 200 and took_s < 1.0
            assert closed_by_server(idle[0], 2.0)  # the oldest one went
            assert not closed_by_server(idle[-1], 0.2)  # the newest ones stay
        finally:
            for sock in idle:
                sock.close()


def raw_exchange(port: int, request: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.sendall(request)
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    return reply


def test_a_bad_or_oversized_request_gets_a_clear_status() -> None:
    with served() as server:
        huge = b"GET /metrics HTTP/1.1\r\nX-Junk: " + b"j" * 10_000 + b"\r\n\r\n"
        assert raw_exchange(server.port, huge).startswith(b"HTTP/1.1 431 ")
        assert raw_exchange(server.port, b"HELLO\r\n\r\n").startswith(b"HTTP/1.1 400 ")
        reply = raw_exchange(server.port, b"POST /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
        assert reply.startswith(b"HTTP/1.1 405 ")


def test_gzip_is_served_when_asked() -> None:
    with served() as server:
        connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
        connection.request("GET", "/metrics", headers={"Accept-Encoding": "gzip"})
        response = connection.getresponse()
        compressed = response.read()
        body = gzip.decompress(compressed).decode()
        connection.close()
    assert response.getheader("Content-Encoding") == "gzip"
    assert 'armada_arm_up{arm="a1"} 1.0' in body
    # the header's XFL byte: 4 = the fastest level (metrics.GZIP_LEVEL), 2 = level 9
    assert GZIP_LEVEL == 1 and compressed[8] == 4


class _FleetLike(Collector):
    def collect(self) -> Iterator[Metric]:
        yield GaugeMetricFamily("fleet_example_up", "A collector other than the gateway's", 1.0)


def test_the_server_serves_any_collector() -> None:
    server = serve_collector(_FleetLike(), host="127.0.0.1", port=0)
    try:
        status, body, _ = scrape(server.port)
    finally:
        server.close()
    assert status == 200 and "fleet_example_up 1.0" in body
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", server.port), 1).close()


class _Big(Collector):
    """About 2 MB of exposition: far more than a socket's send buffer."""

    def collect(self) -> Iterator[Metric]:
        family = GaugeMetricFamily("big_series", "Many samples", labels=["n"])
        for n in range(40_000):
            family.add_metric([f"{n:08d}"], float(n))
        yield family


def test_a_large_response_arrives_whole() -> None:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_Big())
    expected = generate_latest(registry).decode()
    server = serve_collector(registry, host="127.0.0.1", port=0)
    try:
        fast = scrape(server.port, timeout_s=20.0)
        with socket.socket() as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 65536)  # a small window
            sock.settimeout(20)
            sock.connect(("127.0.0.1", server.port))
            sock.sendall(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
            time.sleep(0.5)  # a slow reader: the server's buffers fill up first
            reply = b""
            while chunk := sock.recv(65536):
                reply += chunk
    finally:
        server.close()
    assert len(expected) > 1_000_000
    assert fast[0] == 200 and fast[1] == expected
    assert reply.partition(b"\r\n\r\n")[2].decode() == expected
