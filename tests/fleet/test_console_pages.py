"""The console's routes over real HTTP, without a browser: bad input gets a clear 4xx and
changes nothing, POSTs need an operator, a token and the console's origin, the event
stream holds a bounded number of clients, a 100-arm fleet page renders within 200 ms, and
the vendored htmx is the pinned one.

A console on a real socket, fed by a stand-in for the fleet service's state (the engine's
``arms`` and ``active``, its ack/forget handler) and a real journal file; the end-to-end
path through the service is tests/test_console_browser.py's.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hashlib
import logging
import re
import socket
import statistics
import threading
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from armada.contract import payloads
from armada.contract.payloads import AlarmEvent, ArmSummary
from fleet.config import parse_fleet_config
from fleet.console import Console, Sources
from fleet.console.app import HERE, MAX_BODY_BYTES
from fleet.console.auth import (
    LOGIN_LOCKOUT_S,
    LOGIN_WINDOW_S,
    MAX_FAILED_LOGINS,
    LoginLimiter,
)
from fleet.errors import ConsoleError, LoginsRefusedError
from fleet.journal import Journal
from tests.support.console import OPERATOR, READER, web_config

RENDER_BOUND_S = 0.2


class FakeFleet:
    """The service's side: arms, active alarms, and the commands it was given."""

    def __init__(self, arms: int = 4) -> None:
        now = time.time()
        self.arms = [
            ArmSummary(
                arm=f"arm{i}",
                online=i % 7 != 3,
                status="idle",
                push_state="streaming" if i % 5 else "stale",
                active_alarms=1 if i % 4 == 0 else 0,
                hottest_joint=2,
                hottest_c=40.0 + i % 30,
                last_seen=now - i,
            )
            for i in range(1, arms + 1)
        ]
        self.active = [
            AlarmEvent(
                id=f"a{i:015d}",
                arm=f"arm{i}",
                kind="arm_error",
                state="raised",
                severity="critical" if i % 8 == 0 else "warning",
                code=0x100D,
                hex="0x100D",
                text="collision detected",
                raised_at=now - 60,
                fleet="f",
                detail={"source": "arm"},
            )
            for i in range(1, arms + 1)
            if i % 4 == 0
        ]
        self.commands: list[tuple[str, str, str, str]] = []

    async def ack(self, alarm_id: str, by: str, note: str) -> payloads.AckReply:
        self.commands.append(("ack", alarm_id, by, note))
        alarm = next(a for a in self.active if a.id == alarm_id)
        return payloads.AckReply(ok=True, alarm=alarm)

    async def forget(self, arm: str, by: str, reason: str) -> payloads.ForgetReply:
        self.commands.append(("forget", arm, by, reason))
        return payloads.ForgetReply(ok=True, arm=arm, arms=[arm])

    def sources(self) -> Sources:
        async def joints(arm: str) -> payloads.Joints | None:
            return None

        return Sources(
            fleet_id="f",
            key_prefix="",
            arms=lambda: self.arms,
            active=lambda: self.active,
            ack=self.ack,
            forget=self.forget,
            joints=joints,
        )


@asynccontextmanager
async def console(
    tmp_path: Path,
    fleet: FakeFleet,
    clock: Callable[[], float] = time.monotonic,
    sources: Sources | None = None,
    **section: Any,
) -> AsyncIterator[Console]:
    journal = Journal.open(tmp_path / "journal.sqlite3")
    raw = {
        "journal": {"path": str(tmp_path / "journal.sqlite3")},
        "console": {
            "enabled": True,
            "listen": "127.0.0.1:0",
            "web_config": str(web_config(tmp_path)),
            "operators": [OPERATOR[0]],
            **section,
        },
    }
    config = parse_fleet_config(raw, "<test>")
    served = Console(
        config.console,
        journal_path=journal.path,
        sources=sources or fleet.sources(),
        clock=clock,
    )
    await served.start()
    try:
        yield served
    finally:
        await served.close()
        journal.close()


def run(test: Callable[[], Any]) -> None:
    asyncio.run(test())


def client(served: Console, who: tuple[str, str] | None = OPERATOR) -> httpx.AsyncClient:
    return httpx.AsyncClient(base_url=served.url.rstrip("/"), auth=who, timeout=10.0)


async def token(http: httpx.AsyncClient, path: str) -> str:
    page = await http.get(path)
    found = re.search(r'name="csrf" value="([0-9a-f]+)"', page.text)
    assert found, page.text[:500]
    return found.group(1)


