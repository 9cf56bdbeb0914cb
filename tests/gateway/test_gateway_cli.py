"""``armada gateway`` as a process: config errors, --check, clean shutdown on signals."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from armada.contract.protocol.framing import MAX_LINE_BYTES
from armada.runtime import native
from gateway.app import GatewayThread
from gateway.push import PushPolicy
from simulator import ArmSpec, SimulatorThread
from testbed.gateway import Collector, free_tcp_port, gateway_config, zenoh_client
from testbed.processes import ARMADA
from testbed.waiting import wait_until
from tests.support.controller import FakeController


def write_config(
    path: Path, *, arm_port: int, zenoh_port: int, extra: str = "", gateway: str = ""
) -> Path:
    path.write_text(
        f"""
[gateway]
id = "gw-cli"
{gateway}
[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:{zenoh_port}"]
[metrics]
listen = "127.0.0.1:0"
[[arms]]
id = "a1"
host = "127.0.0.1"
port = {arm_port}
udp_port = 0
{extra}
"""
    )
    return path


def test_check_accepts_a_valid_config(tmp_path: Path) -> None:
    config = write_config(tmp_path / "gw.toml", arm_port=18080, zenoh_port=17447)
    done = subprocess.run(
        [*ARMADA, "gateway", "--check", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "valid" in done.stdout and "a1" in done.stdout


@pytest.mark.parametrize(
    ("extra", "key"),
    [
        ('[[arms]]\nid = "a1"\nhost = "127.0.0.1"\n', "arms[1].id"),
        ("udpport = 1\n", "udpport"),
        ('report_ip = "not an address"\n', "report_ip"),
    ],
    ids=["duplicate-id", "unknown-key", "bad-address"],
)
@pytest.mark.parametrize("check", [True, False], ids=["check", "run"])
def test_a_bad_config_exits_2_naming_the_key(
    tmp_path: Path, extra: str, key: str, check: bool
) -> None:
    config = write_config(tmp_path / "gw.toml", arm_port=18080, zenoh_port=17447, extra=extra)
    args = [*ARMADA, "gateway", "--config", str(config)] + (["--check"] if check else [])
    done = subprocess.run(args, capture_output=True, text=True, timeout=30, check=False)
    assert done.returncode == 2
    assert key in done.stderr
    assert str(config) in done.stderr


def test_a_missing_config_file_exits_2(tmp_path: Path) -> None:
    done = subprocess.run(
        [*ARMADA, "gateway", "--config", str(tmp_path / "nope.toml")],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert done.returncode == 2
    assert "nope.toml" in done.stderr


@pytest.mark.parametrize(
    ("loop", "said"), [("auto", "uvloop 0."), ("asyncio", "asyncio\n")], ids=["uvloop", "asyncio"]
)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_stops_the_gateway_cleanly_within_2s(
    tmp_path: Path, sig: signal.Signals, loop: str, said: str
) -> None:
    """On either event loop (``[gateway] event_loop``), which the log names."""
    zenoh_port = free_tcp_port()
    with SimulatorThread([ArmSpec(model="RM65-B")], host="127.0.0.1", base_port=0) as sim:
        config = write_config(
            tmp_path / "gw.toml",
            arm_port=sim.arms[0].tcp_port,
            zenoh_port=zenoh_port,
            gateway=f'event_loop = "{loop}"',
        )
        proc = subprocess.Popen(
            [*ARMADA, "gateway", "--config", str(config)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            time.sleep(0.5)  # the gateway's peer must be listening before we connect
            got = Collector()
            with zenoh_client(zenoh_port) as session:
                sub = session.declare_subscriber("arm/a1/**", got)
                wait_until(
                    lambda: got.last("/joints"), timeout_s=20, what="joints from the process"
                )
                alive = list(session.liveliness().get("arm/a1/alive", timeout=2.0))
                assert [str(r.ok.key_expr) for r in alive if r.ok is not None] == ["arm/a1/alive"]
                started = time.monotonic()
                proc.send_signal(sig)
                code = proc.wait(timeout=5)
                elapsed = time.monotonic() - started
                sub.undeclare()
        finally:
            if proc.poll() is None:
                proc.kill()
            _, stderr = proc.communicate(timeout=5)
    assert code == 0, stderr
    assert elapsed < 2.0, f"stopped after {elapsed:.2f}s"
    assert "push connecting -> configuring" in stderr
    assert "-> streaming" in stderr
    assert "gateway gw-cli stopped" in stderr
    assert f"event loop {said}" in stderr
    assert f"hot path {native.describe(native.status())}" in stderr  # compiled, in CI


class LongLineController(FakeController):
    """Answers every command with a line over the 64 KiB limit."""

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        try:
            await reader.readuntil(b"\r\n")
            writer.write(b'{"state":"arm_software_info","x":"' + b"x" * MAX_LINE_BYTES + b'"}\r\n')
            await writer.drain()
            await reader.read()  # until the gateway resets the connection
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            writer.close()


class RacedController(FakeController):
    """Accepts every set_realtime_push, but another tool's target is what get reports.

    This is what the gateway sees when another tool takes the push between its set and
    its verifying get.
    """

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        other = {"cycle": 1, "enable": True, "port": 9, "ip": "127.0.0.1", "custom": {}}
        try:
            while line := await reader.readuntil(b"\r\n"):
                name = json.loads(line)["command"]
                if name == "set_realtime_push":
                    reply: dict[str, object] = {"command": name, "state": True}
                elif name == "get_realtime_push":
                    reply = {"command": name, **other}
                else:
                    reply = {"state": "arm_software_info", "Product_version": "RM65-B"}
                writer.write(json.dumps(reply).encode() + b"\r\n")
                await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            writer.close()


@pytest.fixture
def long_line_controller() -> Iterator[LongLineController]:
    with LongLineController() as controller:
        yield controller


def test_a_reply_line_over_64k_resets_the_connection_and_is_counted(
    long_line_controller: LongLineController,
) -> None:
    config = gateway_config(
        [{"id": "a1", "port": long_line_controller.port}], zenoh_port=free_tcp_port()
    )
    policy = PushPolicy(backoff_initial_s=0.05, backoff_max_s=0.1)
    with GatewayThread(config, policy=policy) as gateway:
        monitor = gateway.arms["a1"].monitor
        wait_until(lambda: monitor.counters.tcp_lines_too_long >= 2, what="two resets")
        assert long_line_controller.connections >= 2
        assert monitor.push_state in ("down", "connecting", "configuring")


def test_debug_logs_refused_datagrams(tmp_path: Path) -> None:
    zenoh_port = free_tcp_port()
    with SimulatorThread([ArmSpec(model="RM65-B")], host="127.0.0.1", base_port=0) as sim:
        config = write_config(
            tmp_path / "gw.toml", arm_port=sim.arms[0].tcp_port, zenoh_port=zenoh_port
        )
        proc = subprocess.Popen(
            [*ARMADA, "gateway", "--debug", "--config", str(config)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            wait_until(lambda: sim.arms[0].push_target is not None, timeout_s=20, what="push")
            sim.inject(0, "corrupt", percent=100.0, mode="garbage")
            time.sleep(2.5)  # the dump runs once a second
            proc.send_signal(signal.SIGTERM)
            _, stderr = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate(timeout=5)
    assert proc.returncode == 0
    assert "arm a1: refused datagram (not_json" in stderr


def test_a_udp_port_in_use_exits_1_with_a_message(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("0.0.0.0", 0))
        port = taken.getsockname()[1]
        config = write_config(tmp_path / "gw.toml", arm_port=18080, zenoh_port=free_tcp_port())
        config.write_text(config.read_text().replace("udp_port = 0", f"udp_port = {port}"))
        done = subprocess.run(
            [*ARMADA, "gateway", "--config", str(config)],
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
        )
    assert done.returncode == 1
    assert f"arm a1: cannot receive on UDP port {port}" in done.stderr
    assert "Traceback" not in done.stderr


def test_a_takeover_between_set_and_verify_is_a_takeover_not_a_broken_link() -> None:
    with RacedController() as controller:
        config = gateway_config(
            [{"id": "a1", "port": controller.port}],
            zenoh_port=free_tcp_port(),
            gateway={"check_interval": 0.2},
        )
        policy = PushPolicy(conflict_reassert_interval_s=30.0, stale_reassert_interval_s=0.2)
        with GatewayThread(config, policy=policy) as gateway:
            monitor = gateway.arms["a1"].monitor
            wait_until(lambda: monitor.push_state == "conflict", what="conflict")
            assert monitor.counters.takeovers == 3
            assert monitor.counters.reassertions["takeover"] == 2
            assert monitor.counters.reassertions["reconnect"] == 0
            assert controller.connections == 1
