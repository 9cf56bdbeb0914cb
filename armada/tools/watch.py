"""``armada watch``: a live view of any running deployment, read over Zenoh.

    Zenoh subscribers  arm/*/link|status|errors|thermal, fleet/alarms/*/*
        (Zenoh's threads only append raw samples to a bounded inbox)
    --> Board.feed: decode with armada.contract.payloads, keep the latest per arm and the alarm feed
    --> every 0.25 s: a rich table (a terminal) or plain lines (a pipe or a file)

At start the view asks the gateways' and the fleet service's queryables for the current
state, so it is complete at once instead of after the first periodic round; the fleet
service's active alarms are asked again every ``RESYNC_S`` (on a thread of its own), so a
transition the subscriber missed is put right (``Board.resync``).

Which arms have a row, and what a row says: ``armada.tools.watch_board``.

Bounds on what the bus can make the view hold: ``MAX_ARMS`` rows, ``MAX_ALARMS`` active
alarms, ``INBOX_LIMIT`` samples of at most ``MAX_SAMPLE_BYTES`` waiting, ``FEED_LIMIT``
transitions in the feed,
``MAX_REPLIES`` replies of at most ``MAX_REPLY_BYTES`` to one ask of the active alarms.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TextIO

from pydantic import ValidationError

from armada.contract import keys, payloads
from armada.runtime import zclient
from armada.runtime.display import clean
from armada.tools.watch_board import (  # the board; its names importable from here as before
    DROP_AFTER_S,
    FEED_LIMIT,
    FLEET_REPLY_LIMIT,
    MAX_ALARMS,
    MAX_ARMS,
    MAX_KEY_CHARS,
    MAX_SAMPLE_BYTES,
    SILENT_AFTER_S,
    ArmRow,
    Board,
    alarms_text,
    bad_text,
    errors_text,
    event_line,
    event_text,
    hottest_text,
    loss_text,
    rate_text,
    render,
    summary_line,
)

__all__ = [
    "DROP_AFTER_S",
    "FEED_LIMIT",
    "FLEET_REPLY_LIMIT",
    "INBOX_LIMIT",
    "MAX_ALARMS",
    "MAX_ARMS",
    "MAX_KEY_CHARS",
    "MAX_REPLIES",
    "MAX_REPLY_BYTES",
    "MAX_SAMPLE_BYTES",
    "PLAIN_SUMMARY_S",
    "REFRESH_S",
    "RESYNC_S",
    "RESYNC_TIMEOUT_S",
    "SILENT_AFTER_S",
    "ArmRow",
    "Board",
    "Inbox",
    "Resync",
    "add_arguments",
    "alarms_text",
    "apply_answers",
    "ask_active",
    "bad_text",
    "errors_text",
    "event_line",
    "event_text",
    "hottest_text",
    "loss_text",
    "rate_text",
    "render",
    "run",
    "summary_line",
    "take_samples",
    "view_loop",
    "watching",
]

_logger = logging.getLogger(__name__)

#: Samples waiting to be decoded at most; older ones are dropped (the view shows the latest).
INBOX_LIMIT = 10_000
REFRESH_S = 0.25
#: The active alarms are asked of the fleet service this often, so that a transition the
#: subscriber missed (a dropped link, a restarted router) is put right within this long.
RESYNC_S = 10.0
#: How long one ask waits for the fleet service's replies.
RESYNC_TIMEOUT_S = 2.0
#: Replies to one ask that are read at most, and the bytes of one (1000 alarms are about
#: 0.5 MB); anyone on the bus can answer, so the rest are counted bad and ignored.
MAX_REPLIES = 16
MAX_REPLY_BYTES = 4 * 1024 * 1024
#: Plain mode: one summary line per arm this often (alarm transitions print at once).
PLAIN_SUMMARY_S = 5.0
_EVENT_NAMES: tuple[keys.EventKey, ...] = ("link", "status", "errors", "thermal")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    zclient.add_arguments(parser, what="a router or gateway peer")
    parser.add_argument(
        "--plain", action="store_true", help="plain lines even on a terminal (default: auto)"
    )
    parser.add_argument(
        "--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)"
    )


# --- Zenoh ---------------------------------------------------------------------------------


class Inbox:
    """Raw samples handed over by Zenoh's threads (bounded: the oldest go first), and the
    answers of the resync thread."""

    def __init__(self) -> None:
        self._items: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=INBOX_LIMIT)
        #: (asked at, the payload of each reply, replies refused); the latest two at most
        self._answers: collections.deque[tuple[float, list[bytes], int]] = collections.deque(
            maxlen=2
        )
        #: samples refused for their size or their key's length, since the last take
        self._refused = 0
        self._lock = threading.Lock()

    def __call__(self, sample: Any) -> None:  # a Zenoh callback: append and return
        key = str(sample.key_expr)
        if len(sample.payload) > MAX_SAMPLE_BYTES or len(key) > MAX_KEY_CHARS:
            with self._lock:
                self._refused += 1
            return
        data = sample.payload.to_bytes()
        with self._lock:
            self._items.append((key, data))

    def take_refused(self) -> int:
        """The samples refused since the last call."""
        with self._lock:
            refused, self._refused = self._refused, 0
        return refused

    def drain(self) -> list[tuple[str, bytes]]:
        with self._lock:
            items = list(self._items)
            self._items.clear()
        return items

    def put_answer(self, asked_at: float, replies: list[bytes], refused: int) -> None:
        with self._lock:
            self._answers.append((asked_at, replies, refused))

    def drain_answers(self) -> list[tuple[float, list[bytes], int]]:
        with self._lock:
            answers = list(self._answers)
            self._answers.clear()
        return answers


def ask_active(
    session: Any, prefix: str, timeout_s: float = RESYNC_TIMEOUT_S
) -> tuple[list[bytes], int]:
    """The payload of every reply to ``fleet/alarms`` (the active alarms; none when no
    fleet service answers), at most ``MAX_REPLIES`` of at most ``MAX_REPLY_BYTES`` each,
    and how many replies were refused for those bounds."""
    import zenoh  # noqa: PLC0415 - the CLI parser must not import Zenoh

    found: list[bytes] = []
    refused = 0
    # every service's reply, not Zenoh's one latest per key: the answer is their union
    replies = session.get(
        keys.fleet_alarms_key(prefix),
        timeout=timeout_s,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    for reply in replies:
        if reply.ok is None:
            continue
        if len(found) < MAX_REPLIES and len(reply.ok.payload) <= MAX_REPLY_BYTES:
            found.append(reply.ok.payload.to_bytes())
        else:
            refused += 1
    return found, refused


class Resync:
    """A thread that asks the fleet service for the active alarms every ``every_s`` and
    hands the answer to the view through the inbox (never from a Zenoh callback)."""

    def __init__(self, session: Any, board: Board, inbox: Inbox, every_s: float = RESYNC_S):
        self._session, self._board, self._inbox, self._every_s = session, board, inbox, every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="watch-resync", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(RESYNC_TIMEOUT_S + 1.0)

    def _run(self) -> None:
        import zenoh  # noqa: PLC0415

        while not self._stop.wait(self._every_s):
            asked_at = self._board.clock()
            try:
                replies, refused = ask_active(self._session, self._board.prefix)
            except zenoh.ZError:  # the session is closing
                return
            # no answer: the fleet service is away; the board keeps what the feed says
            self._inbox.put_answer(asked_at, replies, refused)


def take_samples(board: Board, inbox: Inbox) -> list[payloads.AlarmEvent]:
    """Feed the board what came; the alarm transitions among it (for plain mode)."""
    board.bad_samples += inbox.take_refused()
    events = [board.feed_sample(key, data) for key, data in inbox.drain()]
    return [event for event in events if event is not None]


def apply_answers(board: Board, inbox: Inbox) -> tuple[int, int]:
    """Apply the resync thread's answers; the alarms they removed and added."""
    removed, added = board.resync_removed, board.resync_added
    for asked_at, replies, refused in inbox.drain_answers():
        _apply_answer(board, asked_at, replies, refused)
    return board.resync_removed - removed, board.resync_added - added


