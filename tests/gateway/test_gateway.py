"""The gateway against the simulator: real sockets, real Zenoh sessions on 127.0.0.1."""

from __future__ import annotations

import logging
import socket
import threading
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest
import zenoh

from armada.contract.protocol import decode_datagram
from gateway.app import Gateway, GatewayThread
from gateway.controller import ALLOWED_COMMANDS
from gateway.push import PushPolicy
from simulator import ArmSpec, SimulatorThread
from testbed.gateway import Collector, free_tcp_port, gateway_config, zenoh_client
from testbed.threads import thread_stack
from testbed.waiting import wait_until

FAST = PushPolicy(
    check_interval_s=0.5,
    backoff_initial_s=0.1,
    backoff_max_s=0.5,
    takeover_window_s=20.0,
    conflict_reassert_interval_s=3.0,
    stale_reassert_interval_s=0.5,
)


@contextmanager
def stack(
    specs: list[ArmSpec],
    arm_options: list[dict[str, Any]] | None = None,
    policy: PushPolicy = FAST,
) -> Iterator[tuple[SimulatorThread, Gateway, int]]:
    """The in-process stack (testbed.threads) as (sim, gateway, zenoh_port)."""
    with thread_stack(specs, arm_options=arm_options, policy=policy) as running:
        assert running.zenoh_port is not None
        yield running.sim, running.gateway, running.zenoh_port


def streaming(gateway: Gateway, arm_id: str = "a1") -> bool:
    return gateway.arms[arm_id].monitor.push_state == "streaming"


def scaled(raw: list[int], divisor: float) -> list[float]:
    return [v / divisor for v in raw]


@pytest.mark.parametrize(
    ("spec", "custom"),
    [
        (ArmSpec(model="RM75-6F", firmware="current", motion=False), {"joint_speed": True}),
        (ArmSpec(model="RM65-B", firmware="legacy", motion=False), {}),
        (ArmSpec(model="RM65-ZF", firmware="current", motion=False), {}),
    ],
    ids=["7dof-current-6F", "6dof-legacy-B", "6dof-current-ZF"],
)
def test_published_values_equal_what_the_simulator_sent(
    spec: ArmSpec, custom: dict[str, bool]
) -> None:
    with (
        stack([spec], [{"custom": custom}]) as (sim, _gateway, port),
        zenoh_client(port) as session,
    ):
        got = Collector()
        sub = session.declare_subscriber("arm/a1/**", got)
        wait_until(
            lambda: got.last("/joints") and got.last("/state") and got.last("/errors"),
            what="joints, state and errors",
        )
        sent = sim.arms[0].last_datagram
        assert sent is not None
        raw = decode_datagram(sent).raw
        js = raw["joint_status"]
        joints = got.last("/joints")
        assert joints is not None
        assert joints["arm"] == "a1" and isinstance(joints["seq"], int)
        assert abs(joints["ts"] - time.time()) < 5
        assert len(joints["position_deg"]) == spec.dof
        assert joints["position_deg"] == scaled(js["joint_position"], 1000)
        assert joints["temperature_c"] == scaled(js["joint_temperature"], 1000)
        assert joints["current_ma"] == scaled(js["joint_current"], 1000)
        assert joints["voltage_v"] == scaled(js["joint_voltage"], 1000)
        assert joints["enabled"] == [f == 1 for f in js["joint_en_flag"]]
        if custom.get("joint_speed"):
            assert joints["speed_rpm"] == scaled(js["joint_speed"], 100)
        else:
            assert "speed_rpm" not in joints
        pose = got.last("/pose")
        assert pose is not None
        assert pose["position_m"] == scaled(raw["waypoint"]["position"], 1e6)
        assert pose["quat_wxyz"] == scaled(raw["waypoint"]["quat"], 1e6)
        assert pose["euler_rad"] == scaled(raw["waypoint"]["euler"], 1000)
        force = got.last("/force")
        if spec.force == "none":
            assert force is None
        else:
            assert force is not None
            sensor = raw.get("six_force_sensor") or raw["one_force_sensor"]
            assert force["sensor"] == spec.force
            values = scaled(sensor["force"], 1000)
            assert force["force"]["force_n"] == values[:3]
            assert force["force"]["torque_nm"] == values[3:]
        state = got.last("/state")
        assert state is not None
        assert state["firmware_format"] == spec.firmware
        assert state["joints"]["position_deg"] == joints["position_deg"]
        errors = got.last("/errors")
        assert errors is not None and errors["ok"] is True and errors["errors"] == []
        sub.undeclare()


