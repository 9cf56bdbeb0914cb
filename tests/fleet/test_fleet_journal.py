"""fleet.journal: order and seq across reopen, reads, real failures, a SIGKILL mid-append.

Failures are real conditions that also bind root (the CI runs as root, where chmod stops
nothing): a parent path that is a regular file, a directory in place of the file, a file
that is not SQLite, a second process on the same journal, a file size limit (RLIMIT_FSIZE,
the kernel's "file too large", as a full disk looks to SQLite), and chmod as an
unprivileged user (a forked child that drops root first).
"""

from __future__ import annotations

import os
import resource
import signal
import sqlite3
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from armada.contract.payloads import AlarmEvent
from fleet.errors import FleetError, JournalError
from fleet.journal import MAX_READ_ROWS, Journal
from testbed.paths import REPO

T0 = 1_800_000_000.0
NOBODY = 65534


def event(
    n: int, *, arm: str = "arm1", state: str = "raised", alarm: str | None = None
) -> AlarmEvent:
    raised = T0 + n
    fields: dict[str, object] = {}
    if state == "acknowledged":
        fields = {"acked_at": raised + 0.5, "acked_by": "op"}
    if state == "cleared":
        fields = {"cleared_at": raised + 1}
    return AlarmEvent.model_validate(
        {
            "id": alarm or f"alarm-{n}",
            "arm": arm,
            "kind": "arm_error",
            "state": state,
            "severity": "critical",
            "code": 0x100D,
            "hex": "0x100D",
            "text": f"collision detected #{n}",
            "raised_at": raised,
            "fleet": "fleet-test",
            "detail": {"source": "arm", "n": n},
            **fields,
        }
    )


def row_count(path: Path) -> int:
    with sqlite3.connect(path) as db:
        count: int = db.execute("SELECT count(*) FROM transitions").fetchone()[0]
    return count


@pytest.fixture
def journal_path(tmp_path: Path) -> Path:
    return tmp_path / "journal.sqlite3"


@pytest.fixture
def journal(journal_path: Path) -> Iterator[Journal]:
    with Journal.open(journal_path) as opened:
        yield opened


# --- order, seq, reads -------------------------------------------------------------------


def test_append_returns_the_event_with_a_monotonic_seq(journal: Journal) -> None:
    first = journal.append(event(1))
    second = journal.append(event(2))
    assert (first.seq, second.seq) == (1, 2)
    assert first.model_copy(update={"seq": 0}) == event(1)
    assert journal.last_seq == 2


def test_seq_continues_across_reopen_and_after_the_newest_rows_are_gone(
    journal_path: Path,
) -> None:
    with Journal.open(journal_path) as journal:
        for n in range(5):
            journal.append(event(n))
    with sqlite3.connect(journal_path) as db:  # even when the newest rows are deleted
        db.execute("DELETE FROM transitions WHERE seq > 3")
    with Journal.open(journal_path) as journal:
        assert journal.last_seq == 5
        assert journal.append(event(9)).seq == 6
        assert [e.seq for e in journal.history()] == [1, 2, 3, 6]


def test_active_is_the_latest_state_of_every_alarm_not_cleared(journal: Journal) -> None:
    journal.append(event(1))
    journal.append(event(2))
    acked = journal.append(event(1, state="acknowledged"))
    journal.append(event(2, state="cleared"))
    journal.append(event(3))
    active = journal.active()
    assert [(e.id, e.state, e.seq) for e in active] == [
        ("alarm-1", "acknowledged", acked.seq),
        ("alarm-3", "raised", 5),
    ]
    assert active[0].acked_by == "op"


def test_unpublished_until_marked(journal: Journal) -> None:
    seqs = [journal.append(event(n)).seq for n in range(4)]
    journal.mark_published(seqs[0])
    journal.mark_published(seqs[2])
    journal.mark_published(999)  # unknown: nothing happens
    assert [e.seq for e in journal.unpublished()] == [seqs[1], seqs[3]]
    assert [e.seq for e in journal.unpublished(limit=1)] == [seqs[1]]


def test_marks_survive_a_reopen(journal_path: Path) -> None:
    with Journal.open(journal_path) as journal:
        for n in range(3):
            journal.mark_published(journal.append(event(n)).seq)
        journal.append(event(3))
    with Journal.open(journal_path) as journal:
        assert [e.id for e in journal.unpublished()] == ["alarm-3"]


