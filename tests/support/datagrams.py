"""The tests' datagram fixtures (tests/data) and monitors fed with them."""

from __future__ import annotations

import json
from typing import Any

from armada.contract.protocol import decode_datagram
from gateway.monitor import ArmMonitor
from testbed.paths import DATA

#: Golden datagrams: the protocol README's samples and the current firmware's.
Doc = dict[str, Any]
STALE_AFTER_S = 0.5
#: The wall-clock time monitors built here say a datagram was received at.
RECEIVED_AT = 1_700_000_000.25


class ManualClock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


def fixture_bytes(name: str) -> bytes:
    return (DATA / name).read_bytes()


def fixture_doc(name: str) -> Doc:
    doc: Doc = json.loads(fixture_bytes(name))
    return doc


def fixture_variant(name: str, **changes: Any) -> bytes:
    doc = fixture_doc(name)
    doc.update(changes)
    return json.dumps(doc).encode()


def make_monitor(
    arm_id: str = "a1", clock: ManualClock | None = None, *, host: str = "127.0.0.1"
) -> ArmMonitor:
    return ArmMonitor(
        arm_id=arm_id,
        host=host,
        stale_after_s=STALE_AFTER_S,
        push_period_s=0.005,
        clock=clock or ManualClock(),
        wall_clock=lambda: RECEIVED_AT,
    )


def fed(data: bytes, arm_id: str = "a1", clock: ManualClock | None = None) -> ArmMonitor:
    """A monitor that accepted ``data`` at RECEIVED_AT."""
    monitor = make_monitor(arm_id, clock)
    monitor.accept(decode_datagram(data), RECEIVED_AT)
    return monitor