def test_joints_arrive_at_200_per_second_at_cycle_1() -> None:
    with stack([ArmSpec(model="RM75-6F")]) as (_sim, _gateway, port), zenoh_client(port) as session:
        got = Collector()
        sub = session.declare_subscriber("arm/a1/joints", got)
        wait_until(got.bodies, what="first joints sample")
        time.sleep(0.5)
        got.clear()
        time.sleep(3.0)
        rate = len(got.bodies()) / 3.0
        assert 190 <= rate <= 210, f"{rate:.1f} samples/s"
        seqs = [b["seq"] for b in got.bodies()]
        assert seqs == sorted(seqs)
        sub.undeclare()


def test_reboot_reestablishes_the_push() -> None:
    with stack([ArmSpec(model="RM65-B")]) as (sim, gateway, _port):
        wait_until(lambda: streaming(gateway), what="streaming")
        monitor = gateway.arms["a1"].monitor
        sim.inject(0, "reboot", down_s=1.0)
        wait_until(lambda: monitor.push_state != "streaming", what="push lost")
        wait_until(lambda: streaming(gateway), timeout_s=15, what="streaming again")
        assert monitor.counters.reassertions["reconnect"] >= 1
        before = monitor.counters.datagrams
        wait_until(lambda: monitor.counters.datagrams > before + 10, what="datagrams again")


def test_takeover_is_reasserted_then_conflict_backs_off() -> None:
    with stack([ArmSpec(model="RM65-B")]) as (sim, gateway, _port):
        wait_until(lambda: streaming(gateway), what="streaming")
        monitor = gateway.arms["a1"].monitor
        ours = sim.arms[0].push_target
        other = ("127.0.0.1", free_tcp_port())
        for n in range(1, 3):
            sim.inject(0, "takeover", ip=other[0], port=other[1])

            def reasserted(times: int = n) -> bool:
                return monitor.counters.reassertions["takeover"] >= times

            wait_until(reasserted, what="reassert")
            wait_until(lambda: sim.arms[0].push_target == ours, what="push back to the gateway")
        assert monitor.push_state != "conflict"
        sim.inject(0, "takeover", ip=other[0], port=other[1])
        wait_until(lambda: monitor.push_state == "conflict", what="conflict")
        assert monitor.counters.takeovers == 3
        # In conflict the gateway does not fight back at once ...
        time.sleep(1.5)
        assert sim.arms[0].push_target == other
        # ... but re-asserts once per conflict_reassert_interval (3 s here).
        wait_until(lambda: sim.arms[0].push_target == ours, timeout_s=5, what="slow reassert")
        assert monitor.counters.reassertions["takeover"] == 3


def test_datagrams_from_another_source_are_dropped_and_counted() -> None:
    with stack([ArmSpec(model="RM65-B", motion=False)]) as (sim, gateway, port):
        wait_until(lambda: streaming(gateway), what="streaming")
        arm = gateway.arms["a1"]
        sim.inject(0, "stop_push")
        wait_until(lambda: arm.monitor.push_state == "stale", what="stale")
        with zenoh_client(port) as session:
            got = Collector()
            sub = session.declare_subscriber("arm/a1/joints", got)
            matched = arm.publisher._matching  # the gateway knows of the subscriber
            wait_until(lambda: matched["joints"], what="the subscriber reaching the gateway")
            sent = sim.arms[0].last_datagram
            assert sent is not None
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as spoof:
                spoof.bind(("127.0.0.2", 0))
                for _ in range(20):
                    spoof.sendto(sent, ("127.0.0.1", arm.udp_port))
            wait_until(lambda: arm.monitor.counters.rejected >= 20, what="rejected count")
            time.sleep(0.2)
            assert got.bodies() == []
            assert arm.monitor.push_state == "stale"
            sub.undeclare()


