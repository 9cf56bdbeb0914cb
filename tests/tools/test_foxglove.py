"""``armada foxglove``: the live view, read by a real Foxglove WebSocket client.

simulator -> gateway (a Zenoh peer on 127.0.0.1) -> ``armada foxglove`` (a process, Zenoh
client of the gateway, WebSocket server on a free port) -> ``node client.mjs``: the
``@foxglove/ws-protocol`` client (tests/foxglove_client, installed with npm on first use)
lists the channels, subscribes to one arm's joints and gets the simulator's values.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

from armada.contract import keys, payloads
from armada.contract.protocol.decode import decode_datagram
from armada.runtime.mcapfile import json_schema
from armada.tools.foxglove_view import parse_listen
from armada.tools.record import ACTIVE_ALARMS_TOPIC, active_alarms_schema
from gateway.app import GatewayThread
from simulator import ArmSpec, SimulatorThread
from testbed.gateway import free_tcp_port, gateway_config, zenoh_client
from testbed.paths import REPO
from testbed.processes import ArmadaProcess
from testbed.waiting import wait_until

CLIENT = REPO / "tests" / "foxglove_client"
LAYOUT = REPO / "config" / "foxglove" / "armada-layout.json"


def node_client() -> list[str]:
    """``node client.mjs``; npm installs its two packages into tests/foxglove_client once."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        if os.environ.get("CI"):
            raise AssertionError("node and npm are needed for the Foxglove client test")
        pytest.skip("node/npm not installed")
    if not (CLIENT / "node_modules" / "@foxglove" / "ws-protocol").is_dir():
        subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=CLIENT, check=True, timeout=300)
    return [node, str(CLIENT / "client.mjs")]


