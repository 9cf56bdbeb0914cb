"""Shared pieces of the tests: the armada command, tools, free ports, configs, Zenoh
subscribers, waiting on conditions, a fast push policy."""

from __future__ import annotations

import json
import os
import shutil
import socket
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import pytest
import zenoh

from gateway.config import GatewayConfig, parse_config
from gateway.push import PushPolicy

#: Arm a1's link sample as a gateway from before the loss fields (issue 19) publishes it.
LINK_WITHOUT_LOSS = (
    b'{"arm":"a1","ts":1.0,"seq":5,"push_state":"streaming","controller_connected":true,'
    b'"push_target":"127.0.0.1:1","last_datagram_ts":1.0,"rate_hz":200.0,"datagrams":5,'
    b'"decode_errors":0,"decode_errors_by_reason":{},"rejected":0,"reassertions":0,'
    b'"reassertions_by_reason":{},"takeovers":0}'
)
#: Push timing short enough for tests: checks twice a second, reconnects within 0.2 s.
FAST = PushPolicy(check_interval_s=0.5, backoff_initial_s=0.05, backoff_max_s=0.2)
#: The Debian package of each tool the tests use.
TOOL_PACKAGES = {
    "promtool": "prometheus",
    "prometheus": "prometheus",
    "prometheus-alertmanager": "prometheus-alertmanager",
    "amtool": "prometheus-alertmanager",
    "systemd-analyze": "systemd",
}


def require_tool(name: str) -> str:
    """The tool's path; skip without it, but fail in CI (``./dev setup`` installs it)."""
    path = shutil.which(name) or shutil.which(name, path="/usr/bin")
    if path is not None:
        return path
    package = TOOL_PACKAGES.get(name, name)
    message = f"{name} not found (Debian package {package!r}; ./dev setup installs it)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message)
    pytest.skip(message)


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def gateway_config(
    arms: list[dict[str, Any]],
    *,
    zenoh_port: int | None = None,
    connect: Sequence[str] = (),
    **sections: Any,
) -> GatewayConfig:
    """A gateway's config: its Zenoh peer listens on 127.0.0.1:zenoh_port, or (``connect``)
    it is a client of those endpoints (a router); arms get udp_port 0, /metrics a free port.
    Any other section is merged over these (or added)."""
    if (zenoh_port is None) == (not connect):
        raise ValueError("gateway_config: give zenoh_port (a listening peer) or connect")
    zenoh_section: dict[str, Any] = (
        {"mode": "client", "connect": list(connect)}
        if connect
        else {"mode": "peer", "listen": [f"tcp/127.0.0.1:{zenoh_port}"]}
    )
    raw: dict[str, Any] = {
        "gateway": {"id": "gw-test"},
        "zenoh": zenoh_section,
        "metrics": {"listen": "127.0.0.1:0"},
        "arms": [{"host": "127.0.0.1", "udp_port": 0, **arm} for arm in arms],
    }
    for name, section in sections.items():
        raw[name] = {**raw.get(name, {}), **section}
    return parse_config(raw, source="<test>")


def listening_peer_config(port: int) -> zenoh.Config:
    """A peer that listens on ``tcp/127.0.0.1:<port>``, where a gateway's workers connect;
    it connects nowhere itself, multicast scouting off."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("connect/endpoints", "[]")
    return conf


def client_config(zenoh_port: int) -> zenoh.Config:
    """A peer that connects to the gateway by its endpoint; multicast scouting off."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{zenoh_port}"]))
    conf.insert_json5("listen/endpoints", "[]")
    return conf


@contextmanager
def zenoh_client(zenoh_port: int) -> Iterator[zenoh.Session]:
    session = zenoh.open(client_config(zenoh_port))
    try:
        yield session
    finally:
        session.close()


class Collector:
    """Collects decoded JSON samples of a subscription (from Zenoh's thread)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.samples: list[tuple[str, dict[str, Any], float]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        body = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.samples.append((str(sample.key_expr), body, time.monotonic()))

    def bodies(self, key_suffix: str = "") -> list[dict[str, Any]]:
        with self._lock:
            return [b for k, b, _ in self.samples if k.endswith(key_suffix)]

    def last(self, key_suffix: str) -> dict[str, Any] | None:
        found = self.bodies(key_suffix)
        return found[-1] if found else None

    def clear(self) -> None:
        with self._lock:
            self.samples.clear()
