"""The in-process stack: simulated arms and a gateway in threads of the test process.

For the tests that read the gateway's own objects (its monitors, its bound ports) or drive
the fleet service's (its console, a restart): the whole-system stack, every program its own
process, is :func:`testbed.stack.running_stack`.

Two shapes, one builder (:func:`thread_stack`):

- without ``fleet``: the gateway's Zenoh peer listens on a free port of 127.0.0.1
  (``zenoh_port``), for a test's :func:`testbed.gateway.zenoh_client`;
- with ``fleet`` (the fleet config's sections): ``armada router`` as a process, the gateway
  and a fleet service (a thread) both its clients, a Zenoh client of the router
  (``session``), and the builder waits until the service has a sample of every arm.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from armada.contract import keys
from fleet.config import FleetConfig
from fleet.service import FleetService, FleetThread
from gateway.app import Gateway, GatewayThread
from gateway.push import PushPolicy
from simulator import ArmSpec, SimulatorThread
from testbed.fleet import fleet_config, query, zenoh_clients
from testbed.gateway import FAST, free_tcp_port, gateway_config
from testbed.processes import RouterProcess, router_process
from testbed.waiting import wait_until

#: How long the builder waits for the fleet service to have a sample of every arm.
FLEET_SETTLED_S = 20.0


@dataclass
class ThreadStack:
    """What :func:`thread_stack` started. ``zenoh_port`` is the gateway's own listener
    (without a fleet); ``router``, ``session``, ``fleet`` come with a fleet."""

    sim: SimulatorThread
    gateway: Gateway
    arms: list[str]
    zenoh_port: int | None = None
    _router: RouterProcess | None = None
    _client: zenoh.Session | None = None
    fleet_config: FleetConfig | None = None
    journal: Path | None = None
    _fleet_thread: FleetThread | None = None
    _fleet: FleetService | None = None

    @property
    def fleet(self) -> FleetService:
        assert self._fleet is not None, "this stack has no fleet service (thread_stack(fleet=))"
        return self._fleet

    @property
    def router(self) -> RouterProcess:
        assert self._router is not None, "this stack has no router (thread_stack(fleet=))"
        return self._router

    @property
    def session(self) -> zenoh.Session:
        """The test's Zenoh client of the router."""
        assert self._client is not None, "this stack has no router (thread_stack(fleet=))"
        return self._client

    @property
    def console_url(self) -> str:
        """The fleet service's console (``fleet={"console": {"enabled": True, ...}}``)."""
        url = self.fleet.console_url
        assert url is not None, "the fleet service has no console ([console] enabled)"
        return url.rstrip("/")

    def index(self, arm: str) -> int:
        return self.arms.index(arm)

    def inject(self, arm: str, fault: str, **params: Any) -> None:
        self.sim.inject(self.index(arm), fault, **params)

    def restart_fleet(self) -> None:
        """Stop the fleet service and start it again with the same config (same ports)."""
        assert self._fleet_thread is not None and self.fleet_config is not None
        self._fleet_thread.__exit__(None, None, None)
        self._fleet_thread = None
        thread = FleetThread(self.fleet_config)
        self._fleet = thread.__enter__()
        self._fleet_thread = thread

    def seen_after(self, arm: str, ts: float) -> bool:
        """Whether the fleet service has a datagram-borne sample of the arm newer than ``ts``."""
        for body in query(self.session, keys.fleet_arms_key()):
            for row in body:
                if row["arm"] == arm and (row.get("last_seen") or 0) > ts:
                    return True
        return False

    def active(self, arm: str) -> list[dict[str, Any]]:
        """The arm's active alarms, as the service answers them."""
        found: list[dict[str, Any]] = []
        for body in query(self.session, f"{keys.fleet_alarms_key()}?arm={arm}"):
            found.extend(body)
        return found

    def wait_alarm(self, arm: str, kind: str, timeout_s: float = 15.0) -> dict[str, Any]:
        found: list[dict[str, Any]] = []

        def raised() -> bool:
            found[:] = [a for a in self.active(arm) if a["kind"] == kind]
            return bool(found)

        wait_until(raised, timeout_s, f"{kind} on {arm}")
        return found[0]