@pytest.mark.parametrize(
    "path",
    [
        "/?state=exploded",
        "/?sort=random",
        "/?site=" + "s" * 500,
        "/?unknown=1",
        "/?state=online&state=offline",
        "/alarms?arm=not%20an%20arm",
        "/alarms?since=yesterday",
        "/alarms?since=1e999",
        "/alarms?limit=0",
        "/alarms?limit=100000",
        "/alarms?before=-1",
        "/alarms?kind=nonsense",
        "/alarms?arm=%1b%5b31m",
    ],
)
def test_a_bad_parameter_is_400_and_says_why(tmp_path: Path, path: str) -> None:
    async def test() -> None:
        async with console(tmp_path, FakeFleet()) as served, client(served) as http:
            answer = await http.get(path)
            assert answer.status_code == 400, (path, answer.text)
            assert answer.text.startswith("400 bad request: ")

    run(test)


def test_unknown_arms_and_alarms_are_404(tmp_path: Path) -> None:
    async def test() -> None:
        fleet = FakeFleet()
        async with console(tmp_path, fleet) as served, client(served) as http:
            for path in ("/arms/nope", "/arms/x%20y", "/alarms/arm1/0123", "/alarms/arm1/a%2Fb"):
                assert (await http.get(path)).status_code == 404, path
            csrf = await token(http, f"/alarms/arm4/{fleet.active[0].id}")
            posted = await http.post(
                "/alarms/arm4/0000000000000000/ack",
                data={"csrf": csrf},
                headers={"Origin": served.url.rstrip("/")},
            )
            assert posted.status_code == 404
        assert fleet.commands == []

    run(test)


def test_an_ack_needs_an_operator_a_token_and_the_console_origin(tmp_path: Path) -> None:
    async def test() -> None:
        fleet = FakeFleet()
        alarm = fleet.active[0]
        path = f"/alarms/{alarm.arm}/{alarm.id}"
        async with console(tmp_path, fleet) as served:
            origin = {"Origin": served.url.rstrip("/")}
            async with client(served) as alice, client(served, READER) as bob:
                csrf = await token(alice, path)
                refused = [
                    await bob.post(path + "/ack", data={"csrf": csrf}, headers=origin),
                    await alice.post(path + "/ack", data={"csrf": "0" * 64}, headers=origin),
                    await alice.post(path + "/ack", data={}, headers=origin),
                    await alice.post(
                        path + "/ack", data={"csrf": csrf}, headers={"Origin": "http://evil"}
                    ),
                    await alice.post(
                        path + "/ack", data={"csrf": csrf}, headers={"Origin": "null"}
                    ),
                ]
                assert [r.status_code for r in refused] == [403] * 5
                assert 'id="ack"' not in (await bob.get(path)).text
                assert fleet.commands == []
                big = await alice.post(
                    path + "/ack", data={"csrf": csrf, "note": "x" * (MAX_BODY_BYTES * 128)}
                )
                assert big.status_code == 413
                long_note = await alice.post(
                    path + "/ack", data={"csrf": csrf, "note": "x" * 300}, headers=origin
                )
                assert long_note.status_code == 400
                extra = await alice.post(
                    path + "/ack", data={"csrf": csrf, "by": "mallory"}, headers=origin
                )
                assert extra.status_code == 400
                assert fleet.commands == []
                done = await alice.post(
                    path + "/ack", data={"csrf": csrf, "note": "on it"}, headers=origin
                )
                assert done.status_code == 303
            async with client(served, None) as anonymous:
                assert (await anonymous.post(path + "/ack", data={"csrf": csrf})).status_code == 401
        assert fleet.commands == [("ack", alarm.id, "alice", "on it")]

    run(test)


def test_the_event_stream_holds_a_bounded_number_of_clients(tmp_path: Path) -> None:
    async def test() -> None:
        async with console(tmp_path, FakeFleet(), max_clients=2) as served, client(served) as http:
            streams = [http.stream("GET", "/events") for _ in range(2)]
            opened = [await s.__aenter__() for s in streams]
            assert [r.status_code for r in opened] == [200, 200]
            third = await http.get("/events")
            assert third.status_code == 503 and third.headers["Retry-After"]
            served.transition(FakeFleet().active[0])
            lines = opened[0].aiter_lines()
            seen = [await anext(lines) for _ in range(6)]
            assert "event: change" in seen and any('"arm4"' in line for line in seen)
            for stream in streams:
                await stream.__aexit__(None, None, None)

    run(test)


def test_a_fleet_page_of_100_arms_renders_within_200_ms(tmp_path: Path) -> None:
    async def test() -> None:
        async with console(tmp_path, FakeFleet(100)) as served, client(served) as http:
            await http.get("/")  # templates compiled
            assert (await http.get("/")).text == (await http.get("/")).text  # (cached)
            times = []
            fleet = FakeFleet(100)
            for _ in range(10):
                served.transition(fleet.active[0])  # a change: rendered anew, not cached
                started = time.perf_counter()
                answer = await http.get("/")
                times.append(time.perf_counter() - started)
                assert answer.status_code == 200 and answer.text.count("data-arm=") == 100
            assert statistics.median(times) < RENDER_BOUND_S, times

    run(test)


