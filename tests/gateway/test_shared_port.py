"""Arms that share one UDP port: one socket, each datagram given to the arm whose
controller sent it (its source address, and its source port where arms share an
address). Real sockets, simulated controllers and Zenoh sessions on 127.0.0.1/8."""

from __future__ import annotations

import asyncio
import itertools
import socket
import time
import urllib.request
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from typing import Any

import pytest

from armada.contract.protocol import ArmState, decode_datagram
from gateway.app import Gateway, GatewayThread
from gateway.errors import GatewayError
from gateway.monitor import ArmMonitor
from gateway.push import PushPolicy
from gateway.receiver import ArmReceiver, UdpPort
from simulator import ArmSpec, SimulatorThread
from simulator.controller import ArmController
from testbed.gateway import Collector, free_tcp_port, gateway_config, zenoh_client
from testbed.waiting import wait_until
from tests.support.datagrams import fixture_bytes

FAST = PushPolicy(
    check_interval_s=0.5,
    backoff_initial_s=0.1,
    backoff_max_s=0.5,
    stale_reassert_interval_s=0.5,
)
#: a1 and a2 behind one address (127.0.0.1, told apart by source port), a3 on its own
#: (127.0.0.2, any source port); three models, so that their joints differ in length too
SPECS = {
    "a1": ArmSpec(model="RM75-6F", motion=False),
    "a2": ArmSpec(model="RM65-B", motion=False),
    "a3": ArmSpec(model="RM65-ZF", motion=False),
}


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("0.0.0.0", 0))
        port: int = sock.getsockname()[1]
        return port


def source_port(arm: ArmController) -> int:
    assert arm.udp is not None
    port: int = arm.udp.getsockname()[1]
    return port


@contextmanager
def shared_stack() -> Iterator[tuple[dict[str, ArmController], Any, Gateway, int, int]]:
    """Yields (controllers by arm id, simulator of 127.0.0.1, gateway, zenoh port, the shared
    UDP port)."""
    zenoh_port, udp_port = free_tcp_port(), free_udp_port()
    with ExitStack() as stack:
        near = stack.enter_context(
            SimulatorThread([SPECS["a1"], SPECS["a2"]], host="127.0.0.1", base_port=0)
        )
        far = stack.enter_context(SimulatorThread([SPECS["a3"]], host="127.0.0.2", base_port=0))
        controllers = {"a1": near.arms[0], "a2": near.arms[1], "a3": far.arms[0]}
        arms: list[dict[str, Any]] = [
            {"id": "a1", "source_port": source_port(controllers["a1"])},
            {"id": "a2", "source_port": source_port(controllers["a2"])},
            {"id": "a3", "host": "127.0.0.2"},
        ]
        for arm in arms:
            arm |= {"port": controllers[arm["id"]].tcp_port, "udp_port": udp_port}
        config = gateway_config(arms, zenoh_port=zenoh_port, gateway={"check_interval": 0.5})
        gateway = stack.enter_context(GatewayThread(config, policy=FAST))
        yield controllers, near, gateway, zenoh_port, udp_port


def streaming(gateway: Gateway, *arm_ids: str) -> bool:
    return all(gateway.arms[a].monitor.push_state == "streaming" for a in arm_ids)


def datagrams(gateway: Gateway) -> dict[str, int]:
    return {arm_id: arm.monitor.counters.datagrams for arm_id, arm in gateway.arms.items()}


def test_arms_on_one_port_each_publish_their_own_controllers_stream() -> None:
    with shared_stack() as (controllers, _near, gateway, zenoh_port, udp_port):
        wait_until(lambda: streaming(gateway, *SPECS), what="three arms streaming")
        assert len(gateway.ports) == 1 and gateway.ports[0].shared
        assert {arm.udp_port for arm in gateway.arms.values()} == {udp_port}
        for controller in controllers.values():  # each controller pushes to the one port
            assert controller.push_target is not None
            assert controller.push_target[1] == udp_port
        with zenoh_client(zenoh_port) as session:
            got = Collector()
            sub = session.declare_subscriber("arm/*/joints", got)
            wait_until(
                lambda: all(got.last(f"{a}/joints") for a in SPECS), what="every arm's joints"
            )
            for arm_id, controller in controllers.items():
                joints = got.last(f"{arm_id}/joints")
                assert joints is not None and joints["arm"] == arm_id
                assert controller.last_datagram is not None
                sent = decode_datagram(controller.last_datagram).raw["joint_status"]
                assert len(joints["position_deg"]) == SPECS[arm_id].dof
                assert joints["position_deg"] == [v / 1000 for v in sent["joint_position"]]
            sub.undeclare()
        before = datagrams(gateway)
        time.sleep(1.0)
        after = datagrams(gateway)
        for arm_id in SPECS:  # 200 Hz each, none taken by another
            assert 150 <= after[arm_id] - before[arm_id] <= 250, (arm_id, before, after)
        assert gateway.ports[0].rejected == 0
        assert all(arm.monitor.counters.rejected == 0 for arm in gateway.arms.values())


