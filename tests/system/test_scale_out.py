"""Scale-out past one host, on loopback: two meshed routers, two gateways, one subscriber.

    hall A: sim arm a1 -> gateway gw-a (client) -> router A (config/zenoh/mesh-a.json5)
                                                      ^ | mesh link
    hall B: sim arm b1 -> gateway gw-b (client) -> router B (config/zenoh/mesh-b.json5)
                                                      |
                                       subscriber (client of B): */arm/*/joints

The subscriber sees both halls' arms through its own router; when router A restarts, hall
B keeps streaming, and hall A's arm comes back without anyone restarting a gateway. The
routers are ``armada router`` processes on the shipped mesh configs, with ``--listen``
and ``--connect`` on 127.0.0.1 in place of the documentation addresses.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import zenoh

from armada.contract import keys
from gateway.app import GatewayThread
from gateway.push import PushPolicy
from simulator import ArmSpec, SimulatorThread
from testbed.gateway import free_tcp_port, gateway_config
from testbed.paths import CONFIG
from testbed.waiting import wait_until

ZENOH_CONFIG = CONFIG / "zenoh"
FAST = PushPolicy(check_interval_s=0.5, backoff_initial_s=0.05, backoff_max_s=0.2)
HALLS = ("hall-a", "hall-b")


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@contextmanager
def router(config: str, listen: int, connect: int, logs: Path) -> Iterator[subprocess.Popen[bytes]]:
    """``armada router`` on a mesh config, listening and connecting on loopback only.

    Its output goes to a file (a pipe nobody reads could fill and block it)."""
    command = [
        sys.executable,
        "-m",
        "armada.tools.cli",
        "router",
        "--config",
        str(ZENOH_CONFIG / config),
    ]
    command += ["--listen", endpoint(listen), "--connect", endpoint(connect)]
    log = logs / f"router-{listen}-{time.monotonic_ns()}.log"
    with log.open("wb") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_until(lambda: "listening on" in log.read_text(), 60, f"router {config} started")
        yield process
    finally:
        if process.poll() is None:
            process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5)


def client(port: int) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["{endpoint(port)}"]')
    return conf


def open_client(port: int) -> zenoh.Session:
    """A client of the router on ``port``; retried while the router is still starting."""
    deadline = time.monotonic() + 10
    while True:
        try:
            return zenoh.open(client(port))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


class Arrivals:
    """When each (prefix, arm) last delivered a joints sample (Zenoh's thread writes)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.last: dict[str, float] = {}

    def __call__(self, sample: zenoh.Sample) -> None:
        prefix, _, rest = str(sample.key_expr).partition("/")
        parsed = keys.parse_arm_key(rest)
        assert parsed is not None, sample.key_expr
        with self._lock:
            self.last[f"{prefix}/{parsed[0]}"] = time.monotonic()

    def fresh(self, arm: str, within_s: float = 0.5) -> bool:
        with self._lock:
            seen = self.last.get(arm)
        return seen is not None and time.monotonic() - seen < within_s


def test_one_subscriber_sees_every_arm_of_two_meshed_halls_across_a_router_restart(
    tmp_path: Path,
) -> None:
    port_a, port_b = free_tcp_port(), free_tcp_port()
    specs = [ArmSpec(model="RM65-B"), ArmSpec(model="RM65-B")]
    with ExitStack() as stack:
        routers = {"a": stack.enter_context(router("mesh-a.json5", port_a, port_b, tmp_path))}
        stack.enter_context(router("mesh-b.json5", port_b, port_a, tmp_path))
        sim = stack.enter_context(SimulatorThread(specs, host="127.0.0.1", base_port=0))
        for index, (hall, port) in enumerate(zip(HALLS, (port_a, port_b), strict=True)):
            arm = {"id": f"{hall[-1]}1", "port": sim.arms[index].tcp_port}
            zenoh_section = {"mode": "client", "listen": [], "connect": [endpoint(port)]}
            config = gateway_config(
                [arm], zenoh_port=port, gateway={"id": f"gw-{hall[-1]}"},
                zenoh={**zenoh_section, "key_prefix": hall},
            )  # fmt: skip
            stack.enter_context(GatewayThread(config, policy=FAST))
        session = open_client(port_b)
        stack.callback(session.close)
        seen = Arrivals()
        sub = session.declare_subscriber(keys.arm_selector("joints", prefix="*"), seen)
        stack.callback(sub.undeclare)
        both = ("hall-a/a1", "hall-b/b1")
        wait_until(lambda: all(seen.fresh(arm) for arm in both), 20, "both halls' arms at B")

        routers["a"].terminate()  # router A restarts: hall A is cut off, hall B is not
        assert routers["a"].wait(10) == 0
        wait_until(
            lambda: not seen.fresh("hall-a/a1"), 10, "hall A silent while its router is down"
        )
        wait_until(lambda: seen.fresh("hall-b/b1"), 5, "hall B streaming while router A is down")
        stack.enter_context(router("mesh-a.json5", port_a, port_b, tmp_path))
        wait_until(lambda: seen.fresh("hall-a/a1"), 30, "hall A back after its router restarted")
        wait_until(lambda: seen.fresh("hall-b/b1"), 5, "hall B still streaming")