def test_relay_targets_get_identical_bytes() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as relay:
        relay.bind(("127.0.0.1", 0))
        relay.settimeout(3)
        target = f"127.0.0.1:{relay.getsockname()[1]}"
        with stack([ArmSpec(model="RM75-6F")], [{"relay": [target]}]) as (sim, gateway, _):
            wait_until(lambda: streaming(gateway), what="streaming")
            received = [relay.recv(65536) for _ in range(50)]
            sent = sim.arms[0].last_datagram
            assert sent is not None
            decoded = [decode_datagram(d) for d in received]  # every relayed datagram is whole
            assert all(d.dof == 7 for d in decoded)
            sim.inject(0, "stop_push")
            wait_until(lambda: gateway.arms["a1"].monitor.push_state == "stale", what="stale")
            relay.settimeout(0.2)
            drained: list[bytes] = []
            with pytest.raises(TimeoutError):
                while True:
                    drained.append(relay.recv(65536))
            assert (received + drained)[-1] == sim.arms[0].last_datagram


def test_late_client_gets_the_latest_state_by_get() -> None:
    with stack([ArmSpec(model="RM75-6F", motion=False)]) as (_sim, gateway, port):
        wait_until(lambda: streaming(gateway), what="streaming")
        with zenoh_client(port) as session:

            def answered() -> set[str]:
                replies = list(session.get("arm/a1/**", timeout=3.0))
                return {str(r.ok.key_expr) for r in replies if r.ok is not None}

            periodic = {"arm/a1/errors", "arm/a1/status", "arm/a1/link"}
            wait_until(lambda: periodic <= answered(), what="one periodic round")
            keys = answered()
            assert {"arm/a1/state", "arm/a1/joints", "arm/a1/pose", "arm/a1/force"} <= keys
            assert {"arm/a1/errors", "arm/a1/status", "arm/a1/link"} <= keys
            only = list(session.get("arm/a1/joints", timeout=3.0))
            assert [str(r.ok.key_expr) for r in only if r.ok is not None] == ["arm/a1/joints"]


def test_liveliness_token_follows_streaming() -> None:
    with stack([ArmSpec(model="RM65-B")]) as (sim, gateway, port), zenoh_client(port) as session:
        wait_until(lambda: streaming(gateway), what="streaming")

        def alive() -> list[str]:
            return [
                str(r.ok.key_expr)
                for r in session.liveliness().get("arm/*/alive", timeout=1.0)
                if r.ok is not None
            ]

        wait_until(lambda: alive() == ["arm/a1/alive"], what="token")
        sim.inject(0, "stop_push")
        wait_until(lambda: alive() == [], what="token gone")


def test_error_changes_are_published_at_once() -> None:
    with (
        stack([ArmSpec(model="RM65-B", firmware="legacy")]) as (sim, _gateway, port),
        zenoh_client(port) as session,
    ):
        got = Collector()
        sub = session.declare_subscriber("arm/a1/errors", got)
        wait_until(lambda: got.last("errors"), what="first errors sample")
        sim.inject(0, "joint_err", joint=3, bits=0x0008 | 0x0040)
        sim.inject(0, "arm_err", code=0x100D)
        wait_until(
            lambda: (
                (got.last("errors") or {}).get("ok") is False
                and len((got.last("errors") or {})["errors"]) == 3
            ),
            timeout_s=3,
            what="errors",
        )
        errors = got.last("errors")
        assert errors is not None
        entries = {(e["source"], e.get("joint"), e["code"]) for e in errors["errors"]}
        assert entries == {("arm", None, 0x100D), ("joint", 3, 0x0008), ("joint", 3, 0x0040)}
        texts = {e["text"] for e in errors["errors"]}
        assert "collision detected" in texts and "over-temperature" in texts
        sim.inject(0, "clear")
        wait_until(lambda: (got.last("errors") or {}).get("ok") is True, what="cleared")
        sub.undeclare()