def test_a_stranger_on_a_shared_port_is_counted_and_given_to_no_arm() -> None:
    with shared_stack() as (controllers, near, gateway, zenoh_port, udp_port):
        wait_until(lambda: streaming(gateway, *SPECS), what="three arms streaming")
        for index in range(2):
            near.inject(index, "stop_push")
        wait_until(lambda: gateway.arms["a1"].monitor.push_state == "stale", what="a1 stale")
        wait_until(lambda: gateway.arms["a2"].monitor.push_state == "stale", what="a2 stale")
        sent = controllers["a1"].last_datagram
        assert sent is not None
        with zenoh_client(zenoh_port) as session:
            got = Collector()
            sub = session.declare_subscriber("arm/*/joints", got)  # a3 streams on
            matched = gateway.arms["a1"].publisher._matching
            wait_until(lambda: matched["joints"], what="the subscriber reaching the gateway")
            time.sleep(0.2)  # samples of before the stop still on their way
            got.clear()
            before = datagrams(gateway)
            # a1's host, but a source port that is neither a1's nor a2's; then an address
            # that is no arm's: neither may be taken for an arm's
            for host in ("127.0.0.1", "127.0.0.3"):
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as spoof:
                    spoof.bind((host, 0))
                    for _ in range(20):
                        spoof.sendto(sent, ("127.0.0.1", udp_port))
            wait_until(lambda: gateway.ports[0].rejected >= 40, what="the port's rejected count")
            time.sleep(0.2)
            assert gateway.ports[0].rejected == 40
            after = datagrams(gateway)
            assert after["a1"] == before["a1"] and after["a2"] == before["a2"]
            assert got.bodies("a1/joints") == got.bodies("a2/joints") == []
            sub.undeclare()
        assert all(arm.monitor.counters.rejected == 0 for arm in gateway.arms.values())
        url = f"http://127.0.0.1:{gateway.metrics_port}/metrics"
        with urllib.request.urlopen(url, timeout=5) as response:
            text = response.read().decode()
        assert 'armada_udp_rejected_total{reason="unknown_source"} 40.0' in text


def test_one_arms_bad_datagrams_leave_the_others_on_the_socket_alone() -> None:
    with shared_stack() as (_controllers, near, gateway, _zenoh_port, _udp_port):
        wait_until(lambda: streaming(gateway, *SPECS), what="three arms streaming")
        monitors = {arm_id: arm.monitor for arm_id, arm in gateway.arms.items()}
        near.inject(0, "corrupt", percent=100.0, mode="garbage")  # a1: every datagram
        wait_until(
            lambda: sum(monitors["a1"].counters.decode_errors.values()) >= 20,
            what="a1's errors",
        )
        before = datagrams(gateway)
        errors_before = sum(monitors["a1"].counters.decode_errors.values())
        time.sleep(1.0)
        after = datagrams(gateway)
        assert sum(monitors["a1"].counters.decode_errors.values()) - errors_before >= 150
        for arm_id in ("a2", "a3"):
            assert 150 <= after[arm_id] - before[arm_id] <= 250, (arm_id, before, after)
            assert sum(monitors[arm_id].counters.decode_errors.values()) == 0
            assert monitors[arm_id].push_state == "streaming"
        assert gateway.ports[0].rejected == 0
        near.inject(0, "clear")
        wait_until(lambda: streaming(gateway, "a1"), what="a1 streaming again")


def test_reboot_and_takeover_of_arms_on_a_shared_port() -> None:
    with shared_stack() as (controllers, near, gateway, _zenoh_port, udp_port):
        wait_until(lambda: streaming(gateway, *SPECS), what="three arms streaming")
        a2 = gateway.arms["a2"].monitor
        near.inject(1, "reboot", down_s=1.0)
        wait_until(lambda: a2.push_state != "streaming", what="a2's push lost")
        assert streaming(gateway, "a1", "a3")
        wait_until(lambda: streaming(gateway, "a2"), timeout_s=15, what="a2 streaming again")
        assert a2.counters.reassertions["reconnect"] >= 1
        assert controllers["a2"].push_target == ("127.0.0.1", udp_port)
        a1 = gateway.arms["a1"].monitor
        near.inject(0, "takeover", ip="127.0.0.1", port=free_udp_port())
        wait_until(lambda: a1.counters.reassertions["takeover"] >= 1, what="a1's takeover")
        wait_until(
            lambda: controllers["a1"].push_target == ("127.0.0.1", udp_port),
            what="a1's push back on the shared port",
        )
        before = datagrams(gateway)
        wait_until(lambda: datagrams(gateway)["a1"] > before["a1"] + 20, what="a1's data")
        assert gateway.ports[0].rejected == 0


