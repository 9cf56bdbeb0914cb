"""``armada watch``: the live view over Zenoh, from a real gateway and published alarms."""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, cast

import pytest
import zenoh

from armada.contract import keys, payloads
from armada.runtime import zclient
from armada.tools import watch, watch_board
from armada.tools.watch import Board, Inbox, event_line, render, summary_line, watching
from fleet.config import FleetConfig
from fleet.service import FleetThread
from gateway.app import GatewayThread
from simulator import ArmSpec, SimulatorThread
from testbed.fleet import SyntheticArms, fleet_config, forget, link_payload
from testbed.gateway import LINK_WITHOUT_LOSS, free_tcp_port, gateway_config, zenoh_client
from testbed.processes import ARMADA
from testbed.waiting import wait_until


def alarm(state: payloads.AlarmState = "raised", **fields: object) -> payloads.AlarmEvent:
    base: dict[str, object] = {
        "id": "a1-arm_error-1",
        "arm": "a1",
        "kind": "arm_error",
        "state": state,
        "severity": "critical",
        "code": 0x100D,
        "hex": "0x100D",
        "text": "collision detected",
        "raised_at": 1_800_000_000.0,
    }
    base.update(fields)
    return payloads.AlarmEvent.model_validate(base)


def test_the_board_keeps_active_alarms_and_the_feed() -> None:
    board = Board()
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error"), alarm().encode())
    assert list(board.active) == ["a1-arm_error-1"]
    cleared = alarm("cleared", cleared_at=1_800_000_005.0)
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error"), cleared.encode())
    assert board.active == {}
    assert [e.state for e in board.feed] == ["raised", "cleared"]
    board.feed_sample(keys.arm_key("a1", "errors"), b"{not json")
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error"), b'{"id": 1}')
    assert board.bad_samples == 2
    line = event_line(cleared)
    assert "CLEARED" in line and "0x100D" in line and "collision detected" in line


def test_a_prefix_is_honoured() -> None:
    board = Board(prefix="site-a")
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error"), alarm().encode())  # other site
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error", "site-a"), alarm().encode())
    assert len(board.feed) == 1