def run_client(
    url: str, topic: str, count: int, *, timeout_ms: int = 15000, ok_codes: tuple[int, ...] = (0,)
) -> list[dict[str, Any]]:
    done = subprocess.run(
        [*node_client(), url, topic, str(count), str(timeout_ms)],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    events = [json.loads(line) for line in done.stdout.splitlines() if line.strip()]
    assert done.returncode in ok_codes, (done.stderr, events[-3:])
    return events


ALARM = payloads.AlarmEvent(
    id="0123456789abcdef",
    arm="a1",
    kind="arm_error",
    state="raised",
    severity="critical",
    code=0x100D,
    hex="0x100D",
    text="collision detected",
    raised_at=1_800_000_000.0,
)


def _advertised(ws_port: int) -> str:
    """The topics a client is told of, as one string (a client that only lists them)."""
    events = run_client(f"ws://127.0.0.1:{ws_port}", "-", 0, timeout_ms=1000, ok_codes=(0, 2))
    return " ".join(c["topic"] for e in events if e["event"] == "advertise" for c in e["channels"])


def test_listen_addresses_are_checked() -> None:
    assert parse_listen("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_listen("[::1]:0") == ("::1", 0)
    for bad in ("8765", "localhost:8765", "127.0.0.1:x", "127.0.0.1:70000"):
        with pytest.raises(ValueError):
            parse_listen(bad)


def test_a_foxglove_client_gets_an_arms_joints_as_the_simulator_sent_them() -> None:
    spec = ArmSpec(model="RM75-6F", motion=False)  # constant values: compared exactly
    with SimulatorThread([spec], host="127.0.0.1", base_port=0) as sim:
        zenoh_port, ws_port = free_tcp_port(), free_tcp_port()
        arm = {"id": "a1", "port": sim.arms[0].tcp_port, "cycle": 10}
        with GatewayThread(gateway_config([arm], zenoh_port=zenoh_port)):
            wait_until(lambda: sim.arms[0].datagrams_sent > 5, 15, "the push")
            connect, listen = f"tcp/127.0.0.1:{zenoh_port}", f"127.0.0.1:{ws_port}"
            view = ArmadaProcess(["foxglove", "--connect", connect, "--listen", listen])
            try:
                view.stderr.wait_for("serving")
                with zenoh_client(zenoh_port) as session:  # an alarm event, as the fleet's
                    session.put(keys.fleet_alarm_key("a1", "arm_error"), ALARM.encode())
                    wait_until(lambda: "alarm" in _advertised(ws_port), 10, "the alarm channel")
                events = run_client(f"ws://127.0.0.1:{ws_port}", "/arm/a1/joints", 5)
                assert view.stop(timeout_s=10) == 0, view.stderr.text()
            finally:
                view.kill()
            last = sim.arms[0].last_datagram
    assert last is not None
    sent = decode_datagram(last).joints

    assert events[0] == {"event": "serverInfo", "name": events[0]["name"]}
    assert events[0]["name"].startswith("armada")
    advertised = {c["topic"]: c for e in events if e["event"] == "advertise" for c in e["channels"]}
    assert "/arm/a1/joints" in advertised and "/arm/a1/state" in advertised
    alarms = advertised["/fleet/alarms/a1/arm_error"]
    assert json.loads(alarms["schema"])["title"] == "armada.contract.payloads.AlarmEvent"
    assert (
        json.loads(advertised["/fleet/active_alarms"]["schema"])["title"] == "armada.ActiveAlarms"
    )
    joints = advertised["/arm/a1/joints"]
    assert (joints["encoding"], joints["schemaEncoding"]) == ("json", "jsonschema")
    assert json.loads(joints["schema"]) == json_schema(payloads.Joints)
    assert json.loads(joints["schema"])["properties"]["temperature_c"]["type"] == "array"

    messages = [e for e in events if e["event"] == "message"]
    assert len(messages) == 5
    assert {m["topic"] for m in messages} == {"/arm/a1/joints"}
    for message in messages:
        body = payloads.Joints.model_validate(message["data"])
        assert body.arm == "a1"
        assert body.temperature_c == sent.temperature_c
        assert body.position_deg == sent.position_deg
        assert body.current_ma == sent.current_ma
    seqs = [m["data"]["seq"] for m in messages]
    assert seqs == sorted(seqs) and len(set(seqs)) == 5


def _paths(node: Any) -> list[str]:
    found: list[str] = []
    if isinstance(node, dict):
        for key, value in node.items():
            if key in ("value", "messagePath", "topicPath") and isinstance(value, str):
                found.append(value)
            found.extend(_paths(value))
    elif isinstance(node, list):
        for value in node:
            found.extend(_paths(value))
    return found


def test_the_layout_plots_fields_that_the_payload_schemas_have() -> None:
    layout = json.loads(LAYOUT.read_text())
    configs = layout["configById"]
    kinds = {panel.split("!")[0] for panel in configs}
    assert {"Plot", "Table"} <= kinds
    paths = _paths(configs)
    assert paths
    for path in paths:
        topic, _, field = path.partition(".")
        key = topic.lstrip("/")
        derived = topic == ACTIVE_ALARMS_TOPIC
        schema = active_alarms_schema() if derived else json_schema(_model(key))
        name = field.split("[")[0].split(".")[0].split("{")[0]
        assert not field or name in schema["properties"], path
    for name in ("temperature_c", "current_ma", "position_deg"):
        assert any(f"/joints.{name}[" in p for p in paths), name
    assert any("/force.force.force_n[" in p for p in paths)
    assert any(p.startswith("/fleet/active_alarms.alarms") for p in paths)


def _model(key: str) -> type[payloads.Payload]:
    parsed = keys.parse_arm_key(key)
    if parsed is not None:
        return payloads.ARM_PAYLOADS[parsed[1]]
    raise AssertionError(f"the layout names {key!r}, not a key of an arm")


def test_the_layout_is_valid_json_in_the_package(tmp_path: Path) -> None:
    assert LAYOUT.is_file()
    json.loads(LAYOUT.read_text())
