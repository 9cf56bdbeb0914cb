"""The fleet service's outbox: a burst of alarms in groups, a slow disk, a SIGKILL mid-group.

Real Zenoh (an ``armada router`` process, clients by explicit endpoint), a synthetic gateway
(:class:`fleet_support.SyntheticArms`: what the gateway publishes, for 50 arms), a real
journal file. The one fault that cannot be made for real is a slow disk (an industrial PC's
flash taking seconds to sync): the journal's commit of an append is made to sleep, in this
process (``slow_disk``) or in an ``armada fleet`` child (``SLOW_DISK_CHILD``).
"""

from __future__ import annotations

import contextlib
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from fleet.journal import Journal
from fleet.service import FleetThread
from testbed.configs import write_toml
from testbed.fleet import (
    SyntheticArms,
    alarm_watcher,
    fleet_config,
    fleet_raw_config,
    zenoh_clients,
)
from testbed.gateway import free_tcp_port
from testbed.paths import REPO
from testbed.processes import LineReader, router_process
from testbed.waiting import wait_until

BURST = 50
ARMS = [f"b{n:02d}" for n in range(BURST)]
WITNESS = "w1"
#: An arm error code every burst arm reports at once (a site-wide e-stop's).
CODE = 0x100D
#: How long the slow disk takes to commit an append (the loop must not wait for it).
SLOW_COMMIT_S = 2.0


@contextlib.contextmanager
def slow_disk(monkeypatch: pytest.MonkeyPatch, delay_s: float) -> Iterator[threading.Event]:
    """Every append's commit takes ``delay_s`` (before its COMMIT); the event is set while
    one is in progress."""
    committing = threading.Event()
    writing = Journal._writing

    @contextlib.contextmanager
    def slow(self: Journal, operation: str, synchronous: str) -> Iterator[sqlite3.Connection]:
        with writing(self, operation, synchronous) as db:  # type: ignore[arg-type]
            yield db
            if operation == "append":
                committing.set()
                time.sleep(delay_s)
                committing.clear()

    monkeypatch.setattr(Journal, "_writing", slow)
    yield committing