def test_watch_shows_a_running_gateway_and_published_alarms(tmp_path: Path) -> None:
    with SimulatorThread([ArmSpec(model="RM75-6F")], host="127.0.0.1", base_port=0) as sim:
        zenoh_port = free_tcp_port()
        config = gateway_config([{"id": "a1", "port": sim.arms[0].tcp_port}], zenoh_port=zenoh_port)
        with GatewayThread(config) as gateway, zenoh_client(zenoh_port) as session:
            wait_until(lambda: gateway.arms["a1"].monitor.push_state == "streaming", what="a1")
            sim.inject(0, "arm_err", code=0x100D)
            proc = subprocess.Popen(
                [*ARMADA, "watch", "--connect", f"tcp/127.0.0.1:{zenoh_port}", "--duration", "6"],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            publisher = session.declare_publisher(keys.fleet_alarm_key("a1", "arm_error"))
            # the view subscribed (a sleep of 2 s was too short beside the parallel suite)
            # (zenoh's stub says bool; it is a MatchingStatus, always truthy: read .matching)
            wait_until(lambda: cast(Any, publisher.matching_status).matching, 8, "watch subscribed")
            publisher.put(alarm().encode())
            out, err = proc.communicate(timeout=20)
            publisher.undeclare()
    assert proc.returncode == 0, err
    assert "a1: status" in out and "push streaming" in out, out
    assert "system 0x100D collision detected" in out or "arm 0x100D" in out, out
    assert "RAISED" in out and "a1 arm_error 0x100D [critical] collision detected" in out, out


def test_the_terminal_view_renders_every_column() -> None:
    from rich.console import Console

    board = Board()
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error"), alarm().encode())
    board.feed_sample(keys.arm_key("a1", "link"), LINK_WITHOUT_LOSS)
    thermal = payloads.Thermal(arm="a1", ts=1.0, seq=5, temperature_c=[30.0, 61.5, 40.0])
    board.feed_sample(keys.arm_key("a1", "thermal"), thermal.encode())
    console = Console(record=True, width=160)
    console.print(render(board))
    text = console.export_text()
    assert "streaming" in text and "J2 61.5°C" in text and "collision detected" in text
    assert "J2 61.5°C" in summary_line(board.arms["a1"], board.alarms_of("a1"))


# --- which arms have a row ------------------------------------------------------------------


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def link(arm: str, push_state: payloads.PushState = "streaming") -> bytes:
    return link_payload(arm, push_state=push_state, push_target="127.0.0.1:1").encode()


def text_of(board: Board) -> str:
    from rich.console import Console

    console = Console(record=True, width=200)
    console.print(render(board))
    return console.export_text()


def test_a_silent_arm_is_shown_silent_and_kept_while_it_has_an_active_alarm() -> None:
    clock = Clock()
    board = Board(clock=clock)
    board.feed_sample(keys.arm_key("a1", "link"), link("a1"))
    row = board.arms["a1"]
    assert row.push_text(clock.now) == "streaming"
    clock.now += watch.SILENT_AFTER_S + 2  # the gateway says nothing of the arm any more
    assert row.push_text(clock.now) == "silent 5s"
    assert "push silent 5s -," in summary_line(row, [], now=clock.now)  # and no stale rate
    assert "silent 5s" in text_of(board) and "200/s" not in text_of(board)
    offline = alarm(id="a1-off", kind="arm_offline", code=None, hex=None, text="no data")
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_offline"), offline.encode())
    clock.now += watch.DROP_AFTER_S * 10
    assert board.expire() == [] and "a1" in board.arms  # an operator still needs it
    cleared = alarm("cleared", id="a1-off", kind="arm_offline", code=None, hex=None, text="x")
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_offline"), cleared.encode())
    assert "a1" in board.arms  # a clear by its condition is not a forget
    assert board.expire() == ["a1"] and board.arms == {}  # silent, nothing active: gone
    board.feed_sample(keys.arm_key("a1", "link"), link("a1"))  # data again: a row again
    assert board.arms["a1"].push_text(clock.now) == "streaming"


def test_a_silent_arm_without_alarms_goes_after_drop_after_and_a_live_one_stays() -> None:
    clock = Clock()
    board = Board(clock=clock)
    board.feed_sample(keys.arm_key("a1", "link"), link("a1", "down"))
    board.feed_sample(keys.arm_key("a2", "link"), link("a2"))
    clock.now += watch.DROP_AFTER_S - 1
    board.feed_sample(keys.arm_key("a1", "link"), link("a1", "down"))  # served, though down
    assert board.expire() == []
    clock.now += 1
    assert board.expire() == ["a2"] and list(board.arms) == ["a1"]
    assert board.arms["a1"].push_text(clock.now) == "down"
    board.feed_sample(keys.arm_key("a3", "status"), b"{not json")  # no sign of life
    assert "a3" not in board.arms and board.bad_samples == 1


def test_a_forgotten_arm_goes_at_once_with_its_alarms() -> None:
    clock = Clock()
    board = Board(clock=clock)
    for arm in ("a1", "a2"):
        board.feed_sample(keys.arm_key(arm, "link"), link(arm))
    for arm, kind in (("a1", "arm_error"), ("a1", "arm_offline"), ("a2", "arm_error")):
        event = alarm(id=f"{arm}-{kind}", arm=arm, kind=kind)
        board.feed_sample(keys.fleet_alarm_key(arm, kind), event.encode())
    because = {"cleared_because": "arm forgotten by alice: retired", "forgotten_by": "alice"}
    first = alarm("cleared", id="a1-arm_error", cleared_at=1_800_000_009.0, detail=because)
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_error"), first.encode())
    assert list(board.arms) == ["a2"] and list(board.active) == ["a2-arm_error"]
    again = alarm("cleared", id="a1-arm_offline", kind="arm_offline", detail=because)
    board.feed_sample(keys.fleet_alarm_key("a1", "arm_offline"), again.encode())
    assert list(board.arms) == ["a2"]  # the forget's other clears make nothing
    assert event_line(first).endswith("collision detected (arm forgotten by alice: retired)")
    assert "arm forgotten by alice" in text_of(board)


def test_an_alarm_of_an_arm_no_gateway_serves_has_a_row() -> None:
    board = Board(clock=Clock())
    board.take_alarm(alarm(arm="g1", kind="arm_offline"), announce=False)  # from fleet/alarms
    assert board.arms["g1"].push_text(board.clock()) == "no data"
    assert "g1" in text_of(board) and "no data" in text_of(board)


def test_rows_and_alarms_are_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(watch_board, "MAX_ARMS", 2)  # where the board reads them
    monkeypatch.setattr(watch_board, "MAX_ALARMS", 3)
    board = Board(clock=Clock())
    for arm in ("a1", "a2", "a3"):
        board.feed_sample(keys.arm_key(arm, "link"), link(arm))
    assert list(board.arms) == ["a1", "a2"]
    board.take_alarm(alarm(arm="a3", id="x"))  # no row for it: not tracked
    for n in range(5):
        board.take_alarm(alarm(arm="a1", id=f"a1-{n}"))
    assert list(board.active) == ["a1-0", "a1-1", "a1-2"]
    board.take_alarm(alarm("acknowledged", arm="a1", id="a1-2"))  # a known one still updates
    assert board.active["a1-2"].state == "acknowledged"
    assert board.refused == 4


# --- end to end: an arm dropped by its gateway, then forgotten by the fleet service ----------


def peer_conf(*, listen: list[str] = [], connect: list[str] = []) -> zenoh.Config:  # noqa: B006
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


@contextmanager
def peer(**endpoints: list[str]) -> Iterator[zenoh.Session]:
    session = zenoh.open(peer_conf(**endpoints))
    try:
        yield session
    finally:
        session.close()


BoardHas = Callable[[Callable[[], object]], bool]


def viewed() -> tuple[Board, Inbox, BoardHas]:
    """A board, its inbox, and ``board_has(predicate)``: the predicate once the board has
    taken what came (samples and resync answers), as the view loop does."""
    board = Board()
    inbox = Inbox()

    def board_has(predicate: Callable[[], object]) -> bool:
        for key, data in inbox.drain():
            board.feed_sample(key, data)
        watch.apply_answers(board, inbox)
        return bool(predicate())

    return board, inbox, board_has


def bus_and_fleet(tmp_path: Path) -> tuple[str, str, FleetConfig]:
    """The gateways' bus endpoint, the fleet service's own, and its config (a peer of the
    bus that listens on its own)."""
    bus = f"tcp/127.0.0.1:{free_tcp_port()}"
    fleet_at = f"tcp/127.0.0.1:{free_tcp_port()}"
    config = fleet_config(
        tmp_path / "journal.sqlite3", mode="peer", listen=[fleet_at], connect=[bus]
    )
    return bus, fleet_at, config


def test_the_board_drops_an_arm_once_the_fleet_service_forgets_it(tmp_path: Path) -> None:
    bus, fleet_at, config = bus_and_fleet(tmp_path)
    board, inbox, board_has = viewed()

    with (
        peer(listen=[bus]) as gateway_side,
        SyntheticArms(gateway_side, ["w2"], period_s=0.5),
        FleetThread(config),
        peer(connect=[bus, fleet_at]) as viewer,
        watching(viewer, board, inbox),
    ):
        with SyntheticArms(gateway_side, ["w1"], period_s=0.5):
            wait_until(lambda: board_has(lambda: {"w1", "w2"} <= set(board.arms)))
        # w1's gateway no longer serves it: its stream stops, its token goes, and the
        # fleet service raises arm_offline; the board keeps the row for that alarm
        wait_until(
            lambda: board_has(lambda: board.alarms_of("w1")), what="w1's arm_offline on the board"
        )
        assert [a.kind for a in board.alarms_of("w1")] == ["arm_offline"]
        assert "w1" in board.arms
        (reply,) = forget(viewer, "arm=w1;by=alice;reason=retired")
        assert reply.ok and [e.kind for e in reply.cleared] == ["arm_offline"]
        wait_until(lambda: board_has(lambda: "w1" not in board.arms), what="w1's row to go")
        assert board.alarms_of("w1") == []
        assert board.arms["w2"].push_text(board.clock()) == "streaming"


# --- resync: what the subscriber missed is put right from the fleet service's answer --------


def test_a_resync_removes_missed_clears_and_adds_missed_raises_but_nothing_newer() -> None:
    clock = Clock()
    board = Board(clock=clock)
    board.take_alarm(alarm(id="a1-1", seq=1))  # taken at 1000
    board.take_alarm(alarm(id="a1-2", seq=2, state="acknowledged", acked_at=1.0, acked_by="bo"))
    clock.now = 1010.0
    board.take_alarm(alarm(id="a1-3", seq=3))  # taken after the ask below
    board.take_alarm(alarm(id="a1-4", seq=4))
    board.take_alarm(alarm(id="a1-4", seq=6, state="cleared", cleared_at=2.0))
    # asked at 1005: a1-1's clear was missed; a1-3 came after the answer was taken; a1-2 is
    # listed as it was before its ack; a1-4 as it was before the clear the board has seen;
    # a1-5 was raised while the feed was away
    answer = [
        alarm(id="a1-2", seq=1),
        alarm(id="a1-4", seq=4),
        alarm(id="a1-5", seq=5),
    ]
    board.resync(1005.0, [answer])
    assert sorted(board.active) == ["a1-2", "a1-3", "a1-5"]
    assert board.active["a1-2"].state == "acknowledged"  # the newer transition stays
    assert (board.resync_removed, board.resync_added) == (1, 1)
    assert [e.id for e in board.feed][-1] == "a1-4"  # a resync announces nothing
    # the answers of several fleet services are one set; one that may be cut short
    # (as long as the limit) adds but removes nothing
    board.resync(1020.0, [[alarm(id="a1-2", seq=2)], []])
    assert sorted(board.active) == ["a1-2"]
    full = [alarm(id=f"b-{n}", arm="b", seq=10 + n) for n in range(watch.FLEET_REPLY_LIMIT)]
    board.take_alarm(alarm(id="a1-9", seq=9))
    clock.now = 1030.0
    board.resync(1025.0, [full])
    assert "a1-9" in board.active and len(board.active) == 2 + watch.FLEET_REPLY_LIMIT


def test_the_reply_limit_is_the_fleet_services() -> None:
    from fleet.queries import MAX_HISTORY_ROWS

    assert watch.FLEET_REPLY_LIMIT == MAX_HISTORY_ROWS


def router_conf(listen: str, connect: list[str]) -> zenoh.Config:
    conf = peer_conf(listen=[listen], connect=connect)
    conf.insert_json5("mode", '"router"')
    return conf


def test_a_clear_missed_while_the_router_was_down_goes_at_the_next_resync(
    tmp_path: Path,
) -> None:
    """The view reaches the bus through a router; the router goes while an alarm clears
    (the clear is published once, and the view's subscriber never sees it), then comes
    back on its port. The next resync removes the alarm."""
    bus, fleet_at, config = bus_and_fleet(tmp_path)
    routed = f"tcp/127.0.0.1:{free_tcp_port()}"
    board, inbox, board_has = viewed()

    router = zenoh.open(router_conf(routed, [bus, fleet_at]))
    try:
        with (
            peer(listen=[bus]) as gateway_side,
            SyntheticArms(gateway_side, ["w1"], period_s=0.5) as arms,
            FleetThread(config),
            zclient.open_session(zclient.ClientOptions((routed,))) as viewer,
            watching(viewer, board, inbox, resync_every_s=0.5),
        ):
            wait_until(lambda: board_has(lambda: "w1" in board.arms), what="w1 on the board")
            arms.set_errors("w1", 0x100D)
            wait_until(lambda: board_has(lambda: board.alarms_of("w1")), what="the alarm")
            router.close()
            arms.set_errors("w1")
            wait_until(
                lambda: active_alarms(gateway_side) == [],
                what="the fleet service to clear the alarm",
            )
            time.sleep(1.0)  # resyncs without an answer change nothing
            assert board_has(lambda: board.alarms_of("w1")), "the view cannot know yet"
            router = zenoh.open(router_conf(routed, [bus, fleet_at]))
            wait_until(  # the client's reconnection, then a resync
                lambda: board_has(lambda: not board.alarms_of("w1")),
                30.0,
                what="the resync to remove the alarm",
            )
            assert board.resync_removed == 1
            assert board.feed[-1].state == "raised"  # the clear itself never came
    finally:
        router.close()


def active_alarms(session: zenoh.Session) -> list[object] | None:
    """The fleet service's active alarms (its ``fleet/alarms`` reply); None without one."""
    replies = [r.ok for r in session.get(keys.fleet_alarms_key(), timeout=2.0) if r.ok]
    return json.loads(replies[0].payload.to_bytes()) if replies else None


def test_answers_to_an_ask_are_bounded_in_number_and_size() -> None:
    """Anyone on the bus can answer ``fleet/alarms``: at most MAX_REPLIES replies of at most
    MAX_REPLY_BYTES are read, the others counted."""
    big = b"[" + b" " * watch.MAX_REPLY_BYTES + b"]"

    def answer(query: zenoh.Query) -> None:
        query.reply(query.key_expr, big)
        for _ in range(watch.MAX_REPLIES + 3):
            query.reply(query.key_expr, b"[]")

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with peer(listen=[endpoint]) as fleet_side, peer(connect=[endpoint]) as viewer:
        queryable = fleet_side.declare_queryable(keys.fleet_alarms_key(), answer)
        try:
            wait_until(lambda: watch.ask_active(viewer, "")[0], what="the queryable")
            replies, refused = watch.ask_active(viewer, "")
        finally:
            queryable.undeclare()
    assert replies == [b"[]"] * watch.MAX_REPLIES
    assert refused == 4
    board = Board()
    board.take_alarm(alarm())
    board.resync(board.clock() + 1.0, [])  # no answer: nothing is removed
    assert list(board.active) == ["a1-arm_error-1"]


# --- what the bus can send to the view (issue 19, item 5.5) -----------------------------------

#: What a controller (through the gateway) or any peer can put in a text field: rich markup,
#: an OSC that retitles the terminal, a CSI that clears it, a bidirectional override.
MARKUP = "[/]"
TITLE = "\x1b]0;pwned\x07"
CLEAR = "\x1b[2J"
OVERRIDE = "\u202e"


class Publishing:
    """Publishes the hostile samples every 0.2 s from a thread, until the block ends."""

    def __init__(self, session: zenoh.Session, samples: dict[str, bytes]) -> None:
        self._session, self._samples = session, samples
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hostile-samples", daemon=True)

    def __enter__(self) -> Publishing:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        while not self._stop.wait(0.2):
            for key, body in self._samples.items():
                self._session.put(key, body)


def hostile_samples(raised_at: float = 1_800_000_000.0) -> dict[str, bytes]:
    status = payloads.Status(arm="h1", ts=1.0, seq=1, status=f"{MARKUP} idle {CLEAR}")
    event = alarm(arm="h1", id="h1-1", text=f"{TITLE}fault{OVERRIDE}", raised_at=raised_at)
    return {
        keys.arm_key("h1", "link"): link("h1"),
        keys.arm_key("h1", "status"): status.encode(),
        keys.fleet_alarm_key("h1", "arm_error"): event.encode(),
    }


def run_plain_watch(endpoint: str, duration_s: int) -> subprocess.CompletedProcess[str]:
    """``armada watch --plain`` for ``duration_s``: its exit status, lines and stderr."""
    return subprocess.run(
        [*ARMADA, "watch", "--plain", "--connect", endpoint, "--duration", str(duration_s)],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )


def run_watch_on_a_terminal(endpoint: str, duration_s: float) -> tuple[int, bytes]:
    """``armada watch`` with a pseudo-terminal as its output (the rich view), 200 columns:
    its exit status and every byte it wrote."""
    import fcntl
    import pty
    import struct
    import termios

    main_fd, terminal_fd = pty.openpty()
    fcntl.ioctl(terminal_fd, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 200, 0, 0))
    env = {**os.environ, "COLUMNS": "200", "LINES": "40", "TERM": "xterm-256color"}
    command = [*ARMADA, "watch", "--connect", endpoint, "--duration", str(duration_s)]
    proc = subprocess.Popen(command, stdout=terminal_fd, stderr=subprocess.PIPE, env=env)
    os.close(terminal_fd)
    written = bytearray()
    try:
        while True:
            try:
                chunk = os.read(main_fd, 65536)
            except OSError:  # EIO: the terminal's other end is closed, the view is gone
                break
            if not chunk:
                break
            written += chunk
        code = proc.wait(20)
    finally:
        os.close(main_fd)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.stderr is not None
    errors = proc.stderr.read()
    assert b"Traceback" not in errors, errors.decode(errors="replace")
    return code, bytes(written)


