"""TLS and basic auth on the metrics endpoints, from an exporter-toolkit web config file.

The certificates come from the site CA of ``armada.tools.certs`` (made at test time): a server
certificate for 127.0.0.1 and a client certificate for Prometheus. The gateway's
collector (fed a fixture datagram) and the fleet's are served by the real HTTP server
and scraped by a real Prometheus over TLS, with a client certificate and basic auth;
wrong passwords, missing client certificates and plain HTTP are refused.
"""

from __future__ import annotations

import logging
import socket
import ssl
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from armada.runtime.errors import ConfigError, WebConfigError
from armada.runtime.http import HttpLimits, MetricsServer, serve_collector
from armada.runtime.webconfig import load_web_config
from armada.tools.certs import hash_password, init_site
from fleet.config import parse_fleet_config
from fleet.metrics import FleetCollector
from gateway.config import parse_config
from gateway.metrics import GatewayCollector, start_metrics_server
from testbed.gateway import require_tool
from testbed.waiting import wait_until
from tests.support.datagrams import fed, fixture_bytes
from tests.support.prometheus import PrometheusServer

USER, PASSWORD = "prometheus", "s3cret"


@dataclass(frozen=True)
class Certs:
    directory: Path
    ca: Path
    server_cert: Path
    server_key: Path
    client_cert: Path
    client_key: Path


def make_certs(directory: Path) -> Certs:
    """The metrics files of ``armada certs init --metrics-host 127.0.0.1``."""
    init_site(directory, metrics_hosts=["127.0.0.1"])
    return Certs(
        directory,
        directory / "ca.pem",
        directory / "metrics.pem",
        directory / "metrics.key",
        directory / "prometheus.pem",
        directory / "prometheus.key",
    )


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Certs:
    return make_certs(tmp_path_factory.mktemp("certs"))