def test_history_by_arm_time_and_limit(journal: Journal) -> None:
    journal.append(event(1, arm="arm1"))
    journal.append(event(2, arm="arm2"))
    journal.append(event(1, arm="arm1", state="cleared"))  # at T0 + 2
    journal.append(event(5, arm="arm2"))
    assert [e.seq for e in journal.history()] == [1, 2, 3, 4]
    assert [e.seq for e in journal.history(arm="arm1")] == [1, 3]
    assert [e.seq for e in journal.history(since=T0 + 2)] == [2, 3, 4]
    assert [e.seq for e in journal.history(arm="arm2", since=T0 + 3)] == [4]
    assert [e.seq for e in journal.history(limit=2)] == [3, 4]  # the newest, oldest first
    assert journal.history(arm="nope") == []
    with pytest.raises(ValueError, match="at least 1"):
        journal.history(limit=0)
    assert len(journal.history(limit=MAX_READ_ROWS * 10)) == 4


def test_rows_that_do_not_decode_are_skipped(journal_path: Path) -> None:
    with Journal.open(journal_path) as journal:
        journal.append(event(1))
        journal.append(event(2))
    with sqlite3.connect(journal_path) as db:
        db.execute("UPDATE transitions SET event = '{\"id\": 1}' WHERE seq = 1")
    with Journal.open(journal_path) as journal:
        assert [e.seq for e in journal.active()] == [2]
        assert journal.bad_rows == 1


def test_the_file_is_in_wal_mode_with_the_schema_version(journal: Journal) -> None:
    with sqlite3.connect(journal.path) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert db.execute("PRAGMA user_version").fetchone()[0] == 2  # 2: incidents (issue 22)


def test_old_rows_of_cleared_alarms_are_pruned_never_active_or_unpublished(
    journal_path: Path,
) -> None:
    with Journal.open(journal_path, max_rows=1000) as journal:
        keep = journal.append(event(0, alarm="stays-active"))
        unpublished = journal.append(event(1, alarm="never-published"))
        journal.append(event(1, alarm="never-published", state="cleared"))
        for n in range(2, 1500):
            journal.mark_published(journal.append(event(n, state="cleared")).seq)
            if n % 50 == 0:
                assert row_count(journal_path) <= 1000
        rows = journal.history(limit=MAX_READ_ROWS)
        assert len(rows) > 900
        assert rows[0].seq == keep.seq
        assert unpublished.seq in {e.seq for e in rows}
        assert rows[-1].id == "alarm-1499"
        assert [e.id for e in journal.active()] == ["stays-active"]
        assert journal.append(event(99999)).seq == 1502
    with Journal.open(journal_path) as journal:  # the default bound: nothing pruned
        for n in range(2000, 2300):
            journal.mark_published(journal.append(event(n, state="cleared")).seq)
    assert row_count(journal_path) > 1000
    with Journal.open(journal_path, max_rows=1000):  # a smaller bound applies at open
        assert row_count(journal_path) <= 900


def test_closed_journal_refuses_and_close_twice_is_harmless(journal_path: Path) -> None:
    journal = Journal.open(journal_path)
    journal.close()
    journal.close()
    with pytest.raises(JournalError, match="closed"):
        journal.append(event(1))


# --- failures that are real, also as root -------------------------------------------------


def test_a_journal_under_a_regular_file_is_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x", encoding="utf-8")
    with pytest.raises(JournalError) as info:
        Journal.open(blocker / "journal.sqlite3")
    error = info.value
    assert isinstance(error, FleetError)
    assert (error.path, error.operation) == (blocker / "journal.sqlite3", "open")
    assert str(error) == (
        f"journal {str(blocker / 'journal.sqlite3')!r}: cannot open: "
        f"{str(blocker)!r} is not a directory"
    )


def test_a_journal_in_a_missing_directory_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(JournalError, match="does not exist"):
        Journal.open(tmp_path / "missing" / "journal.sqlite3")


def test_a_directory_in_place_of_the_file_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "journal.sqlite3").mkdir()
    with pytest.raises(JournalError, match="cannot open: unable to open database file"):
        Journal.open(tmp_path / "journal.sqlite3")


