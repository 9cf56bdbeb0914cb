"""The console in a real browser: Debian's chromium, driven by Playwright (no download).

The demo's three arms behind a gateway, a fleet service with the console, and a real
Alertmanager. The tests of the issue: the fleet page lists the arms; a fault injected into
the simulator shows on an open page without a reload within 1 s; an operator acknowledges
in the page and the journal, ``armada alarms`` and Alertmanager show who; a reader sees no
buttons and a forged POST gets 403; the pages work at phone width; the live stream
reconnects after the service restarts. The screenshots of docs/console.md are taken here
(``ARMADA_SCREENSHOTS=docs/img``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from armada.tools import demo
from testbed.alertmanager import Alertmanager, alertmanager_with_webhook
from testbed.gateway import free_tcp_port
from testbed.processes import run_armada
from testbed.threads import ThreadStack
from testbed.waiting import wait_until
from tests.support.console import (
    OPERATOR,
    READER,
    browser,
    console_stack,
    require_chromium,
    screenshot_dir,
)

ARMS = ["arm1", "arm2", "arm3"]
#: How soon a transition must show on an open page (the issue's bound).
LIVE_BOUND_S = 1.0
PHONE = {"width": 390, "height": 844}
WALL = {"width": 1920, "height": 1080}

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def chromium() -> Iterator[Any]:
    require_chromium()
    with browser() as launched:
        yield launched


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ThreadStack, Alertmanager]]:
    tmp = tmp_path_factory.mktemp("console")
    with (
        alertmanager_with_webhook(tmp) as (manager, _webhook),
        console_stack(
            tmp, ARMS, alertmanager_url=manager.url, listen=f"127.0.0.1:{free_tcp_port()}"
        ) as stack,
    ):
        yield stack, manager


def page_as(chromium: Any, stack: ThreadStack, who: tuple[str, str], **options: Any) -> Any:
    context = chromium.new_context(
        http_credentials={"username": who[0], "password": who[1]},
        viewport=options.pop("viewport", WALL),
        **options,
    )
    return context.new_page()


def open_page(
    chromium: Any, stack: ThreadStack, who: tuple[str, str], path: str, **options: Any
) -> Any:
    """A new page of ``who`` on ``path``, once its live stream is connected."""
    page = page_as(chromium, stack, who, **options)
    page.goto(stack.console_url + path)
    wait_live(page)
    return page


def shot(page: Any, name: str, prefix: str = "stack") -> Path:
    """A screenshot: the test stack's (``stack-*``), or the demo's (``console-*``: those of
    docs/console.md, see the last test)."""
    path = screenshot_dir() / f"{prefix}-{name}.png"
    page.screenshot(path=str(path), full_page=False)
    return path


def wait_live(page: Any) -> None:
    page.wait_for_selector("#live-status.ok", timeout=15_000)


def wait_critical(page: Any, selector: str = "#active tr.critical", timeout_s: float = 15) -> Any:
    """The first critical row the page shows (live: no reload)."""
    return page.wait_for_selector(selector, timeout=timeout_s * 1000)


def wait_trend(page: Any, what: str) -> None:
    """Reloads the arm page until its joints show a temperature trend (two samples)."""
    wait_until(
        lambda: (page.reload() or True) and page.query_selector("#joints svg.spark") is not None,
        20,
        what,
    )


def journaled(stack: ThreadStack, arm: str, alarm_id: str, state: str) -> list[dict[str, Any]]:
    """The journal's transitions of one alarm in one state, as ``armada alarms`` shows them."""
    done = run_armada("alarms", "--arm", arm, "--json", "--connect", stack.router.endpoint)
    assert done.returncode == 0, done.stderr
    history: list[dict[str, Any]] = json.loads(done.stdout)
    return [e for e in history if e["id"] == alarm_id and e["state"] == state]


def test_the_fleet_page_lists_every_arm(
    stack: tuple[ThreadStack, Alertmanager], chromium: Any
) -> None:
    console, _ = stack
    page = open_page(chromium, console, OPERATOR, "/")
    shown = page.eval_on_selector_all(
        "#fleet tbody tr[data-arm]", "rows => rows.map(r => r.dataset.arm)"
    )
    assert sorted(shown) == ARMS
    assert "alice (operator)" in page.inner_text("#who")
    page.context.close()


