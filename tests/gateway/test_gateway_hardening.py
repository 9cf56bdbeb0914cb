"""One arm's faults stay with that arm; a stop signal always stops; safe defaults.

Each test drives a real gateway (a process where the behaviour is the process's, a
thread where the test must reach inside to inject a fault that cannot be made for real)
against the simulator or a hostile TCP server, over real sockets on 127.0.0.1.
"""

from __future__ import annotations

import itertools
import logging
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import psutil
import pytest

from armada.contract import keys
from gateway.app import GatewayThread
from gateway.controller import ControllerLink
from gateway.errors import ControllerError
from simulator import ArmSpec, SimulatorThread
from testbed.gateway import FAST, Collector, free_tcp_port, gateway_config, zenoh_client
from testbed.processes import ARMADA, LineReader
from testbed.waiting import wait_until

#: A stop signal must end the gateway within this long, in every state.
STOP_BOUND_S = 2.0


class ResettingServer:
    """Accepts every TCP connection and resets it at once (RST, not FIN)."""

    def __init__(self) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.listen(64)
        self._sock.settimeout(0.2)
        self.port: int = self._sock.getsockname()[1]
        self.accepted = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            conn.close()
            self.accepted += 1

    def __enter__(self) -> ResettingServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2)
        self._sock.close()


def write_config(path: Path, body: str) -> Path:
    path.write_text(body)
    return path


def arm_table(arm_id: str, port: int) -> str:
    return f'[[arms]]\nid = "{arm_id}"\nhost = "127.0.0.1"\nport = {port}\nudp_port = 0\n'


