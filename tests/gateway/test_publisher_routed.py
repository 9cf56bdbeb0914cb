"""Paying only for subscribed keys holds for a gateway that is a client of a router.

    simulator arm a1 -> gateway (Zenoh client) -> armada router -> subscriber (client)

as a site runs it (and as issue 24's second harness measured it): the gateway's
publishers learn of subscribers through the router, so with only ``arm/*/joints``
subscribed only ``joints`` is put, and once nobody subscribes, nothing is.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import zenoh

from armada.contract import keys
from gateway.app import GatewayThread
from simulator import ArmSpec, SimulatorThread
from testbed.gateway import free_tcp_port, gateway_config
from testbed.waiting import wait_until as wait_for
from tests.system.test_scale_out import FAST, endpoint, open_client, router


def test_a_client_gateway_puts_only_the_keys_subscribed_at_the_router(tmp_path: Path) -> None:
    port = free_tcp_port()
    with (
        router("router.json5", port, free_tcp_port(), tmp_path),
        SimulatorThread([ArmSpec(model="RM75-6F")], host="127.0.0.1", base_port=0) as sim,
    ):
        arm = {"id": "a1", "port": sim.arms[0].tcp_port}
        config = gateway_config(
            [arm],
            zenoh_port=0,
            zenoh={"mode": "client", "listen": [], "connect": [endpoint(port)]},
        )
        with GatewayThread(config, policy=FAST) as gateway, open_client(port) as session:
            publisher = gateway.arms["a1"].publisher
            seen = threading.Event()

            def on_joints(_sample: zenoh.Sample) -> None:
                seen.set()

            sub = session.declare_subscriber(keys.arm_selector("joints"), on_joints)
            wait_for(seen.is_set, 20, "joints through the router")
            wait_for(lambda: publisher.puts["joints"] > 100, 20, "joints put")
            assert {k for k, n in publisher.puts.items() if n} == {"joints"}, publisher.puts
            sub.undeclare()
            wait_for(lambda: not publisher._wanted, 10, "nothing wanted once nobody listens")
            before = dict(publisher.puts)
            time.sleep(0.3)
            assert publisher.puts == before
            sim.inject(0, "stop_push")