def test_a_fault_shows_on_an_open_page_within_a_second_and_an_operator_acks_it(
    stack: tuple[ThreadStack, Alertmanager], chromium: Any
) -> None:
    console, manager = stack
    page = open_page(chromium, console, OPERATOR, "/alarms")
    page.evaluate("window.__loaded = performance.timeOrigin")  # a reload would lose it
    console.inject("arm2", "arm_err", code=0x100D)
    row = wait_critical(page)
    shown_at = time.time()
    alarm = console.wait_alarm("arm2", "arm_error")
    assert shown_at - alarm["raised_at"] < LIVE_BOUND_S, "the page showed it late"
    assert page.evaluate("window.__loaded") is not None, "the page was reloaded"
    assert "arm2" in row.inner_text() and "critical" in row.inner_text()

    fleet = open_page(chromium, console, OPERATOR, "/")
    assert fleet.eval_on_selector("#fleet tbody tr", "r => r.dataset.arm") == "arm2"  # worst first
    shot(fleet, "fleet")
    fleet.context.close()

    page.click(f"#active tr[data-alarm='{alarm['id']}'] a[href^='/alarms/']")
    page.wait_for_selector("#meaning")
    assert "collided" in page.inner_text("#meaning")
    page.fill("#ack textarea[name=note]", "checking the cell; by=mallory")
    page.click("#ack button")
    page.wait_for_selector("#acked-by")
    assert page.inner_text("#acked-by") == "alice"
    assert page.query_selector("#ack") is None  # acknowledged: no second button
    shot(page, "alarm")

    # the journal, armada alarms and Alertmanager say who, as for `armada ack`
    acks = journaled(console, "arm2", alarm["id"], "acknowledged")
    assert len(acks) == 1 and acks[0]["acked_by"] == "alice" and acks[0]["seq"] > 0
    assert acks[0]["detail"]["ack_note"] == "checking the cell; by=mallory"
    endpoint = console.router.endpoint
    table = run_armada("alarms", "--active", "--arm", "arm2", "--connect", endpoint).stdout
    assert "acknowledged by alice" in table
    wait_until(
        lambda: (
            (manager.alert(alarm["id"]) or {}).get("annotations", {}).get("acked_by") == "alice"
        ),
        15,
        "Alertmanager's alert acknowledged by alice",
    )
    notes = manager.stored(alarm["id"])["annotations"]
    assert notes["remedy"].startswith("lower the collision protection level")
    page.context.close()


def test_a_reader_sees_no_buttons_and_a_forged_post_is_refused(
    stack: tuple[ThreadStack, Alertmanager], chromium: Any
) -> None:
    console, _ = stack
    console.inject("arm3", "joint_err", joint=2, bits=0x0008)
    alarm = console.wait_alarm("arm3", "joint_error")
    reader = page_as(chromium, console, READER)
    reader.goto(f"{console.console_url}/alarms/arm3/{alarm['id']}")
    assert "bob (read-only)" in reader.inner_text("#who")
    assert reader.query_selector("form#ack") is None
    reader.goto(f"{console.console_url}/arms/arm3")
    assert reader.query_selector("form#forget") is None
    assert reader.query_selector("button") is None
    reader.context.close()

    # a page of another origin makes the operator's browser post an ack (no token)
    operator = page_as(chromium, console, OPERATOR)
    operator.goto(console.console_url + "/")  # the browser has alice's credentials for the console
    action = f"{console.console_url}/alarms/arm3/{alarm['id']}/ack"
    forged = f"""<form id=f method=post action="{action}">
        <input name=note value=forged></form>"""
    operator.set_content(forged)
    with operator.expect_response(lambda r: "/ack" in r.url) as answer:
        operator.evaluate("document.getElementById('f').submit()")
    assert answer.value.status == 403
    still = console.wait_alarm("arm3", "joint_error")
    assert still["state"] == "raised" and still.get("acked_by") is None
    operator.context.close()


def test_an_operator_acknowledges_on_the_arm_page_and_forgets_the_arm(
    stack: tuple[ThreadStack, Alertmanager], chromium: Any
) -> None:
    console, _ = stack
    alarm = console.wait_alarm("arm3", "joint_error")  # (raised by the reader's test)
    page = page_as(chromium, console, OPERATOR)
    page.goto(console.console_url + "/arms/arm3")
    page.click(f"form.ack-one[action$='{alarm['id']}/ack'] button")
    page.wait_for_selector("#acked-by")
    assert page.inner_text("#acked-by") == "alice"
    page.goto(console.console_url + "/arms/arm3")
    page.fill("#forget input[name=reason]", "moved to cell 4")
    page.click("#forget button")
    page.wait_for_url(lambda url: "done=forgot" in url)
    cleared = [a for a in console.active("arm3") if a["id"] == alarm["id"]]
    assert cleared == []
    mine = journaled(console, "arm3", alarm["id"], "cleared")
    assert mine and mine[-1]["detail"]["forgotten_by"] == "alice"
    assert "moved to cell 4" in mine[-1]["detail"]["cleared_because"]
    page.context.close()