def _apply_answer(board: Board, asked_at: float, replies: list[bytes], refused: int) -> None:
    board.bad_samples += refused
    board.resync(asked_at, [_alarm_list(board, data) for data in replies])


@contextmanager
def watching(
    session: Any, board: Board, inbox: Inbox, resync_every_s: float | None = None
) -> Iterator[None]:
    """Subscribe the inbox to every watched key; fill the board from the queryables first;
    ask for the active alarms again every ``resync_every_s`` (default ``RESYNC_S``)."""
    prefix = board.prefix
    selectors = [keys.arm_selector(name, prefix=prefix) for name in _EVENT_NAMES]
    selectors.append(keys.fleet_alarm_selector(prefix=prefix))
    subscribers = [session.declare_subscriber(sel, inbox) for sel in selectors]
    try:
        for selector in selectors[:-1]:
            for reply in session.get(selector, timeout=2.0):
                if reply.ok is not None:
                    board.feed_sample(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
        asked_at = board.clock()
        _apply_answer(board, asked_at, *ask_active(session, prefix))
        resync = Resync(session, board, inbox, resync_every_s or RESYNC_S)
        resync.start()
        try:
            yield
        finally:
            resync.stop()
    finally:
        for subscriber in subscribers:
            subscriber.undeclare()


def _alarm_list(board: Board, data: bytes) -> list[payloads.AlarmEvent]:
    """The alarms of one ``fleet/alarms`` reply (what does not decode is counted bad)."""
    try:
        items = json.loads(data)
    except ValueError:
        board.bad_samples += 1
        return []
    if not isinstance(items, list):
        board.bad_samples += 1
        return []
    found = []
    for item in items:
        try:
            found.append(payloads.AlarmEvent.model_validate(item))
        except ValidationError:
            board.bad_samples += 1
    return found


# --- the loop ------------------------------------------------------------------------------


def view_loop(
    board: Board,
    inbox: Inbox,
    *,
    out: TextIO,
    plain: bool,
    until: Callable[[], bool],
) -> None:
    """Drain, decode and show until ``until()``; plain lines or a rich live table."""
    if plain:
        _plain_loop(board, inbox, out=out, until=until)
        return
    from rich.console import Console  # noqa: PLC0415
    from rich.live import Live  # noqa: PLC0415

    with Live(render(board), console=Console(file=out), refresh_per_second=4) as live:
        while not until():
            time.sleep(REFRESH_S)
            take_samples(board, inbox)
            apply_answers(board, inbox)
            board.expire()
            live.update(render(board))


def _plain_loop(board: Board, inbox: Inbox, *, out: TextIO, until: Callable[[], bool]) -> None:
    next_summary = 0.0
    shown_bad = (0, 0)
    while not until():
        for event in take_samples(board, inbox):
            print(event_line(event), file=out, flush=True)
        removed, added = apply_answers(board, inbox)
        if removed or added:
            print(
                f"resync with the fleet service: {removed} alarms removed (their clear was "
                f"missed), {added} added (their raise was missed)",
                file=out,
                flush=True,
            )
        for arm in board.expire():
            print(
                f"{clean(arm)}: removed (no data for {DROP_AFTER_S:.0f} s, no active alarm)",
                file=out,
                flush=True,
            )
        now = time.monotonic()
        if now >= next_summary:
            next_summary = now + PLAIN_SUMMARY_S
            alarmed = board.alarms_by_arm()
            at = board.clock()
            for arm, row in sorted(board.arms.items()):
                print(summary_line(row, alarmed.get(arm, []), now=at), file=out, flush=True)
            if (board.bad_samples, board.refused) != shown_bad:
                shown_bad = (board.bad_samples, board.refused)
                print(bad_text(board), file=out, flush=True)
        time.sleep(REFRESH_S)


def run(args: argparse.Namespace) -> int:
    options = zclient.ClientOptions.of(args)
    try:
        session = zclient.open_session(options)
    except zclient.ClientError as exc:
        print(f"armada watch: {exc}", file=sys.stderr)
        return 1
    board = Board(prefix=options.prefix)
    inbox = Inbox()
    started = time.monotonic()

    def until() -> bool:
        return args.duration is not None and time.monotonic() - started >= args.duration

    try:
        with watching(session, board, inbox):
            view_loop(
                board,
                inbox,
                out=sys.stdout,
                plain=args.plain or not sys.stdout.isatty(),
                until=until,
            )
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0