def web_config_text(
    *, client_auth: str = "RequireAndVerifyClientCert", users: dict[str, str] | None = None
) -> str:
    """A web config relative to the certs directory (as exporter-toolkit resolves it)."""
    users = {USER: hash_password(PASSWORD.encode())} if users is None else users
    lines = [
        "tls_server_config:",
        "  cert_file: metrics.pem",
        "  key_file: metrics.key",
        f"  client_auth_type: {client_auth}",
        "  client_ca_file: ca.pem",
    ]
    if users:
        lines.append("basic_auth_users:")
        lines += [f"  {user}: {hashed}" for user, hashed in users.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def web_config(certs: Certs) -> Path:
    path = certs.directory / "web.yml"
    path.write_text(web_config_text())
    return path


@contextmanager
def gateway_endpoint(web_config: Path, limits: HttpLimits | None = None) -> Iterator[MetricsServer]:
    """The gateway's collector on one fed arm, as the gateway starts it (or with ``limits``)."""
    monitors = [fed(fixture_bytes("legacy-7dof.json"))]
    if limits is None:
        server = start_metrics_server(monitors, host="127.0.0.1", port=0, web_config=web_config)
    else:
        collector = GatewayCollector(monitors)
        server = serve_collector(
            collector, host="127.0.0.1", port=0, limits=limits, web_config=web_config
        )
    try:
        yield server
    finally:
        server.close()


@contextmanager
def fleet_endpoint(web_config: Path) -> Iterator[MetricsServer]:
    server = serve_collector(
        FleetCollector(lambda: None), host="127.0.0.1", port=0, web_config=web_config
    )
    try:
        yield server
    finally:
        server.close()


def replace_text(path: Path, text: str) -> None:
    """Change a file at once (as an operator's mv would), never half-written."""
    temporary = path.with_suffix(".tmp")
    temporary.write_text(text)
    temporary.replace(path)


def client_context(certs: Certs, *, with_cert: bool = True) -> ssl.SSLContext:
    context = ssl.create_default_context(cafile=certs.ca)
    if with_cert:
        context.load_cert_chain(certs.client_cert, certs.client_key)
    return context


def scrape(
    port: int, context: ssl.SSLContext, auth: tuple[str, str] | None = (USER, PASSWORD)
) -> httpx.Response:
    with httpx.Client(verify=context, timeout=5) as client:
        return client.get(f"https://127.0.0.1:{port}/metrics", auth=auth)


# --- a real Prometheus ------------------------------------------------------------------------


def _job(name: str, port: int, certs: Certs, *, password: str, client_cert: bool) -> str:
    tls = [f"      ca_file: {certs.ca}"]
    if client_cert:
        tls += [f"      cert_file: {certs.client_cert}", f"      key_file: {certs.client_key}"]
    return "\n".join(
        [
            f"  - job_name: {name}",
            "    scheme: https",
            "    tls_config:",
            *tls,
            "    basic_auth:",
            f"      username: {USER}",
            f"      password: {password}",
            "    static_configs:",
            f'      - targets: ["127.0.0.1:{port}"]',
        ]
    )


class Prometheus(PrometheusServer):
    """Prometheus with the given scrape jobs, scraping every second."""

    def __init__(self, binary: str, directory: Path, jobs: list[str]) -> None:
        header = "global:\n  scrape_interval: 1s\n  scrape_timeout: 1s\nscrape_configs:\n"
        super().__init__(binary, directory, header + "\n".join(jobs) + "\n")

    def query(self, promql: str) -> list[float]:
        return [float(r["value"][1]) for r in self.results(promql)]


def test_prometheus_scrapes_gateway_and_fleet_over_tls_with_client_cert_and_basic_auth(
    certs: Certs, web_config: Path, tmp_path: Path
) -> None:
    binary = require_tool("prometheus")
    with gateway_endpoint(web_config) as gateway, fleet_endpoint(web_config) as fleet:
        assert gateway.tls and fleet.tls
        jobs = [
            _job("gateway", gateway.port, certs, password=PASSWORD, client_cert=True),
            _job("fleet", fleet.port, certs, password=PASSWORD, client_cert=True),
            _job("wrong-password", gateway.port, certs, password="nope", client_cert=True),
            _job("no-client-cert", gateway.port, certs, password=PASSWORD, client_cert=False),
        ]
        prometheus = Prometheus(binary, tmp_path, jobs)
        try:
            wait_until(prometheus.ready, 15, "prometheus ready")

            def all_scraped() -> bool:
                found = prometheus.targets()
                return len(found) == len(jobs) and all(h != "unknown" for h, _ in found.values())

            wait_until(all_scraped, 15, "a scrape of every job")
            targets = prometheus.targets()
            assert targets["gateway"] == ("up", ""), targets
            assert targets["fleet"] == ("up", ""), targets
            assert targets["wrong-password"][0] == "down"
            assert "401" in targets["wrong-password"][1]
            assert targets["no-client-cert"][0] == "down"
            temperatures = 'armada_joint_temperature_celsius{job="gateway",arm="a1"}'
            wait_until(lambda: len(prometheus.query(temperatures)) == 7, 10, "7 temperatures")
            assert prometheus.query('armada_fleet_up{job="fleet"}') == [0.0]
        finally:
            prometheus.stop()


def test_init_writes_a_web_config_that_requires_a_client_certificate(certs: Certs) -> None:
    generated = load_web_config(certs.directory / "web-config.yml")
    assert generated.client_auth_type == "RequireAndVerifyClientCert"
    assert not generated.auth_required
    with gateway_endpoint(certs.directory / "web-config.yml") as server:
        assert scrape(server.port, client_context(certs), None).status_code == 200
        with pytest.raises(httpx.TransportError):
            scrape(server.port, client_context(certs, with_cert=False), None)


# --- what is refused ---------------------------------------------------------------------------


def test_wrong_password_unknown_user_and_no_credentials_get_401(
    certs: Certs, web_config: Path
) -> None:
    with gateway_endpoint(web_config) as server:
        context = client_context(certs)
        good = scrape(server.port, context)
        assert good.status_code == 200
        assert 'armada_arm_up{arm="a1"} 1.0' in good.text
        for auth in ((USER, "nope"), ("mallory", PASSWORD), None, (USER, "x" * 100)):
            refused = scrape(server.port, context, auth)
            assert refused.status_code == 401, auth
            assert refused.headers["www-authenticate"] == 'Basic realm="armada"'
            assert "armada_" not in refused.text


def test_no_client_certificate_or_plain_http_gets_no_metrics(
    certs: Certs, web_config: Path
) -> None:
    with gateway_endpoint(web_config) as server:
        with pytest.raises(httpx.TransportError):  # the handshake (or the first read) fails
            scrape(server.port, client_context(certs, with_cert=False))
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as plain:
            plain.sendall(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
            received = b""
            while chunk := plain.recv(4096):
                received += chunk
        assert b"armada_" not in received
        assert scrape(server.port, client_context(certs)).status_code == 200


def test_an_idle_tls_connection_is_closed_after_the_request_timeout(
    certs: Certs, web_config: Path
) -> None:
    limits = HttpLimits(request_timeout_s=0.5)
    with gateway_endpoint(web_config, limits=limits) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as idle:
            started = time.monotonic()
            assert idle.recv(1) == b""  # closed by the server, no handshake ever sent
            assert time.monotonic() - started < 3
        assert scrape(server.port, client_context(certs)).status_code == 200


def test_tls_without_basic_auth_and_optional_client_certs(certs: Certs) -> None:
    path = certs.directory / "web-optional.yml"
    path.write_text(web_config_text(client_auth="VerifyClientCertIfGiven", users={}))
    with gateway_endpoint(path) as server:
        assert scrape(server.port, client_context(certs, with_cert=False), None).status_code == 200
        assert scrape(server.port, client_context(certs), None).status_code == 200


def test_changed_files_are_picked_up_and_a_broken_change_keeps_the_last_good_one(
    certs: Certs, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = certs.directory / "web-rolling.yml"
    path.write_text(web_config_text())
    with gateway_endpoint(path) as server:
        context = client_context(certs)
        assert scrape(server.port, context).status_code == 200
        replace_text(path, web_config_text(users={USER: hash_password(b"rolled")}))
        assert scrape(server.port, context).status_code == 401
        assert scrape(server.port, context, (USER, "rolled")).status_code == 200
        with caplog.at_level(logging.WARNING, logger="armada.runtime.webconfig"):
            replace_text(path, "tls_server_config: [not, a, mapping]\n")
            assert scrape(server.port, context, (USER, "rolled")).status_code == 200
            assert scrape(server.port, context, (USER, "rolled")).status_code == 200
        refusals = [r for r in caplog.records if "last good one" in r.getMessage()]
        assert len(refusals) == 1  # once per change, not per connection


# --- configuration ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("tls_server_config:\n  cert_file: metrics.pem\n", "cert_file and key_file"),
        (
            "tls_server_config:\n  cert_file: metrics.pem\n  key_file: metrics.key\n"
            "  client_auth_type: RequireAnyClientCert\n",
            "does not verify the certificate",
        ),
        (
            "tls_server_config:\n  cert_file: metrics.pem\n  key_file: metrics.key\n"
            "  client_auth_type: RequireAndVerifyClientCert\n",
            "client_ca_file: required",
        ),
        (
            "tls_server_config:\n  cert_file: metrics.pem\n  key_file: ca.pem\n",
            "cannot load the certificate and key",
        ),
        (
            "tls_server_config:\n  cert_file: metrics.pem\n  key_file: metrics.key\n"
            "  cipher_suites: [TLS_AES_128_GCM_SHA256]\n",
            "tls_server_config.cipher_suites: not supported",
        ),
        ("http_server_config:\n  http2: true\n", "http_server_config: not supported"),
        ("basic_auth_users:\n  alice: plaintext\n", "expected a bcrypt hash"),
        ("basic_auth_users: [alice]\n", "expected a mapping"),
        ("tls_server_config: {min_version: TLS9}\n", "cert_file and key_file"),
        (": : :\n", "invalid YAML"),
    ],
)
def test_bad_web_configs_are_refused_naming_the_key(certs: Certs, text: str, message: str) -> None:
    path = certs.directory / "bad.yml"
    path.write_text(text)
    with pytest.raises(WebConfigError, match=message):
        load_web_config(path)


def test_web_config_is_checked_with_the_gateway_and_fleet_configs(
    certs: Certs, web_config: Path, tmp_path: Path
) -> None:
    arms = [{"id": "a1", "host": "127.0.0.1"}]
    config = parse_config(
        {"metrics": {"web_config": web_config.name}, "arms": arms}, base_dir=certs.directory
    )
    assert config.metrics.web_config == web_config
    fleet = parse_fleet_config(
        {"journal": {"path": str(tmp_path / "j.sqlite3")}, "metrics": {"web_config": ""}}
    )
    assert fleet.metrics.web_config is None
    bad = certs.directory / "bad-auth.yml"
    bad.write_text("basic_auth_users:\n  alice: plaintext\n")
    with pytest.raises(ConfigError, match=r"metrics\.web_config: .*expected a bcrypt hash"):
        parse_config({"metrics": {"web_config": str(bad)}, "arms": arms})
    with pytest.raises(ConfigError, match=r"metrics\.web_config: .*cannot read the file"):
        parse_fleet_config(
            {"journal": {"path": str(tmp_path / "j.sqlite3")}, "metrics": {"web_config": "no.yml"}},
            base_dir=tmp_path,
        )


def test_listening_beyond_loopback_without_tls_warns_once(
    certs: Certs, web_config: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Binding the wildcard sends nothing anywhere; the server is closed at once.
    def warnings_for(host: str, web: Path | None) -> list[str]:
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="gateway.metrics"):
            server = serve_collector(
                FleetCollector(lambda: None), host=host, port=0, web_config=web
            )
            server.close()
        return [r.getMessage() for r in caplog.records if "without TLS" in r.getMessage()]

    auth_only = certs.directory / "auth-only.yml"
    auth_only.write_text(f"basic_auth_users:\n  {USER}: {hash_password(PASSWORD.encode())}\n")
    assert len(warnings_for("0.0.0.0", None)) == 1
    assert "basic auth passwords" in warnings_for("0.0.0.0", auth_only)[0]
    assert warnings_for("0.0.0.0", web_config) == []
    assert warnings_for("127.0.0.1", None) == []
    assert warnings_for("localhost", None) == []