def test_a_slow_disk_does_not_stall_the_loop_and_a_burst_takes_a_few_commits(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with (
        router_process(free_tcp_port()) as router,
        slow_disk(monkeypatch, SLOW_COMMIT_S) as committing,
        FleetThread(fleet_config(tmp_path / "journal.sqlite3", connect=[router.endpoint])) as fleet,
        zenoh_clients(router.endpoint) as (session,),
        alarm_watcher(session) as watcher,
        SyntheticArms(session, [*ARMS, WITNESS], period_s=0.2) as arms,
    ):

        def witness_seen() -> float:
            snapshot = fleet.snapshot()
            assert snapshot is not None, "the loop did not answer within 2 s"
            return next((a.last_seen or 0.0 for a in snapshot.arms if a.arm == WITNESS), 0.0)

        wait_until(lambda: witness_seen() > 0, 20, "the witness arm at the fleet")
        burst_at = time.monotonic()
        for arm in ARMS:  # every arm reports the same error in the same cycle
            arms.set_errors(arm, CODE)

        def raised() -> set[str]:
            return {e.arm for e in watcher.snapshot() if e.state == "raised" and e.code == CODE}

        # one commit per transition would be 50 x 2 s; a group is all that is ready
        deadline = burst_at + 8 * SLOW_COMMIT_S
        commits_watched = 0
        while raised() != set(ARMS):
            assert time.monotonic() < deadline, f"{len(raised())} of {BURST} alarms in time"
            if not committing.is_set():
                time.sleep(0.01)
                continue
            sent = time.time()  # a group commits for seconds: samples are still taken in

            def taken_in(after: float = sent) -> bool:
                return witness_seen() > after

            wait_until(taken_in, SLOW_COMMIT_S, "a witness sample taken in during the commit")
            commits_watched += 1
            wait_until(lambda: not committing.is_set(), 10, "the slow commit's end")
        assert commits_watched >= 1
        published = [e for e in watcher.snapshot() if e.code == CODE]
        assert len(published) == BURST and all(e.seq > 0 for e in published)  # journaled
        assert len({e.seq for e in published}) == BURST  # each once, under its own seq


# --- SIGKILL in the middle of a group ----------------------------------------------------

#: ``armada fleet`` on a slow disk: ``argv[1]`` seconds after each commit of the operation
#: ``argv[2]`` (an append: durable, its group not yet published while it sleeps), or
#: before each commit of ``argv[3]`` (a mark: the group published, its marks not yet in).
SLOW_DISK_CHILD = """
import contextlib, sys, time
from fleet.journal import Journal

writing = Journal._writing
delay_s, after, before = float(sys.argv[1]), sys.argv[2], sys.argv[3]

@contextlib.contextmanager
def slow(self, operation, synchronous):
    with writing(self, operation, synchronous) as db:
        yield db
        if operation == before:
            time.sleep(delay_s)
    if operation == after:
        time.sleep(delay_s)

Journal._writing = slow
from armada.tools.cli import main
sys.exit(main(sys.argv[4:]))
"""


class FleetChild:
    """An ``armada fleet`` process (optionally on a slow disk), its stderr collected."""

    def __init__(
        self, config: Path, *, slow_s: float = 0.0, after: str = "-", before: str = "-"
    ) -> None:
        command = [sys.executable, "-c", SLOW_DISK_CHILD, str(slow_s), after, before]
        self.proc = subprocess.Popen(
            [*command, "fleet", "--config", str(config)],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stderr is not None
        self.stderr = LineReader(self.proc.stderr)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(10)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


def journal_rows(path: Path) -> list[tuple[int, str, str, int]]:
    """(seq, alarm id, state, published) of every row, read as another process would."""
    with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
        return db.execute(
            "SELECT seq, alarm_id, state, published FROM transitions ORDER BY seq"
        ).fetchall()


@contextlib.contextmanager
def kill_site(
    tmp_path: Path, journal: Path, fleet_id: str
) -> Iterator[tuple[Path, SyntheticArms, Callable[[], list[tuple[str, str, int]]]]]:
    """A router, an ``armada fleet`` config for it and the burst's arms; ``mine`` is what of
    ``fleet_id``'s reached Zenoh as (id, state, seq): both SIGKILL runs start from this."""
    with router_process(free_tcp_port()) as router:
        raw = fleet_raw_config(journal, connect=[router.endpoint], fleet={"id": fleet_id})
        config = write_toml(tmp_path / "fleet.toml", raw)
        with (
            zenoh_clients(router.endpoint) as (session,),
            alarm_watcher(session) as watcher,
            SyntheticArms(session, ARMS, period_s=0.5) as arms,
        ):

            def mine() -> list[tuple[str, str, int]]:
                return [(e.id, e.state, e.seq) for e in watcher.snapshot() if e.fleet == fleet_id]

            yield config, arms, mine


def every_raise_journaled_published_and_delivered(
    journal: Path, delivered: list[tuple[str, str, int]]
) -> Counter[tuple[str, str, int]]:
    """After a kill and a restart: the journal holds the burst's 50 raises, all published,
    and each reached Zenoh under its own id and seq; how often each did, for the caller."""
    rows = journal_rows(journal)
    assert [(seq, state) for seq, _, state, _ in rows] == [(s, "raised") for s in range(1, 51)]
    assert all(published for *_, published in rows)
    counted = Counter(delivered)
    assert set(counted) == {(alarm_id, "raised", seq) for seq, alarm_id, _, _ in rows}
    return counted


def test_sigkill_in_the_middle_of_a_group_loses_and_doubles_nothing(tmp_path: Path) -> None:
    journal = tmp_path / "journal.sqlite3"
    fleet_id = "fleet-outbox-kill"
    with kill_site(tmp_path, journal, fleet_id) as (config, arms, mine):
        first = FleetChild(config, slow_s=3 * SLOW_COMMIT_S, after="append")
        try:
            first.stderr.wait_for("watching")
            for arm in ARMS:
                arms.set_errors(arm, CODE)

            def group_in_flight() -> bool:  # every raise committed, some not yet published
                rows = journal_rows(journal) if journal.exists() else []
                return len(rows) == BURST and any(not published for *_, published in rows)

            wait_until(group_in_flight, 30, "the burst committed, its group not published")
            first.proc.send_signal(signal.SIGKILL)
            assert first.proc.wait(10) == -signal.SIGKILL
        finally:
            first.kill()
        at_kill = journal_rows(journal)
        unpublished = {seq for seq, _, _, published in at_kill if not published}
        assert unpublished, "the kill came after the group was published"
        seen_before_kill = {seq for _, _, seq in mine()}
        assert len(seen_before_kill) < BURST  # the killed group never reached Zenoh

        second = FleetChild(config)
        try:
            second.stderr.wait_for("watching")
            wait_until(lambda: len(mine()) >= BURST, 20, "every raise on Zenoh")
            time.sleep(1.5)  # a second publication (or a new raise) would come now
            assert second.stop() == 0, second.stderr.text()
        finally:
            second.kill()

    delivered = every_raise_journaled_published_and_delivered(journal, mine())
    # Each transition once, under its journal seq; except an earlier group published less
    # than MARK_AFTER_S before the kill, not yet marked: it is published once more (same id
    # and seq), and only such a group.
    repeated = {seq for (_, _, seq), n in delivered.items() if n > 1}
    assert repeated <= unpublished & seen_before_kill, (repeated, unpublished)
    assert set(delivered.values()) <= {1, 2}


def test_sigkill_after_a_group_is_published_before_its_marks_republishes_only_that_group(
    tmp_path: Path,
) -> None:
    """The documented exception: killed between the Zenoh put and the mark, a group is
    published once more at the next start, same ``id`` and ``seq``; nothing is lost."""
    journal = tmp_path / "journal.sqlite3"
    fleet_id = "fleet-outbox-kill-marks"
    with kill_site(tmp_path, journal, fleet_id) as (config, arms, mine):
        first = FleetChild(config, slow_s=3 * SLOW_COMMIT_S, before="mark_published")
        try:
            first.stderr.wait_for("watching")
            for arm in ARMS:
                arms.set_errors(arm, CODE)
            wait_until(lambda: len(mine()) >= BURST, 30, "the whole burst published")
            first.proc.send_signal(signal.SIGKILL)  # its last group's marks: in flight
            assert first.proc.wait(10) == -signal.SIGKILL
        finally:
            first.kill()
        unmarked = {seq for seq, _, _, published in journal_rows(journal) if not published}
        assert unmarked, "the kill came after the marks"

        second = FleetChild(config)
        try:
            second.stderr.wait_for("watching")
            wait_until(lambda: len(mine()) >= BURST + len(unmarked), 20, "the republished")
            time.sleep(1.5)  # anything more would come now
            assert second.stop() == 0, second.stderr.text()
        finally:
            second.kill()

    delivered = every_raise_journaled_published_and_delivered(journal, mine())
    assert {seq for (_, _, seq), n in delivered.items() if n == 2} == unmarked  # that group
    assert set(delivered.values()) <= {1, 2}


# --- a damaged journal at start -----------------------------------------------------------


def test_armada_fleet_refuses_a_journal_with_a_corrupt_interior_page(tmp_path: Path) -> None:
    from tests.fleet.test_fleet_journal import corrupt_interior_page, event

    journal = tmp_path / "journal.sqlite3"
    with Journal.open(journal) as opened:  # 4 active alarms among 2000 rows
        opened.append_many([event(n, state="cleared") for n in range(1996)])
        opened.append_many([event(n) for n in range(1996, 2000)])
    corrupt_interior_page(journal)
    config = write_toml(tmp_path / "fleet.toml", fleet_raw_config(journal, mode="peer"))
    fleet = FleetChild(config)
    try:
        assert fleet.proc.wait(30) == 1, fleet.stderr.text()  # refused: it never serves
        fleet.stderr.wait_for("cannot open: the file is damaged")
        assert "move it aside" in fleet.stderr.text()
        assert "watching" not in fleet.stderr.text()
    finally:
        fleet.kill()