def test_gateway_sends_only_allowed_commands() -> None:
    assert frozenset({"set_realtime_push", "get_realtime_push"}) <= ALLOWED_COMMANDS
    assert all(c.startswith("get_") or c == "set_realtime_push" for c in ALLOWED_COMMANDS)
    with stack([ArmSpec(model="RM65-B")]) as (sim, gateway, _port):
        wait_until(lambda: streaming(gateway), what="streaming")
        sim.inject(0, "takeover", port=free_tcp_port())
        counters = gateway.arms["a1"].monitor.counters
        wait_until(lambda: counters.reassertions["takeover"] >= 1, what="takeover answered")
        sent = set(sim.arms[0].commands_received)
    assert sent <= ALLOWED_COMMANDS
    assert {"set_realtime_push", "get_realtime_push"} <= sent


def test_a_dead_arm_does_not_delay_a_live_one() -> None:
    zenoh_port = free_tcp_port()
    dead_port = free_tcp_port()  # nothing listens there
    with SimulatorThread([ArmSpec(model="RM65-B")], host="127.0.0.1", base_port=0) as sim:
        arms = [
            {"id": "dead", "port": dead_port},
            {"id": "live", "port": sim.arms[0].tcp_port},
        ]
        config = gateway_config(arms, zenoh_port=zenoh_port)
        with GatewayThread(config, policy=FAST) as gateway, zenoh_client(zenoh_port) as session:
            got = Collector()
            sub = session.declare_subscriber("arm/live/joints", got)
            wait_until(lambda: streaming(gateway, "live"), what="live arm streaming")
            got.clear()
            time.sleep(2.0)
            assert len(got.bodies()) >= 380
            assert gateway.arms["dead"].monitor.push_state in ("down", "connecting")
            sub.undeclare()


def test_zenoh_key_prefix() -> None:
    zenoh_port = free_tcp_port()
    with SimulatorThread([ArmSpec(model="RM65-B")], host="127.0.0.1", base_port=0) as sim:
        config = gateway_config(
            [{"id": "a1", "port": sim.arms[0].tcp_port}],
            zenoh_port=zenoh_port,
            zenoh={"key_prefix": "site-a"},
        )
        with GatewayThread(config, policy=FAST) as gateway, zenoh_client(zenoh_port) as session:
            got = Collector()
            sub: zenoh.Subscriber[None] = session.declare_subscriber("site-a/arm/a1/pose", got)
            wait_until(got.bodies, what="prefixed pose")
            sub.undeclare()
            # ... and its metrics name the arm as the rules do: (key_prefix, arm)
            url = f"http://127.0.0.1:{gateway.metrics_port}/metrics"
            with urllib.request.urlopen(url, timeout=5) as reply:
                text = reply.read().decode()
            assert 'armada_arm_up{arm="a1",key_prefix="site-a"} 1.0' in text


def test_corrupt_datagrams_are_counted_per_reason_and_kept() -> None:
    with stack([ArmSpec(model="RM65-B")]) as (sim, gateway, _port):
        wait_until(lambda: streaming(gateway), what="streaming")
        monitor = gateway.arms["a1"].monitor
        sim.inject(0, "corrupt", percent=100.0)
        wait_until(lambda: sum(monitor.counters.decode_errors.values()) >= 50, what="errors")
        sim.inject(0, "clear")
        assert monitor.counters.decode_errors["not_json"] >= 1
        assert 0 < len(monitor.bad_datagrams) <= 8
        assert all(bad.reason in monitor.counters.decode_errors for bad in monitor.bad_datagrams)
        wait_until(lambda: streaming(gateway), what="streaming again")


def test_client_mode_retries_until_the_router_is_up() -> None:
    """A client gateway starts before its router; it keeps trying and then publishes."""
    router_port = free_tcp_port()
    with SimulatorThread([ArmSpec(model="RM65-B")], host="127.0.0.1", base_port=0) as sim:
        config = gateway_config(
            [{"id": "a1", "port": sim.arms[0].tcp_port}],
            zenoh_port=router_port,
            zenoh={"mode": "client", "listen": [], "connect": [f"tcp/127.0.0.1:{router_port}"]},
        )
        thread = GatewayThread(config, policy=FAST)
        starter = threading.Thread(target=thread.__enter__, daemon=True)
        starter.start()
        time.sleep(1.5)  # the gateway is retrying zenoh.open meanwhile
        assert not thread.gateway.ready.is_set()
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{router_port}"]')
        with zenoh.open(conf) as router:
            got = Collector()
            sub = router.declare_subscriber("arm/a1/joints", got)
            try:
                wait_until(got.bodies, timeout_s=20, what="joints via the late router")
            finally:
                sub.undeclare()
                starter.join(5)
                thread.__exit__(None, None, None)