@contextlib.contextmanager
def thread_stack(
    specs: Sequence[ArmSpec],
    *,
    arms: Sequence[str] | None = None,
    arm_options: Sequence[Mapping[str, Any]] | None = None,
    every_arm: Mapping[str, Any] | None = None,
    policy: PushPolicy = FAST,
    gateway: Mapping[str, Any] | None = None,
    sections: Mapping[str, Mapping[str, Any]] | None = None,
    metrics_listen: str = "127.0.0.1:0",
    zenoh_port: int | None = None,
    fleet: Mapping[str, Any] | None = None,
    journal: Path | None = None,
) -> Iterator[ThreadStack]:
    """Start the simulator (one controller per spec) and the gateway, and with ``fleet``
    a router, a fleet service and a client; stop them all on exit.

    ``arms`` names the arms (``a1``, ``a2``... by default); each arm's config is
    ``every_arm`` then its ``arm_options`` entry over the simulator's port. ``gateway`` is
    the ``[gateway]`` section (its ``check_interval`` defaults to the policy's), ``sections``
    any other of the gateway's (``history``...); without a fleet its Zenoh peer listens on
    ``zenoh_port`` (default: a free port). ``fleet``
    holds the fleet config's sections (``rules``, ``console``, ``alertmanager``...: see
    :func:`testbed.fleet.fleet_raw_config`), its journal at ``journal``.
    """
    ids = list(arms) if arms is not None else [f"a{i + 1}" for i in range(len(specs))]
    options = list(arm_options) if arm_options is not None else [{} for _ in specs]
    if not len(ids) == len(options) == len(specs):
        raise ValueError(f"{len(specs)} specs, {len(ids)} arm ids, {len(options)} arm options")
    if (fleet is None) != (journal is None):
        raise ValueError("thread_stack: a fleet needs its journal, and a journal a fleet")
    if fleet is not None and zenoh_port is not None:
        raise ValueError(
            "thread_stack: with a fleet the gateway is the router's client (no zenoh_port)"
        )
    section = {"check_interval": policy.check_interval_s, **(gateway or {})}
    with contextlib.ExitStack() as exits:
        router = exits.enter_context(router_process(free_tcp_port())) if fleet is not None else None
        sim = exits.enter_context(SimulatorThread(list(specs), host="127.0.0.1", base_port=0))
        arm_configs = [
            {"id": arm, "port": sim.arms[i].tcp_port, **(every_arm or {}), **options[i]}
            for i, arm in enumerate(ids)
        ]
        if router is None and zenoh_port is None:
            zenoh_port = free_tcp_port()
        config = gateway_config(
            arm_configs,
            zenoh_port=zenoh_port,
            connect=[router.endpoint] if router is not None else (),
            **{name: dict(values) for name, values in (sections or {}).items()},
            gateway=section,
            metrics={"listen": metrics_listen},
        )
        running = exits.enter_context(GatewayThread(config, policy=policy))
        stack = ThreadStack(sim, running, ids, zenoh_port=zenoh_port)
        if router is not None and fleet is not None and journal is not None:
            stack._router = router
            stack.journal = journal
            stack.fleet_config = fleet_config(journal, connect=[router.endpoint], **fleet)
            (stack._client,) = exits.enter_context(zenoh_clients(router.endpoint))
            thread = FleetThread(stack.fleet_config)
            stack._fleet = thread.__enter__()
            stack._fleet_thread = thread
            exits.callback(_stop_fleet, stack)
            wait_until(
                lambda: all(stack.seen_after(arm, 0) for arm in ids),
                FLEET_SETTLED_S,
                "every arm at the fleet",
            )
        yield stack


def _stop_fleet(stack: ThreadStack) -> None:
    if stack._fleet_thread is not None:
        stack._fleet_thread.__exit__(None, None, None)
