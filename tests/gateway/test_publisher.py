"""The publisher against real Zenoh sessions: what it puts, what it answers, in which bytes.

- every key's published bytes hold to its model in ``armada.contract.payloads`` (no field the model
  does not know, every value as the model reads it);
- telemetry is put only on keys someone subscribes to (Zenoh matching status), and a
  ``get`` still answers every key, with the bytes a subscriber would have received.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import orjson
import pytest
import zenoh

from armada.contract import keys, payloads
from armada.contract.protocol import decode_datagram
from armada.runtime import payloads as gateway_payloads
from armada.runtime.payloads import DatagramPayloads, encode_summary
from gateway.app import Gateway, GatewayThread
from gateway.push import PushPolicy
from simulator import ArmSpec, SimulatorThread
from testbed.gateway import free_tcp_port, gateway_config, zenoh_client
from testbed.paths import DATA
from testbed.waiting import wait_until

FAST = PushPolicy(check_interval_s=0.5, backoff_initial_s=0.05, backoff_max_s=0.2)
EVERY_SECTION = {
    "joint_speed": True,
    "lift_state": True,
    "hand": True,
    "aloha_state": True,
    "arm_current_status": True,
    "rm_plus_state": True,
    "rm_plus_base": True,
}


class Raw:
    """The last payload bytes of each key of a subscription (from Zenoh's thread)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.last: dict[str, bytes] = {}

    def __call__(self, sample: zenoh.Sample) -> None:
        parsed = keys.parse_arm_key(str(sample.key_expr))
        assert parsed is not None, sample.key_expr
        with self._lock:
            self.last[parsed[1]] = sample.payload.to_bytes()

    def names(self) -> set[str]:
        with self._lock:
            return set(self.last)


@contextmanager
def one_arm(spec: ArmSpec, custom: dict[str, bool]) -> Iterator[tuple[Any, Gateway, int]]:
    zenoh_port = free_tcp_port()
    with SimulatorThread([spec], host="127.0.0.1", base_port=0) as sim:
        arm = {"id": "a1", "port": sim.arms[0].tcp_port, "custom": custom}
        config = gateway_config([arm], zenoh_port=zenoh_port)
        with GatewayThread(config, policy=FAST) as gateway:
            yield sim, gateway, zenoh_port


def as_published(dumped: Any, body: Any) -> Any:
    """``dumped`` (the model's view) cut to what ``body`` (the published JSON) has."""
    if isinstance(body, dict) and isinstance(dumped, dict):
        assert set(body) <= set(dumped), set(body) - set(dumped)  # no field the model lacks
        return {field: as_published(dumped[field], value) for field, value in body.items()}
    if isinstance(body, list) and isinstance(dumped, list) and len(body) == len(dumped):
        return [as_published(d, b) for d, b in zip(dumped, body, strict=True)]
    return dumped


def assert_holds_to_model(name: str, payload: bytes) -> None:
    """Every field published, at every level, is the model's, with the value it reads."""
    body = orjson.loads(payload)
    dumped = payloads.ARM_PAYLOADS[name].decode(payload).model_dump(mode="json")
    assert as_published(dumped, body) == body, name


def test_every_published_key_holds_to_its_payload_model() -> None:
    spec = ArmSpec(model="RM75-6F", sections=frozenset({"lift", "hand", "aloha", "plus"}))
    with one_arm(spec, EVERY_SECTION) as (_sim, _gateway, port), zenoh_client(port) as session:
        got = Raw()
        sub = session.declare_subscriber(keys.arm_selector("**", "a1"), got)
        every = set(payloads.ARM_PAYLOADS) - {"expand"}  # lift and expand exclude each other
        wait_until(lambda: every <= got.names(), timeout_s=15, what=f"every key of {every}")
        sub.undeclare()
        for name in sorted(every):
            assert_holds_to_model(name, got.last[name])


def test_only_subscribed_keys_are_put_while_get_answers_every_key() -> None:
    spec = ArmSpec(model="RM75-6F")
    with one_arm(spec, {}) as (sim, gateway, port), zenoh_client(port) as session:
        publisher = gateway.arms["a1"].publisher
        joints = Raw()
        sub = session.declare_subscriber(keys.arm_key("a1", "joints"), joints)
        wait_until(lambda: publisher.puts["joints"] > 100, what="joints put")
        assert publisher.puts["pose"] == publisher.puts["state"] == publisher.puts["force"] == 0
        replies = [r.ok for r in session.get(keys.arm_selector("**", "a1"), timeout=3.0) if r.ok]
        answered = {str(sample.key_expr): sample.payload.to_bytes() for sample in replies}
        for name in ("state", "joints", "pose", "force"):
            assert_holds_to_model(name, answered[keys.arm_key("a1", name)])
        assert publisher.puts["pose"] == 0  # answering built the payload; nothing was put
        pose = Raw()
        late = session.declare_subscriber(keys.arm_key("a1", "pose"), pose)
        wait_until(lambda: pose.names() == {"pose"}, what="pose once someone subscribes")
        late.undeclare()
        sub.undeclare()
        wait_until(lambda: not publisher._wanted, what="no key wanted after the undeclares")
        before = dict(publisher.puts)
        time.sleep(0.3)
        assert publisher.puts == before
        sim.inject(0, "stop_push")


def test_a_get_answers_the_bytes_a_subscriber_received() -> None:
    spec = ArmSpec(model="RM75-6F", sections=frozenset({"hand"}))
    custom = {"hand": True, "joint_speed": True}
    with one_arm(spec, custom) as (sim, gateway, port), zenoh_client(port) as session:
        monitor = gateway.arms["a1"].monitor
        got = Raw()
        sub = session.declare_subscriber(keys.arm_selector("**", "a1"), got)
        wait_until(lambda: {"state", "joints", "hand"} <= got.names(), what="telemetry")
        sim.inject(0, "stop_push")
        wait_until(lambda: not monitor.fresh, what="the push stopped")
        time.sleep(0.2)  # the last samples on their way
        replies = [r.ok for r in session.get(keys.arm_selector("**", "a1"), timeout=3.0) if r.ok]
        sub.undeclare()
    answered = {str(sample.key_expr): sample.payload.to_bytes() for sample in replies}
    for name in ("state", "joints", "pose", "force", "hand"):
        assert answered[keys.arm_key("a1", name)] == got.last[name], name
        assert orjson.loads(got.last[name])["seq"] == monitor.seq


@pytest.mark.parametrize("fixture", sorted(p.name for p in DATA.glob("*.json")))
def test_a_key_alone_and_beside_state_is_the_same_bytes(fixture: str) -> None:
    """A key's payload built alone (one orjson call) equals the one spliced from the
    section bytes that ``state`` serialised, and both hold to the key's model."""
    state = decode_datagram((DATA / fixture).read_bytes())
    summary, errors = encode_summary(state), orjson.dumps(gateway_payloads.errors_body(state))
    with_state = DatagramPayloads("a1", state, 1_700_000_000.25, 42, summary, errors)
    assert_holds_to_model("state", with_state.payload("state") or b"")
    for name in gateway_payloads.SECTIONS:
        alone = DatagramPayloads("a1", state, 1_700_000_000.25, 42, summary, errors)
        assert alone.payload(name) == with_state.payload(name), name
        if (payload := alone.payload(name)) is not None:
            assert_holds_to_model(name, payload)