def test_a_controller_that_comes_up_late_is_picked_up_without_flapping(
    caplog: pytest.LogCaptureFixture,
) -> None:
    port = free_tcp_port()
    zenoh_port = free_tcp_port()
    config = gateway_config([{"id": "a1", "port": port}], zenoh_port=zenoh_port)
    with (
        caplog.at_level(logging.INFO, logger="gateway.monitor"),
        GatewayThread(config, policy=FAST) as gateway,
    ):
        monitor = gateway.arms["a1"].monitor
        wait_until(lambda: monitor.push_state == "down", what="down")
        time.sleep(1.5)  # several connection attempts (back-off 0.1 .. 0.5 s)
        with SimulatorThread([ArmSpec(model="RM65-B")], host="127.0.0.1", base_port=port):
            wait_until(lambda: streaming(gateway), what="streaming")
            assert monitor.counters.reassertions["reconnect"] == 0
            transitions = [r.getMessage() for r in caplog.records if "push" in r.getMessage()]
    assert sum("-> down" in t for t in transitions) == 1, transitions
    assert not any("down -> connecting" in t for t in transitions), transitions


def test_configured_cycle_custom_and_force_frame_reach_the_controller() -> None:
    options = {"cycle": 2, "force_coordinate": 2, "custom": {"joint_speed": True, "hand": True}}
    spec = ArmSpec(model="RM75-6F", sections=frozenset({"hand"}))
    with stack([spec], [options]) as (sim, gateway, port), zenoh_client(port) as session:
        wait_until(lambda: streaming(gateway), what="streaming")
        reply = sim.arms[0].config.to_reply()
        assert (reply["cycle"], reply["force_coordinate"]) == (2, 2)
        assert reply["custom"]["joint_speed"] is True and reply["custom"]["hand"] is True
        got = Collector()
        sub = session.declare_subscriber("arm/a1/**", got)
        wait_until(lambda: got.last("/hand") and got.last("/force"), what="hand and force")
        assert got.last("/force")["frame"] == "tool"  # type: ignore[index]
        got.clear()
        time.sleep(2.0)
        assert 190 <= len(got.bodies("/joints")) <= 210  # 100/s at cycle 2
        assert gateway.arms["a1"].monitor.push_period_s == 0.01
        sub.undeclare()


def test_the_periodic_round_reaches_every_arm_once_a_second_spread_over_the_second() -> None:
    """thermal is published only by the periodic round: each arm gets it once a second,
    and the arms get it at different times (slices of the second), not all in one burst
    that holds the receive loop."""
    specs = [ArmSpec(model="RM65-B", motion=False)] * 10
    with stack(specs) as (_sim, gateway, port), zenoh_client(port) as session:
        wait_until(lambda: all(streaming(gateway, f"a{i + 1}") for i in range(10)), 20)
        got = Collector()
        sub = session.declare_subscriber("arm/*/thermal", got)
        time.sleep(3.2)
        sub.undeclare()
    arrivals: dict[str, list[float]] = {}
    for key, _body, at in got.samples:
        arrivals.setdefault(key.split("/")[1], []).append(at)
    assert sorted(arrivals) == sorted(f"a{i + 1}" for i in range(10))
    for arm, times in arrivals.items():
        assert 2 <= len(times) <= 4, (arm, len(times))
    phases = sorted(times[0] % 1.0 for times in arrivals.values())
    gaps = [b - a for a, b in zip(phases, [*phases[1:], phases[0] + 1.0], strict=True)]
    assert max(gaps) < 0.5, f"every arm within one part of the second: {phases}"