def test_two_arms_that_resolve_to_one_address_on_a_port_are_refused_at_start() -> None:
    """``localhost`` and ``127.0.0.1`` are two hosts to the config check (names are not
    resolved there) but one source: the gateway refuses to start rather than drop both."""
    udp_port = free_udp_port()
    arms: list[dict[str, Any]] = [
        {"id": "a1", "port": free_tcp_port(), "udp_port": udp_port},
        {"id": "a2", "host": "localhost", "port": free_tcp_port(), "udp_port": udp_port},
    ]
    config = gateway_config(arms, zenoh_port=free_tcp_port())
    thread = GatewayThread(config, policy=FAST)
    with pytest.raises(GatewayError, match=r"a1, a2 .* 127\.0\.0\.1.* source_port"):
        thread.__enter__()


class Handed:
    """Where a receiver hands its arm's datagrams on (the publisher's place): each one's
    ``(arm, seq)``, in the order handed, into a log shared by the arms."""

    def __init__(self, arm_id: str, log: list[tuple[str, int]]) -> None:
        self.arm_id, self.log = arm_id, log

    def publish_datagram(self, state: ArmState, ts: float, seq: int) -> None:
        self.log.append((self.arm_id, seq))


class BrokenHistory:
    """A history whose append fails: a fault in one arm's path that no datagram can make."""

    def append(self, ts: float, data: bytes, seq: int) -> None:
        raise RuntimeError("broken history")


async def drain_a_deep_queue(
    arms: int, each: int, broken: int | None = None
) -> list[tuple[str, int]]:
    """``each`` datagrams per arm queued on a shared port, the arms interleaved, before the
    loop reads any (a loop that fell behind); what the receivers handed on. Arm index
    ``broken`` (if any) fails in its history append after its state is accepted."""
    log: list[tuple[str, int]] = []
    errors: list[dict[str, Any]] = []
    asyncio.get_running_loop().set_exception_handler(lambda _loop, context: errors.append(context))
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(arms)]
    for sender in senders:
        sender.bind(("127.0.0.1", 0))
    receivers = [
        ArmReceiver(
            monitor=ArmMonitor(
                arm_id=f"a{i + 1}",
                host="127.0.0.1",
                stale_after_s=0.5,
                push_period_s=0.005,
                sources={"127.0.0.1"},
                source_port=sender.getsockname()[1],
            ),
            sink=Handed(f"a{i + 1}", log),
            relays=[],
            history=BrokenHistory() if i == broken else None,
        )
        for i, sender in enumerate(senders)
    ]
    port = UdpPort(receivers)
    bound = port.open(bind_host="127.0.0.1", port=0)
    datagram = fixture_bytes("legacy-7dof.json")
    try:
        for _ in range(each):
            for sender in senders:
                sender.sendto(datagram, ("127.0.0.1", bound))
        wanted = arms * each if broken is None else (arms - 1) * each
        deadline = time.monotonic() + 10
        while len(log) < wanted and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.1 if broken is not None else 0)
        if broken is not None:
            assert errors and all("broken history" in str(e["exception"]) for e in errors)
    finally:
        port.close()
        for sender in senders:
            sender.close()
    return log


def test_a_shared_port_behind_hands_each_arm_its_datagrams_in_order_in_runs() -> None:
    arms, each = 3, 100
    log = asyncio.run(drain_a_deep_queue(arms, each))
    assert len(log) == arms * each
    for i in range(arms):  # every datagram, each arm's in its order
        assert [seq for arm, seq in log if arm == f"a{i + 1}"] == list(range(1, each + 1))
    # read interleaved, handed on in runs: an arm after another 299 times read as queued
    changes = sum(a != b for (a, _), (b, _) in itertools.pairwise(log))
    assert changes < 60, changes


def test_a_fault_in_one_arms_path_leaves_the_other_arms_runs_whole() -> None:
    log = asyncio.run(drain_a_deep_queue(3, 100, broken=0))
    for arm in ("a2", "a3"):  # every datagram of the others, in order
        assert [seq for a, seq in log if a == arm] == list(range(1, 101))
    assert not any(a == "a1" for a, _ in log)  # a1 failed before its publish each time