def test_screens_told_of_one_change_share_one_render_on_one_thread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ten wall screens that refresh on the same notice cost one render, and renders never
    run on more than one thread at a time (each would keep the alarm loop off the GIL)."""
    # the ten answers may take over a second on a loaded machine: the cache outlives them
    monkeypatch.setattr("fleet.console.app.PAGE_CACHE_S", 60.0)

    async def test() -> None:
        fleet = FakeFleet(100)
        async with console(tmp_path, fleet) as served, client(served) as http:
            await http.get("/")
            for _ in range(3):
                served.transition(fleet.active[0])  # a change: every screen asks again
                before = served.renders
                answers = await asyncio.gather(*(http.get("/") for _ in range(10)))
                assert [a.status_code for a in answers] == [200] * 10
                assert len({a.text for a in answers}) == 1
                assert served.renders == before + 1
            before = served.renders  # ten different pages at once: ten renders, one thread
            paths = ["/?sort=name", "/alarms", *(f"/arms/arm{i}" for i in range(1, 9))]
            answers = await asyncio.gather(*(http.get(path) for path in paths))
            assert [a.status_code for a in answers] == [200] * 10
            assert served.renders == before + 10
            renderers = [t for t in threading.enumerate() if "console-render" in t.name]
            assert len(renderers) == 1, renderers
            bad = await asyncio.gather(*(http.get("/?state=exploded") for _ in range(3)))
            assert [a.status_code for a in bad] == [400] * 3  # a shared build's 400, each

    run(test)


def test_repeated_failed_logins_get_429_until_the_lockout_ends(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """From one client (every client here is 127.0.0.1): requests without credentials are
    no failure; MAX_FAILED_LOGINS wrong passwords, then every request is 429 with
    Retry-After, a right password too, and counted; after the lockout a right login works
    and a wrong one counts anew. The refusal and its end are logged once each."""
    now = [1000.0]
    caplog.set_level(logging.INFO, logger="fleet.console.auth")

    async def test() -> None:
        async with (
            console(tmp_path, FakeFleet(), clock=lambda: now[0]) as served,
            client(served, None) as anonymous,
            client(served, ("alice", "not-her-password")) as wrong,
            client(served, ("mallory", "guess")) as unknown,
            client(served) as right,
        ):
            for _ in range(2 * MAX_FAILED_LOGINS):  # a browser's first requests
                assert (await anonymous.get("/")).status_code == 401
            for attempt in range(MAX_FAILED_LOGINS):
                assert (await (wrong if attempt % 2 else unknown).get("/")).status_code == 401
            for who in (wrong, right, anonymous):  # the right password too: nothing checked
                refused = await who.get("/events")
                assert refused.status_code == 429, refused.text
                assert refused.headers["Retry-After"] == str(int(LOGIN_LOCKOUT_S))
            assert served.logins_refused == 3
            now[0] += LOGIN_LOCKOUT_S - 0.5
            refused = await right.get("/")
            assert (refused.status_code, refused.headers["Retry-After"]) == (429, "1")
            now[0] += 1.0
            assert (await right.get("/")).status_code == 200
            for _ in range(MAX_FAILED_LOGINS - 1):  # counted anew: not refused yet
                assert (await wrong.get("/")).status_code == 401
            assert (await right.get("/")).status_code == 200  # and a good login clears them
            for _ in range(MAX_FAILED_LOGINS - 1):
                assert (await wrong.get("/")).status_code == 401
            assert served.logins_refused == 4

    run(test)
    said = [r.getMessage() for r in caplog.records if r.name == "fleet.console.auth"]
    assert len([m for m in said if "refusing it" in m]) == 1, said
    assert len([m for m in said if "may log in again" in m]) == 1, said


def test_the_failed_login_table_is_bounded() -> None:
    now = [0.0]
    limiter = LoginLimiter(max_failures=2, max_clients=3, clock=lambda: now[0])
    for index in range(10):
        limiter.failed(f"10.0.0.{index}")
        limiter.failed(f"10.0.0.{index}")  # each refused, the oldest forgotten beyond 3
        assert limiter.clients == min(index + 1, 3)
    with pytest.raises(LoginsRefusedError):
        limiter.check("10.0.0.9")
    limiter.check("10.0.0.0")  # forgotten: may try again
    now[0] = LOGIN_LOCKOUT_S + LOGIN_WINDOW_S  # every window and refusal over: all go
    limiter.check("10.0.0.9")
    assert limiter.clients == 0


def test_the_console_serves_off_the_service_loop(tmp_path: Path) -> None:
    """While the service's loop (the alarm path) is busy, the console still answers what
    needs nothing of the service; the service's state is read on the service's loop."""
    fleet = FakeFleet()
    service_thread = threading.current_thread()
    seen: list[threading.Thread] = []

    def fleet_arms() -> list[ArmSummary]:
        seen.append(threading.current_thread())
        return fleet.arms

    sources = dataclasses.replace(fleet.sources(), arms=fleet_arms)

    async def test() -> None:
        async with console(tmp_path, fleet, sources=sources) as served:
            answered: list[float] = []

            def fetch() -> None:
                got = httpx.get(served.url + "static/console.css", timeout=5.0)
                assert got.status_code == 200
                answered.append(time.monotonic())

            fetcher = threading.Thread(target=fetch)
            blocked_until = time.monotonic() + 1.0
            fetcher.start()
            time.sleep(1.0)  # the service's loop does nothing else for a second
            fetcher.join(5.0)
            assert answered and answered[0] < blocked_until, "served only once the loop was free"
            async with client(served) as http:
                assert (await http.get("/")).status_code == 200
            assert seen and all(t is service_thread for t in seen)
            assert any(t.name == "armada-console" for t in threading.enumerate())
        assert not any(t.name == "armada-console" for t in threading.enumerate())

    run(test)


def test_a_console_that_cannot_listen_says_so_and_leaves_no_thread(tmp_path: Path) -> None:
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]

    async def test() -> None:
        with pytest.raises(ConsoleError, match=f"cannot listen on 127.0.0.1:{port}"):
            async with console(tmp_path, FakeFleet(), listen=f"127.0.0.1:{port}"):
                pass
        assert not any(t.name == "armada-console" for t in threading.enumerate())

    try:
        run(test)
    finally:
        taken.close()


def test_the_vendored_htmx_is_the_pinned_one() -> None:
    readme = (HERE / "static" / "README.md").read_text()
    pinned = re.search(r"`htmx.min.js` \| .* \| `([0-9a-f]{64})` \|", readme)
    assert pinned, "static/README.md names htmx.min.js's sha256"
    actual = hashlib.sha256((HERE / "static" / "htmx.min.js").read_bytes()).hexdigest()
    assert actual == pinned.group(1)


def _tls_site(directory: Path, client_auth: str) -> Path:
    """``armada certs init``'s metrics files, a web config with client certificates and no
    passwords: the identity is the certificate's CN (``prometheus`` for its client cert)."""
    from armada.tools.certs import init_site

    init_site(directory, metrics_hosts=["127.0.0.1"])
    path = directory / "web.yml"
    path.write_text(
        "tls_server_config:\n  cert_file: metrics.pem\n  key_file: metrics.key\n"
        f"  client_auth_type: {client_auth}\n  client_ca_file: ca.pem\n"
    )
    return path


