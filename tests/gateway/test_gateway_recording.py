"""``[recording]``: the gateway keeps every accepted raw datagram in rotated MCAP files."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
from mcap.reader import make_reader

from armada.contract.protocol import decode_datagram
from gateway.app import GatewayThread
from gateway.config import parse_config
from gateway.errors import ConfigError
from simulator import ArmSpec, SimulatorThread
from testbed.gateway import FAST, free_tcp_port, gateway_config
from testbed.waiting import wait_until


def recorded(directory: Path) -> list[tuple[str, bytes]]:
    found: list[tuple[str, bytes]] = []
    for path in sorted(directory.glob("raw-*.mcap")):
        with path.open("rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                found.append((channel.topic, message.data))
    return found


def test_accepted_datagrams_are_recorded_byte_for_byte_undecodable_ones_too(
    tmp_path: Path,
) -> None:
    specs = [ArmSpec(model="RM65-B", motion=False), ArmSpec(model="RM75-6F", motion=False)]
    with SimulatorThread(specs, host="127.0.0.1", base_port=0) as sim:
        arms = [{"id": f"a{i + 1}", "port": sim.arms[i].tcp_port} for i in range(2)]
        config = gateway_config(arms, zenoh_port=free_tcp_port(), recording={"dir": str(tmp_path)})
        with GatewayThread(config, policy=FAST) as gateway:
            a1 = gateway.arms["a1"]
            wait_until(lambda: a1.monitor.counters.datagrams > 100, what="datagrams")
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as bad:
                bad.sendto(b"{not json", ("127.0.0.1", a1.udp_port))
            wait_until(lambda: sum(a1.monitor.counters.decode_errors.values()) == 1, what="refused")
            sent_last = sim.arms[0].last_datagram
    got = recorded(tmp_path)
    by_arm = {arm: [data for topic, data in got if topic == arm] for arm in ("a1", "a2")}
    assert len(by_arm["a1"]) > 100 and len(by_arm["a2"]) > 100
    assert b"{not json" in by_arm["a1"]
    assert all(decode_datagram(d).dof == 7 for d in by_arm["a2"])
    assert sent_last in by_arm["a1"]


def test_a_recording_directory_that_does_not_exist_is_named(tmp_path: Path) -> None:
    raw = {"recording": {"dir": str(tmp_path / "nope")}, "arms": [{"id": "a", "host": "h"}]}
    with pytest.raises(ConfigError) as caught:
        parse_config(raw, source="<test>")
    assert caught.value.key == "recording.dir"
    assert "recording directory not found" in caught.value.problem