def test_a_file_that_is_not_sqlite_is_a_clear_error(journal_path: Path) -> None:
    journal_path.write_bytes(b"this is not a database, " * 100)
    with pytest.raises(JournalError, match="not an SQLite file"):
        Journal.open(journal_path)


def test_a_newer_schema_is_refused(journal_path: Path) -> None:
    with sqlite3.connect(journal_path) as db:
        db.execute("PRAGMA user_version = 7")
    with pytest.raises(JournalError, match="schema version 7 is newer"):
        Journal.open(journal_path)


def corrupt_interior_page(path: Path) -> int:
    """Overwrite the cells of the ``transitions`` table's root page (an interior page once
    the table spans several leaves) with garbage, in the file itself; its page number."""
    with sqlite3.connect(path) as db:
        page_size: int = db.execute("PRAGMA page_size").fetchone()[0]
        root: int = db.execute(
            "SELECT rootpage FROM sqlite_master WHERE name = 'transitions'"
        ).fetchone()[0]
    with path.open("r+b") as file:
        file.seek((root - 1) * page_size)
        assert file.read(1) == b"\x05", "the root page is not an interior table page"
        file.seek((root - 1) * page_size + 12)  # past the header: cell pointers and cells
        file.write(b"\xa5" * (page_size - 12))
    return root


def test_a_journal_with_a_corrupt_interior_page_is_refused_at_open(journal_path: Path) -> None:
    with Journal.open(journal_path) as journal:  # 4 active alarms among 2000 rows
        for n in range(2000):
            journal.append(event(n, state="cleared" if n < 1996 else "raised"))
        assert len(journal.active()) == 4
    assert not journal_path.with_name(journal_path.name + "-wal").exists()  # all in the file
    root = corrupt_interior_page(journal_path)
    with pytest.raises(JournalError, match=r"cannot open: the file is damaged \(") as err:
        Journal.open(journal_path)
    message = str(err.value)
    assert str(journal_path) in message and "move it aside" in message
    assert f"page {root} " in message and "***" not in message and "\n" not in message
    with Journal.open(journal_path.with_name("new.sqlite3")):  # the lock was released
        pass


def test_append_many_commits_a_group_in_one_transaction(journal: Journal) -> None:
    statements: list[str] = []
    journal._db.set_trace_callback(statements.append)
    committed = journal.append_many([event(n) for n in range(50)])
    assert statements.count("COMMIT") == 1
    assert [e.seq for e in committed] == list(range(1, 51))
    assert [e.id for e in committed] == [f"alarm-{n}" for n in range(50)]
    assert [e.seq for e in journal.unpublished()] == list(range(1, 51))
    journal.mark_published_many([e.seq for e in committed[:30]])
    assert statements.count("COMMIT") == 2
    assert [e.seq for e in journal.unpublished()] == list(range(31, 51))
    later = journal.append_many([event(50)], published=[e.seq for e in committed[30:]])
    assert statements.count("COMMIT") == 3  # the next group carries the last one's marks
    assert [e.seq for e in journal.unpublished()] == [later[0].seq] == [51]
    assert journal.append_many([]) == []
    assert statements.count("COMMIT") == 3


def test_one_process_at_a_time(journal_path: Path) -> None:
    with Journal.open(journal_path):
        code = (
            "import sys; from pathlib import Path; from fleet.journal import Journal\n"
            "from fleet.errors import JournalError\n"
            "try:\n    Journal.open(Path(sys.argv[1]))\n"
            "except JournalError as e:\n    print(e); sys.exit(3)\n"
        )
        result = run_python(code, str(journal_path))
        assert result.returncode == 3, result.stderr
        assert "in use by another fleet service" in result.stdout
    with Journal.open(journal_path):  # released on close
        pass


def in_child(work: Callable[[], str], *, as_user: int | None = None) -> tuple[int, str]:
    """Run ``work`` in a forked child (optionally as another user); (exit code, its text)."""
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        os.close(read_fd)
        code = 0
        try:
            if as_user is not None:
                os.setgroups([])
                os.setgid(as_user)
                os.setuid(as_user)
            text = work()
        except BaseException as exc:  # report anything, then leave without cleanup
            text, code = f"{type(exc).__name__}: {exc}", 1
        os.write(write_fd, text.encode())
        os._exit(code)
    os.close(write_fd)
    with os.fdopen(read_fd, "rb") as pipe:
        text = pipe.read().decode()
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), text


