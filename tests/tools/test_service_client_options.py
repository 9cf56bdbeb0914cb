"""``armada gateway`` and ``armada fleet`` take the client options every tool takes
(``--connect``, ``--zenoh-config``, ``--key-prefix``), set over their config's [zenoh] table:
the command line wins.

The processes run against a site made by ``armada certs init`` (mutual TLS, key prefix
``plant-7``) whose configs point at a dead endpoint, with no prefix and no role file: they
can only join the site by what their command line says.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from testbed.configs import write_toml
from testbed.fleet import fleet_raw_config, secured_site, site_router
from testbed.gateway import free_tcp_port
from testbed.processes import (
    START_TIMEOUT_S,
    ArmadaProcess,
    RouterProcess,
    run_armada,
    wait_for_line,
)
from testbed.waiting import wait_until

PREFIX = "plant-7"
TOOL_TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return secured_site(tmp_path_factory.mktemp("site"), prefix=PREFIX)


@pytest.fixture(scope="module")
def router(site: Path) -> Iterator[ArmadaProcess]:
    with site_router(site) as process:
        yield process


def site_endpoint(site: Path) -> str:
    """The site router's TLS endpoint, as its role files give it."""
    conf = zenoh.Config.from_file(str(site / "reader.json5"))
    endpoints: list[str] = json.loads(conf.get_json("connect/endpoints"))
    return endpoints[0]


def dead_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_tcp_port()}"


def fleet_toml(tmp: Path, *, connect: list[str]) -> Path:
    raw = fleet_raw_config(tmp / "journal.sqlite3", connect=connect)
    return write_toml(tmp / "fleet.toml", raw)


def gateway_toml(tmp: Path, *, connect: list[str]) -> Path:
    """One arm whose controller is not there: the gateway still publishes its link."""
    raw = {
        "gateway": {"id": "gw-options"},
        "zenoh": {"mode": "client", "connect": connect},
        "metrics": {"listen": "127.0.0.1:0"},
        "arms": [{"id": "g1", "host": "127.0.0.1", "port": free_tcp_port(), "udp_port": 0}],
    }
    return write_toml(tmp / "gateway.toml", raw)


def site_options(site: Path, role: str) -> list[str]:
    return [
        "--connect", site_endpoint(site),
        "--zenoh-config", str(site / f"{role}.json5"),
        "--key-prefix", PREFIX,
    ]  # fmt: skip


def test_the_services_join_a_site_by_their_command_line(
    site: Path, router: ArmadaProcess, tmp_path: Path
) -> None:
    """Both configs connect to a dead endpoint with no TLS and no prefix: the fleet service
    answers ``armada alarms`` on the site, and a site reader gets the gateway's arm link."""
    fleet = ArmadaProcess(
        ["fleet", "--config", str(fleet_toml(tmp_path, connect=[dead_endpoint()])),
         *site_options(site, "fleet")]
    )  # fmt: skip
    gateway = ArmadaProcess(
        ["gateway", "--config", str(gateway_toml(tmp_path, connect=[dead_endpoint()])),
         *site_options(site, "gateway")]
    )  # fmt: skip
    try:
        wait_for_line(fleet, "watching", START_TIMEOUT_S)
        wait_for_line(gateway, " serving ", START_TIMEOUT_S)
        links: list[zenoh.Sample] = []
        seen = threading.Event()

        def on_link(sample: zenoh.Sample) -> None:
            links.append(sample)
            seen.set()

        conf = zenoh.Config.from_file(str(site / "reader.json5"))
        with zenoh.open(conf) as reader:
            reader.declare_subscriber(f"{PREFIX}/arm/g1/link", on_link)
            wait_until(seen.is_set, START_TIMEOUT_S, "the gateway's g1 link on the site")
        assert json.loads(links[0].payload.to_bytes())["arm"] == "g1"

        listed = run_armada(
            "alarms", "--json", "--zenoh-config", str(site / "reader.json5"),
            "--key-prefix", PREFIX, timeout_s=TOOL_TIMEOUT_S,
        )  # fmt: skip
        assert listed.returncode == 0, listed.stderr  # 3: no fleet service on the site
        assert json.loads(listed.stdout) == []
    finally:
        fleet.kill()
        gateway.kill()


def test_the_command_line_wins_over_the_config(tmp_path: Path) -> None:
    """``--check`` shows the session the service would open: the command line's endpoints,
    not the file's; a service that opens it connects there (a plain router, no TLS)."""
    dead = dead_endpoint()
    config = fleet_toml(tmp_path, connect=[dead])
    with_router = RouterProcess()
    try:
        checked = run_armada(
            "fleet", "--config", str(config), "--connect", with_router.endpoint, "--check"
        )
        assert checked.returncode == 0, checked.stderr
        assert f"zenoh client ({with_router.endpoint})" in checked.stdout
        assert dead not in checked.stdout

        gateway = gateway_toml(tmp_path, connect=[dead])
        checked = run_armada(
            "gateway", "--config", str(gateway), "--connect", with_router.endpoint, "--check"
        )
        assert checked.returncode == 0, checked.stderr
        fleet = ArmadaProcess(["fleet", "--config", str(config), "--connect", with_router.endpoint])
        try:
            wait_for_line(fleet, "watching", START_TIMEOUT_S)
            listed = run_armada("alarms", "--json", "--connect", with_router.endpoint)
            assert listed.returncode == 0, listed.stderr  # 3: the service is not there
        finally:
            fleet.kill()
    finally:
        with_router.kill()


@pytest.mark.parametrize("service", ["fleet", "gateway"])
def test_a_bad_option_is_refused_naming_the_command_line(service: str, tmp_path: Path) -> None:
    make = fleet_toml if service == "fleet" else gateway_toml
    config = make(tmp_path, connect=[dead_endpoint()])
    missing = tmp_path / "no-such.json5"
    done = run_armada(service, "--config", str(config), "--zenoh-config", str(missing), "--check")
    assert done.returncode == 2, done.stderr
    assert "with --zenoh-config from the command line" in done.stderr
    assert str(missing) in done.stderr
    bad = run_armada(service, "--config", str(config), "--key-prefix", "a/*", "--check")
    assert bad.returncode == 2
    assert "'*', '$', '?' and '#' are not allowed" in bad.stderr


@pytest.mark.parametrize("service", ["fleet", "gateway"])
def test_help_says_the_command_line_wins(service: str) -> None:
    done = run_armada(service, "--help")
    assert done.returncode == 0, done.stderr
    text = " ".join(done.stdout.split())
    for option in ("--connect", "--zenoh-config", "--key-prefix"):
        assert option in text
    assert "the command line wins" in text
    assert "replaces [zenoh] connect" in text