@pytest.mark.parametrize("client_auth", ["RequireAndVerifyClientCert", "VerifyClientCertIfGiven"])
def test_a_client_certificate_is_the_identity(tmp_path: Path, client_auth: str) -> None:
    import ssl

    config = _tls_site(tmp_path / "site", client_auth)

    async def test() -> None:
        fleet = FakeFleet()
        site = tmp_path / "site"
        async with console(
            tmp_path, fleet, web_config=str(config), operators=["prometheus"]
        ) as served:
            assert served.url.startswith("https://")
            with_cert = ssl.create_default_context(cafile=site / "ca.pem")
            with_cert.load_cert_chain(site / "prometheus.pem", site / "prometheus.key")
            async with httpx.AsyncClient(
                base_url=served.url.rstrip("/"), verify=with_cert, timeout=10.0
            ) as http:
                page = await http.get("/")
                assert page.status_code == 200
                assert "prometheus (operator)" in page.text
            without = ssl.create_default_context(cafile=site / "ca.pem")
            async with httpx.AsyncClient(
                base_url=served.url.rstrip("/"), verify=without, timeout=10.0
            ) as http:
                if client_auth == "RequireAndVerifyClientCert":
                    with pytest.raises(httpx.HTTPError):
                        await http.get("/")
                else:
                    page = await http.get("/")
                    assert "anonymous (read-only)" in page.text

    run(test)


def test_operators_without_a_web_config_are_refused(tmp_path: Path) -> None:
    from fleet.errors import ConfigError

    raw = {
        "journal": {"path": str(tmp_path / "j.sqlite3")},
        "console": {"enabled": True, "operators": ["alice"]},
    }
    with pytest.raises(ConfigError, match="operators are named but no web_config"):
        parse_fleet_config(raw, "<test>")
    raw["console"] = {"enabled": True}  # read-only for all: fine
    assert parse_fleet_config(raw, "<test>").console.enabled