def test_the_terminal_view_shows_markup_and_escapes_from_the_bus_as_text() -> None:
    """A ``[/]`` in a status froze the rich view (MarkupError, exit 1), and escape
    sequences in the bus's text reached the terminal."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with peer(listen=[endpoint]) as bus, Publishing(bus, hostile_samples()):
        code, written = run_watch_on_a_terminal(endpoint, 4.0)
    text = written.decode(errors="replace")
    assert code == 0, text[-2000:]
    assert f"{MARKUP} idle \\x1b[2J" in text  # the status as it is, its escape shown
    assert "\\x1b]0;pwned\\x07fault\\u202e" in text
    assert TITLE.encode() not in written and CLEAR.encode() not in written
    assert OVERRIDE.encode() not in written


def test_plain_lines_show_escapes_and_absurd_times_without_crashing() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with peer(listen=[endpoint]) as bus, Publishing(bus, hostile_samples(raised_at=1e300)):
        done = run_plain_watch(endpoint, 6)
    assert done.returncode == 0, done.stderr
    assert "? RAISED       h1 arm_error" in done.stdout  # raised_at 1e300: no such time
    assert "\\x1b]0;pwned\\x07fault\\u202e" in done.stdout
    assert f"h1: status {MARKUP} idle \\x1b[2J, push streaming" in done.stdout
    assert "\x1b" not in done.stdout and OVERRIDE not in done.stdout


def test_samples_over_the_size_bound_are_refused_and_said() -> None:
    # A hostile peer does not go through the model (which bounds status to 64 characters).
    big = json.dumps({"arm": "big", "ts": 1.0, "seq": 1, "status": "x" * watch.MAX_SAMPLE_BYTES})
    samples = {keys.arm_key("big", "status"): big.encode(), keys.arm_key("ok", "link"): link("ok")}
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with peer(listen=[endpoint]) as bus, Publishing(bus, samples):
        done = run_plain_watch(endpoint, 6)
    assert done.returncode == 0, done.stderr
    assert "ok: status -, push streaming" in done.stdout
    assert "big:" not in done.stdout  # never decoded, never a row
    assert (
        "refused so far: " in done.stdout and " bad samples (undecodable, over 65536" in done.stdout
    )
