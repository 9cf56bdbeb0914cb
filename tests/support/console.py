"""The console's test stack and a real browser (Debian's chromium driven by Playwright).

One stack: ``armada router`` (a process), simulated arms, a gateway and a fleet service
with ``[console]`` enabled (threads, Zenoh clients of the router), a web config with two
basic-auth users: ``alice`` (an operator) and ``bob`` (a reader). Optionally a real
Alertmanager fed by the service.

The browser is ``/usr/bin/chromium`` (apt); nothing downloads one. Without it a browser test
skips locally and fails in CI (``CI=true``). Screenshots go to ``$ARMADA_SCREENSHOTS`` (e.g.
``docs/img``), default a temporary directory.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import bcrypt
import httpx
import pytest
import zenoh

from armada.contract import keys
from fleet.service import FleetService, FleetThread
from gateway.app import GatewayThread
from gateway.config import parse_config
from gateway.push import PushPolicy
from simulator import ArmSpec, SimulatorThread
from testbed.fleet import fleet_config, query, zenoh_clients
from testbed.gateway import free_tcp_port
from testbed.processes import RouterProcess, router_process
from testbed.waiting import wait_until

CHROMIUM = "/usr/bin/chromium"
OPERATOR = ("alice", "alice-secret")
READER = ("bob", "bob-secret")
FAST_PUSH = PushPolicy(check_interval_s=0.5, backoff_initial_s=0.1, backoff_max_s=0.5)
CYCLE = 10
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def web_config(directory: Path) -> Path:
    """A web config with basic auth for alice and bob (bcrypt cost 4: fast tests)."""
    lines = ["basic_auth_users:"]
    for user, password in (OPERATOR, READER):
        hashed = bcrypt.hashpw(password.encode(), bcrypt.gensalt(4)).decode()
        lines.append(f"  {user}: {hashed}")
    path = directory / "web.yml"
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclass
class ConsoleStack:
    router: RouterProcess
    sim: SimulatorThread
    fleet: FleetService
    session: zenoh.Session
    arms: list[str]
    journal: Path
    config: Any
    _fleet_thread: FleetThread | None = None

    def restart_fleet(self) -> None:
        """Stop the fleet service and start it again with the same config (same port)."""
        assert self._fleet_thread is not None
        self._fleet_thread.__exit__(None, None, None)
        self._fleet_thread = FleetThread(self.config)
        self.fleet = self._fleet_thread.__enter__()

    @property
    def url(self) -> str:
        assert self.fleet.console_url is not None
        return self.fleet.console_url.rstrip("/")

    def inject(self, arm: str, fault: str, **params: Any) -> None:
        self.sim.inject(self.arms.index(arm), fault, **params)

    def client(self, who: tuple[str, str] | None = OPERATOR) -> httpx.Client:
        return httpx.Client(base_url=self.url, auth=who, timeout=10.0, follow_redirects=False)

    def active(self, arm: str) -> list[dict[str, Any]]:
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
def console_stack(
    tmp: Path, arms: list[str], *, alertmanager_url: str | None = None, **console: Any
) -> Iterator[ConsoleStack]:
    specs = [ArmSpec(motion=False)] * len(arms)
    with router_process(free_tcp_port()) as router, SimulatorThread(specs, base_port=0) as sim:
        gateway = parse_config(
            {
                "gateway": {"id": "gw-console-test", "check_interval": 0.5},
                "zenoh": {"mode": "client", "connect": [router.endpoint]},
                "metrics": {"listen": "127.0.0.1:0"},
                "arms": [
                    {
                        "id": arm,
                        "host": "127.0.0.1",
                        "port": sim.arms[i].tcp_port,
                        "udp_port": 0,
                        "cycle": CYCLE,
                        "custom": {"arm_current_status": True},
                    }
                    for i, arm in enumerate(arms)
                ],
            },
            source="<test>",
        )
        journal = tmp / "journal.sqlite3"
        sections: dict[str, Any] = {
            "console": {
                "enabled": True,
                "listen": "127.0.0.1:0",
                "web_config": str(web_config(tmp)),
                "operators": [OPERATOR[0]],
                **console,
            }
        }
        if alertmanager_url:
            sections["alertmanager"] = {"url": alertmanager_url, "resend_interval": 30}
        config = fleet_config(journal, connect=[router.endpoint], **sections)
        with GatewayThread(gateway, policy=FAST_PUSH), zenoh_clients(router.endpoint) as (session,):
            thread = FleetThread(config)
            fleet = thread.__enter__()
            stack = ConsoleStack(router, sim, fleet, session, arms, journal, config, thread)
            try:
                wait_until(lambda: _all_watched(stack), 20, "every arm at the fleet")
                yield stack
            finally:
                if stack._fleet_thread is not None:
                    stack._fleet_thread.__exit__(None, None, None)


def _all_watched(stack: ConsoleStack) -> bool:
    seen = {row["arm"] for body in query(stack.session, keys.fleet_arms_key()) for row in body}
    return set(stack.arms) <= seen


# --- the browser ---------------------------------------------------------------------------


def require_chromium() -> str:
    if shutil.which(CHROMIUM) is None and not Path(CHROMIUM).exists():
        message = f"{CHROMIUM} is missing (apt-get install chromium; ./dev setup does)"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    return CHROMIUM


def screenshot_dir() -> Path:
    configured = os.environ.get("ARMADA_SCREENSHOTS")
    path = Path(configured) if configured else Path(tempfile.gettempdir()) / "armada-screenshots"
    path.mkdir(parents=True, exist_ok=True)
    return path


@contextlib.contextmanager
def browser() -> Iterator[Any]:
    """A headless chromium with a fresh profile (Playwright's launch makes one each time)."""
    from playwright.sync_api import sync_playwright

    executable = require_chromium()
    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(
            executable_path=executable, headless=True, args=CHROMIUM_ARGS
        )
        try:
            yield launched
        finally:
            launched.close()
