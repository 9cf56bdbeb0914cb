"""The console's test stack and a real browser (Debian's chromium driven by Playwright).

One stack (testbed.threads.thread_stack): ``armada router`` (a process), simulated arms, a
gateway and a fleet service with ``[console]`` enabled (threads, Zenoh clients of the
router), a web config with two basic-auth users: ``alice`` (an operator) and ``bob`` (a
reader). Optionally a real Alertmanager fed by the service.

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
from pathlib import Path
from typing import Any

import bcrypt
import pytest

from gateway.push import PushPolicy
from simulator import ArmSpec
from testbed.threads import ThreadStack, thread_stack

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


@contextlib.contextmanager
def console_stack(
    tmp: Path, arms: list[str], *, alertmanager_url: str | None = None, **console: Any
) -> Iterator[ThreadStack]:
    """The in-process stack (testbed.threads) with the console enabled: still arms at
    cycle 10 (with their status: e-stops), alice and bob in the web config."""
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
    with thread_stack(
        [ArmSpec(motion=False)] * len(arms),
        arms=arms,
        every_arm={"cycle": CYCLE, "custom": {"arm_current_status": True}},
        policy=FAST_PUSH,
        gateway={"id": "gw-console-test"},
        fleet=sections,
        journal=tmp / "journal.sqlite3",
    ) as stack:
        yield stack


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