def test_a_read_only_directory_is_a_clear_error_for_an_unprivileged_user() -> None:
    """chmod binds only non-root users: as root, a forked child drops to ``nobody`` first."""
    with tempfile.TemporaryDirectory(dir="/tmp") as top:
        os.chmod(top, 0o755)
        locked = Path(top) / "read-only"
        locked.mkdir(mode=0o555)
        locked.chmod(0o555)
        user = NOBODY if os.geteuid() == 0 else None

        def open_it() -> str:
            Journal.open(locked / "journal.sqlite3")
            return "opened"

        code, text = in_child(open_it, as_user=user)
    assert code == 1, text
    assert text.startswith("JournalError: journal ")
    assert "cannot open" in text and "Permission denied" in text


def test_a_write_that_the_file_system_refuses_raises_and_the_journal_recovers(
    journal_path: Path,
) -> None:
    """RLIMIT_FSIZE makes every write fail with EFBIG (root too): a full disk to SQLite."""

    def fill_up() -> str:
        journal = Journal.open(journal_path)
        journal.append(event(1))
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1, hard))
        try:
            journal.append(event(2))
        except JournalError as exc:
            message = str(exc)
        else:
            return "append did not fail"
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        seq = journal.append(event(3)).seq  # room again: it goes on
        journal.close()
        return f"{message}|{seq}"

    code, text = in_child(fill_up)
    assert code == 0, text
    message, seq = text.split("|")
    assert message.startswith(f"journal {str(journal_path)!r}: cannot append: ")
    assert "full" in message or "I/O" in message
    with Journal.open(journal_path) as journal:
        assert [e.id for e in journal.history()] == ["alarm-1", "alarm-3"]
        assert int(seq) == 2  # the failed append took no seq
        assert journal.append(event(4)).seq == 3


# --- a crash in the middle of appending ---------------------------------------------------

CRASH_CHILD = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from armada.contract.payloads import AlarmEvent
    from fleet.journal import Journal

    journal = Journal.open(Path(sys.argv[1]))
    n = journal.last_seq  # transition n gets seq n + 1 (one writer, no gaps)
    while True:  # until killed
        state = "cleared" if n % 3 == 2 else "raised"
        event = AlarmEvent(
            id=f"alarm-{n - n % 3}", arm="arm1", kind="arm_error", state=state,
            severity="critical", code=n, text="x" * (n % 200), raised_at=1.0 + n,
            cleared_at=2.0 + n if state == "cleared" else None,
        )
        print(journal.append(event).seq, flush=True)
        n += 1
    """
)


def run_python(code: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )


def append_until_killed(path: Path, appends: int) -> set[int]:
    """A child appends in a loop; SIGKILL once it has reported ``appends`` commits."""
    child = subprocess.Popen(
        [sys.executable, "-c", CRASH_CHILD, str(path)], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    committed: set[int] = set()
    deadline = time.monotonic() + 15
    try:
        assert child.stdout is not None
        while len(committed) < appends and time.monotonic() < deadline:
            line = child.stdout.readline()
            if not line:
                break
            committed.add(int(line))
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
        if child.stdout is not None:
            child.stdout.close()
    assert child.returncode == -signal.SIGKILL
    assert len(committed) >= appends, "the child did not append"
    return committed


def test_sigkill_while_appending_loses_no_committed_row_and_leaves_no_half_row(
    journal_path: Path,
) -> None:
    committed: set[int] = set()
    for appends in (150, 97, 211):  # three crashes, each at another point
        committed |= append_until_killed(journal_path, appends)
        with sqlite3.connect(journal_path) as db:
            assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        with Journal.open(journal_path) as journal:
            rows = journal.history(limit=MAX_READ_ROWS)
            seqs = [e.seq for e in rows]
            assert committed <= set(seqs)  # every append that returned is there
            assert seqs == list(range(1, len(rows) + 1))  # no gap: seq went on after each
            for row in rows:  # whole rows only
                n = row.seq - 1
                assert (row.code, row.text, row.raised_at) == (n, "x" * (n % 200), 1.0 + n)
            last = len(rows) - 1
            open_alarm = {f"alarm-{last - last % 3}"} if last % 3 != 2 else set()
            assert {e.id for e in journal.active()} == open_alarm
            assert journal.last_seq == len(rows)