@contextmanager
def gateway_process(config: Path) -> Iterator[subprocess.Popen[str]]:
    proc = subprocess.Popen(
        [*ARMADA, "gateway", "--config", str(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=5)


def stop_time(proc: subprocess.Popen[str], sig: signal.Signals = signal.SIGTERM) -> float:
    """Send ``sig``; seconds until the process is gone (fails past 5 s)."""
    started = time.monotonic()
    proc.send_signal(sig)
    proc.wait(timeout=5)
    return time.monotonic() - started


def rate_over(got: Collector, key_suffix: str, window_s: float) -> float:
    before = len(got.bodies(key_suffix))
    time.sleep(window_s)
    return (len(got.bodies(key_suffix)) - before) / window_s


# --- 1. one controller cannot take the other arms down -----------------------------------


def test_a_controller_that_resets_every_connection_leaves_the_other_arm_streaming(
    tmp_path: Path,
) -> None:
    zenoh_port = free_tcp_port()
    with (
        ResettingServer() as resetter,
        SimulatorThread([ArmSpec(model="RM65-B")], host="127.0.0.1", base_port=0) as sim,
    ):
        config = write_config(
            tmp_path / "gw.toml",
            f'[zenoh]\nlisten = ["tcp/127.0.0.1:{zenoh_port}"]\n'
            '[metrics]\nlisten = "127.0.0.1:0"\n'
            + arm_table("bad", resetter.port)
            + arm_table("good", sim.arms[0].tcp_port),
        )
        with gateway_process(config) as proc:
            got = Collector()
            wait_until(lambda: _connects(zenoh_port), timeout_s=20, what="the gateway's Zenoh peer")
            with zenoh_client(zenoh_port) as session:
                sub = session.declare_subscriber(keys.arm_selector("**", "good"), got)
                wait_until(lambda: got.last("/joints"), timeout_s=20, what="joints of the good arm")
                wait_until(lambda: resetter.accepted >= 3, timeout_s=20, what="resets")
                rate = rate_over(got, "/joints", 2.0)
                sub.undeclare()
            assert proc.poll() is None, "the gateway died"
            assert rate > 150, f"good arm at {rate:.0f}/s while the other is reset"
            assert stop_time(proc) < STOP_BOUND_S


def _connects(port: int) -> bool:
    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


def test_a_link_reset_before_its_addresses_are_read_is_a_controller_error() -> None:
    class ResetWriter:  # the transport of a connection reset as it was accepted
        def get_extra_info(self, name: str) -> Any:
            return None

    with pytest.raises(ControllerError, match="reset as soon as it was accepted"):
        ControllerLink("a1", reader=None, writer=ResetWriter(), reply_timeout_s=1.0)  # type: ignore[arg-type]


def test_an_unexpected_error_in_one_arm_is_counted_logged_once_and_retried(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    bad_port = free_tcp_port()
    real_open = ControllerLink.open

    async def open_or_fail(arm_id: str, host: str, port: int, **kw: float) -> ControllerLink:
        if port == bad_port:  # a bug anywhere in one arm's link handling
            raise TypeError("'NoneType' object is not subscriptable")
        return await real_open(arm_id, host, port, **kw)

    monkeypatch.setattr(ControllerLink, "open", staticmethod(open_or_fail))
    caplog.set_level(logging.INFO)
    with SimulatorThread([ArmSpec(model="RM65-B")], host="127.0.0.1", base_port=0) as sim:
        arms = [{"id": "bad", "port": bad_port}, {"id": "good", "port": sim.arms[0].tcp_port}]
        config = gateway_config(arms, zenoh_port=free_tcp_port())
        with GatewayThread(config, policy=FAST) as gateway:
            bad = gateway.arms["bad"].monitor
            good = gateway.arms["good"].monitor
            wait_until(lambda: bad.counters.internal_errors >= 5, what="retries of the bad arm")
            wait_until(lambda: good.push_state == "streaming", what="the good arm streaming")
            before = good.counters.datagrams
            time.sleep(1.0)
            assert good.counters.datagrams - before > 150
            assert bad.push_state == "down"
    failures = [r for r in caplog.records if "push owner failed" in r.getMessage()]
    assert len(failures) == 1, [r.getMessage() for r in failures]
    assert failures[0].exc_info is not None


def test_a_publish_failure_of_one_arm_is_counted_and_the_other_arm_publishes(
    caplog: pytest.LogCaptureFixture,
) -> None:
    specs = [ArmSpec(model="RM65-B"), ArmSpec(model="RM65-B")]
    caplog.set_level(logging.INFO)
    with SimulatorThread(specs, host="127.0.0.1", base_port=0) as sim:
        arms = [{"id": f"a{i + 1}", "port": sim.arms[i].tcp_port} for i in range(2)]
        zenoh_port = free_tcp_port()
        config = gateway_config(arms, zenoh_port=zenoh_port)
        with GatewayThread(config, policy=FAST) as gateway, zenoh_client(zenoh_port) as session:
            a1 = gateway.arms["a1"]

            def broken(*args: object) -> None:
                raise OverflowError("Integer exceeds 64-bit range")

            a1.receiver._sink.publish_datagram = broken  # type: ignore[method-assign,assignment]
            got = Collector()
            sub = session.declare_subscriber(keys.arm_selector("joints", "a2"), got)
            wait_until(lambda: a1.monitor.counters.publish_errors > 200, what="counted failures")
            assert rate_over(got, "/joints", 1.0) > 150
            assert a1.monitor.push_state == "streaming"  # accepted, counted, still fresh
            sub.undeclare()
    failures = [r for r in caplog.records if "publishing a datagram failed" in r.getMessage()]
    assert len(failures) == 1


# --- 2. a stop signal always stops ---------------------------------------------------------


def test_sigterm_in_client_mode_with_no_router_stops_at_once_without_an_error(
    tmp_path: Path,
) -> None:
    router = free_tcp_port()  # nothing listens there
    config = write_config(
        tmp_path / "gw.toml",
        f'[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:{router}"]\n'
        '[metrics]\nlisten = "127.0.0.1:0"\n' + arm_table("a1", free_tcp_port()),
    )
    with gateway_process(config) as proc:
        assert proc.stderr is not None
        errors = LineReader(proc.stderr)
        # retrying zenoh.open (a fixed sleep sent SIGTERM before the handler was installed
        # on a loaded machine: exit -15)
        errors.wait_for("zenoh router not reachable yet")
        elapsed = stop_time(proc)
        proc.wait(timeout=5)
        time.sleep(0.2)  # the reader takes the last lines
        stderr = errors.text()
    assert elapsed < STOP_BOUND_S
    assert proc.returncode == 0, stderr
    assert "ERROR" not in stderr, stderr
    assert stderr.count("zenoh router not reachable yet") == 1  # logged once, not per attempt


@pytest.mark.parametrize("after_s", [0.05, 0.4, 1.0])
def test_a_stop_signal_during_start_up_ends_the_process(tmp_path: Path, after_s: float) -> None:
    config = write_config(
        tmp_path / "gw.toml",
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_tcp_port()}"]\n'
        '[metrics]\nlisten = "127.0.0.1:0"\n' + arm_table("a1", free_tcp_port()),
    )
    with gateway_process(config) as proc:
        time.sleep(after_s)
        assert stop_time(proc) < STOP_BOUND_S


def test_sigterm_stops_a_gateway_with_the_shortest_check_interval_every_time(
    tmp_path: Path,
) -> None:
    shortest = 0.1
    with SimulatorThread([ArmSpec(model="RM65-B")], host="127.0.0.1", base_port=0) as sim:
        for attempt in range(3):
            zenoh_port = free_tcp_port()
            config = write_config(
                tmp_path / f"gw{attempt}.toml",
                f"[gateway]\ncheck_interval = {shortest}\n"
                f'[zenoh]\nlisten = ["tcp/127.0.0.1:{zenoh_port}"]\n'
                '[metrics]\nlisten = "127.0.0.1:0"\n' + arm_table("a1", sim.arms[0].tcp_port),
            )
            with gateway_process(config) as proc:
                _wait_for_joints(zenoh_port)
                time.sleep(0.5)  # many checks in flight
                elapsed = stop_time(proc)
                assert elapsed < STOP_BOUND_S, f"attempt {attempt}: {elapsed:.2f}s"
                assert proc.returncode == 0


def test_a_clean_stop_waits_for_no_timeout_and_flushes_every_arm(tmp_path: Path) -> None:
    """Every arm's sender is told to flush at once: a stop with nothing blocked takes none
    of the 1 s bounds (``STOP_GRACE_S``, ``CLOSE_FLUSH_S``) and warns of nothing."""
    with SimulatorThread([ArmSpec(model="RM65-B")] * 2, host="127.0.0.1", base_port=0) as sim:
        zenoh_port = free_tcp_port()
        config = write_config(
            tmp_path / "gw.toml",
            f'[zenoh]\nlisten = ["tcp/127.0.0.1:{zenoh_port}"]\n'
            '[metrics]\nlisten = "127.0.0.1:0"\n'
            + arm_table("a1", sim.arms[0].tcp_port)
            + arm_table("a2", sim.arms[1].tcp_port),
        )
        with gateway_process(config) as proc:
            _wait_for_joints(zenoh_port)
            elapsed = stop_time(proc)
            _, stderr = proc.communicate(timeout=5)
    assert proc.returncode == 0
    assert "still blocked" not in stderr, stderr
    assert elapsed < 0.7, f"{elapsed:.2f}s: the stop waited for a timeout"


def _wait_for_joints(zenoh_port: int) -> None:
    got = Collector()
    wait_until(lambda: _connects(zenoh_port), timeout_s=20, what="the gateway's Zenoh peer")
    with zenoh_client(zenoh_port) as session:
        sub = session.declare_subscriber(keys.arm_selector("joints", "a1"), got)
        wait_until(lambda: got.last("/joints"), timeout_s=20, what="joints")
        sub.undeclare()


# --- 4. safe defaults ----------------------------------------------------------------------


def test_with_no_zenoh_listen_the_gateway_listens_on_no_zenoh_port(tmp_path: Path) -> None:
    metrics_port = free_tcp_port()
    config = write_config(
        tmp_path / "gw.toml",
        f'[metrics]\nlisten = "127.0.0.1:{metrics_port}"\n' + arm_table("a1", free_tcp_port()),
    )
    with gateway_process(config) as proc:
        wait_until(lambda: _connects(metrics_port), timeout_s=20, what="the metrics endpoint")
        listening = {
            (c.laddr.ip, c.laddr.port)
            for c in psutil.Process(proc.pid).net_connections(kind="tcp")
            if c.status == psutil.CONN_LISTEN
        }
        assert stop_time(proc) < STOP_BOUND_S
        _, stderr = proc.communicate(timeout=5)
    assert listening == {("127.0.0.1", metrics_port)}, listening
    assert "zenoh peer: listening on nothing, connecting to nothing" in stderr


# --- 5. one slow consumer stalls no other arm ------------------------------------------------


class BlockedPublisher:
    """A reliable publisher whose ``put`` blocks, as a BLOCK put does when a subscriber
    stopped reading and Zenoh's queue is full (it takes megabytes of buffers to make that
    happen for real on loopback)."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.puts = 0

    def put(self, payload: bytes) -> None:
        self.puts += 1
        self.release.wait(10)

    def undeclare(self) -> None:
        pass


def test_a_blocked_reliable_put_of_one_arm_stalls_no_other_arm_and_queues_one_per_key() -> None:
    specs = [ArmSpec(model="RM65-B"), ArmSpec(model="RM65-B")]
    with SimulatorThread(specs, host="127.0.0.1", base_port=0) as sim:
        arms = [{"id": f"a{i + 1}", "port": sim.arms[i].tcp_port} for i in range(2)]
        zenoh_port = free_tcp_port()
        config = gateway_config(arms, zenoh_port=zenoh_port)
        with GatewayThread(config, policy=FAST) as gateway, zenoh_client(zenoh_port) as watcher:
            a1 = gateway.arms["a1"]
            wait_until(lambda: a1.monitor.push_state == "streaming", what="a1 streaming")
            blocked = BlockedPublisher()
            a1.publisher._event_publishers["errors"] = blocked
            links = Collector()
            link_sub = watcher.declare_subscriber(keys.arm_key("a2", "link"), links)
            wait_until(lambda: blocked.puts == 1, what="a1's errors put blocking")
            for churn in range(300):  # a1's error list churns while its put is blocked
                sim.inject(0, "arm_err", code=0x1001 + churn % 2)
                time.sleep(0.01)
            arrivals = [t for _, _, t in links.samples]
            counters = a1.monitor.counters
            blocked.release.set()
            link_sub.undeclare()
    gaps = [b - a for a, b in itertools.pairwise(arrivals)]
    assert len(arrivals) >= 3, arrivals
    assert max(gaps) < 1.6, f"a2's link stalled for {max(gaps):.1f}s"
    assert counters.events_coalesced > 100  # what waited was one payload per key


def test_a_listen_beyond_loopback_without_tls_is_warned_once(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from armada.runtime.config import ZenohConfig
    from armada.runtime.session import warn_if_exposed

    caplog.set_level(logging.WARNING)
    warn_if_exposed(ZenohConfig(listen=["tcp/127.0.0.1:7447"]), "gateway g")
    warn_if_exposed(ZenohConfig(listen=["tls/0.0.0.0:7447"]), "gateway g")
    assert not caplog.records
    warn_if_exposed(ZenohConfig(listen=["tcp/0.0.0.0:7447", "tcp/127.0.0.1:7448"]), "gateway g")
    [record] = caplog.records
    assert "tcp/0.0.0.0:7447 beyond loopback without TLS" in record.getMessage()


def test_the_process_freezes_its_start_up_heap_once_the_gateway_is_ready() -> None:
    """gateway.runner moves what start-up made out of the cyclic collector's way (full
    collections walked ~54,000 objects of a 50-arm gateway, 15 ms on the receive loop).
    Run in a child: freezing is process-wide."""
    script = (
        "import asyncio, gc, threading\n"
        "from gateway.runner import freeze_heap_when_ready\n"
        "class G:\n"
        "    ready = threading.Event()\n"
        "g = G()\n"
        "async def main():\n"
        "    task = asyncio.create_task(freeze_heap_when_ready(g))\n"
        "    await asyncio.sleep(0.2)\n"
        "    before = gc.get_freeze_count()\n"
        "    g.ready.set()\n"
        "    await task\n"
        "    print(before, gc.get_freeze_count())\n"
        "asyncio.run(main())\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=30, check=True
    )
    before, after = map(int, done.stdout.split())
    assert before == 0, "frozen before the gateway was ready"
    assert after > 10_000, f"only {after} objects frozen"