def test_the_pages_work_at_phone_width(
    stack: tuple[ThreadStack, Alertmanager], chromium: Any
) -> None:
    console, _ = stack
    page = page_as(chromium, console, OPERATOR, viewport=PHONE, is_mobile=True, has_touch=True)
    for path in ("/", "/alarms", "/arms/arm1"):
        page.goto(console.console_url + path)
        overflow = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
        assert overflow <= 0, f"{path} scrolls sideways by {overflow} px at phone width"
    page.goto(console.console_url + "/")
    cell = page.wait_for_selector("#fleet td[data-label=arm]")
    assert cell.is_visible()
    shot(page, "fleet-phone")
    page.context.close()


def test_the_arm_page_shows_link_and_joints(
    stack: tuple[ThreadStack, Alertmanager], chromium: Any
) -> None:
    console, _ = stack
    page = open_page(chromium, console, OPERATOR, "/arms/arm1")
    assert "streaming" in page.inner_text("#link")
    joints = page.query_selector_all("#joints tbody tr")
    assert len(joints) >= 6
    assert "°C" in joints[0].inner_text() and "mA" in joints[0].inner_text()
    wait_trend(page, "a temperature trend")
    assert page.query_selector("form#forget button") is not None
    shot(page, "arm")
    page.context.close()


def test_the_live_stream_reconnects_after_the_service_restarts(
    stack: tuple[ThreadStack, Alertmanager], chromium: Any
) -> None:
    console, _ = stack
    page = open_page(chromium, console, OPERATOR, "/alarms?arm=arm1")
    page.evaluate("window.__loaded = 1")
    console.restart_fleet()
    wait_until(lambda: "arm1" in _arms(console), 20, "arm1 back at the restarted service")
    wait_live(page)
    console.inject("arm1", "arm_err", code=0x1007)
    wait_critical(page)
    assert page.evaluate("window.__loaded") == 1, "the page was reloaded"
    page.context.close()


def _arms(console: ThreadStack) -> set[str]:
    snapshot = console.fleet.snapshot()
    return set() if snapshot is None else {a.arm for a in snapshot.arms}


def test_the_demo_serves_its_console_and_the_docs_screenshots_come_from_it(chromium: Any) -> None:
    """``armada demo``: its console lists the demo's arms, shows the collision with what it
    means, and an arm with its trend; these are the screenshots of docs/console.md."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "armada.tools.cli", "demo", "--duration", "45", "--plain"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    url = f"http://{demo.CONSOLE}"
    try:
        context = chromium.new_context(
            http_credentials={"username": "operator", "password": "demo"}, viewport=WALL
        )
        page = context.new_page()
        wait_until(lambda: _opens(page, url + "/", proc), 30, "the demo's console")
        wait_until(
            lambda: len(page.query_selector_all("#fleet tbody tr[data-arm]")) == 3,
            20,
            "the demo's three arms on the fleet page",
        )
        assert "operator (operator)" in page.inner_text("#who")
        wait_live(page)
        row = wait_critical(page, "#fleet tr[data-arm=arm2].critical", timeout_s=30)
        assert "critical" in row.inner_text()
        shot(page, "fleet", "console")
        page.goto(url + "/alarms?arm=arm2")
        page.click("#active tr.critical a[href^='/alarms/']")
        page.wait_for_selector("#meaning")
        shot(page, "alarm", "console")
        page.goto(url + "/arms/arm1")
        wait_trend(page, "arm1's temperature trend")
        shot(page, "arm", "console")
        phone = chromium.new_context(
            http_credentials={"username": "viewer", "password": "demo"},
            viewport=PHONE,
            is_mobile=True,
            has_touch=True,
        ).new_page()
        phone.goto(url + "/")
        assert "viewer (read-only)" in phone.inner_text("#who")
        shot(phone, "fleet-phone", "console")
        phone.context.close()
        context.close()
    finally:
        proc.terminate()
        proc.communicate(timeout=30)


def _opens(page: Any, url: str, proc: subprocess.Popen[str]) -> bool:
    if proc.poll() is not None:
        _, err = proc.communicate()
        raise AssertionError(f"armada demo exited ({proc.returncode}): {err[-2000:]}")
    try:
        return bool(page.goto(url, timeout=5_000).ok)
    except Exception:  # the console is not listening yet
        time.sleep(0.5)
        return False
