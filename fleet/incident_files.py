"""An incident's file: what it holds, how it is written (in a writer process) and read,
and the directory that keeps the newest within their bounds.

The file is an ``armada record`` file: the channels and schemas it writes (one per key,
``/arm/<id>/<name>``), the payloads rebuilt from the raw datagrams by the gateway's own
builders (``armada.runtime.history_payloads``), log time = publish time = the gateway's
receive time; so ``armada replay FILE`` puts them on the bus again and Foxglove opens it
with the shipped layout. The raw datagrams are kept too, on a derived channel
``/incident/datagrams/<arm>`` (replay skips it), and a metadata record ``armada.incident``
says which alarm, which window, and every gap. The captures that make these files are
``fleet.incidents``.
"""

from __future__ import annotations

import collections
import contextlib
import io
import json
import os
import struct
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from pydantic import ValidationError

from armada.contract import keys, payloads
from armada.runtime.history_payloads import HistoryPayloads
from armada.runtime.mcapfile import KIND_SAMPLE, McapSink

FILE_SUFFIX: Final = ".mcap"
PART_SUFFIX: Final = ".part"
#: The derived channel of the raw datagrams: ``/incident/datagrams/<arm>``.
RAW_TOPIC_PREFIX: Final = "/incident/datagrams/"
RAW_SCHEMA: Final[dict[str, Any]] = {
    "title": "armada.RawDatagram",
    "description": "one datagram of the arm's controller as the gateway received it",
    "type": "object",
    "properties": {},
}
#: The MCAP metadata record that describes the incident.
METADATA_NAME: Final = "armada.incident"


def file_name(alarm_id: str) -> str:
    return f"{alarm_id}{FILE_SUFFIX}"


def gaps_of(answer: payloads.HistoryAnswer) -> list[str]:
    """What the window lacks, in words (empty: the whole window is there)."""
    gaps: list[str] = []
    if answer.started_at > answer.since:
        gaps.append(
            f"the gateway began holding this arm's history {answer.started_at - answer.since:.3f}"
            f" s into the window (started_at {answer.started_at:.3f}: a restart): before it,"
            " nothing"
        )
    if answer.kept_since is None:
        gaps.append("the gateway holds no datagram of this arm")
    elif answer.kept_since > max(answer.since, answer.started_at):
        gaps.append(
            f"the gateway's history is shorter than the window: it keeps from"
            f" {answer.kept_since:.3f} ({answer.kept_since - answer.since:.3f} s into it)"
        )
    if answer.lost:
        gaps.append(f"{answer.lost} datagram(s) the push cycle expected were not received")
    if answer.truncated:
        end = answer.datagrams[-1][0] if answer.datagrams else answer.since
        gaps.append(f"the answer was cut at the gateway's cap: it ends at {end:.3f}")
    if not answer.datagrams:
        gaps.append("no datagram in the window")
    return gaps


def incident_metadata(
    event: payloads.AlarmEvent, answer: payloads.HistoryAnswer, gaps: Sequence[str]
) -> dict[str, str]:
    """The ``armada.incident`` metadata record (MCAP metadata values are strings)."""
    facts: dict[str, Any] = {
        "alarm_id": event.id,
        "arm": event.arm,
        "kind": event.kind,
        "severity": event.severity,
        "code": event.code,
        "hex": event.hex,
        "joint": event.joint,
        "text": event.text,
        "fleet": event.fleet,
        "raised_at": event.raised_at,
        "since": answer.since,
        "until": answer.until,
        "started_at": answer.started_at,
        "kept_since": answer.kept_since,
        "lost": answer.lost,
        "truncated": answer.truncated,
        "push_period_s": answer.push_period_s,
        "datagrams": len(answer.datagrams),
        "state": "partial" if gaps else "written",
    }
    meta = {name: "" if value is None else str(value) for name, value in facts.items()}
    meta["gaps"] = json.dumps(list(gaps))
    return meta


def raw_topic(arm: str) -> str:
    """The derived channel of an incident's raw datagrams (not a key: replay skips it)."""
    return f"{RAW_TOPIC_PREFIX}{arm}"


def write_incident(
    path: Path,
    event: payloads.AlarmEvent,
    answer: payloads.HistoryAnswer,
    gaps: Sequence[str],
    *,
    prefix: str = "",
) -> int:
    """Write the file (complete, or not at all: a part file renamed at the end); its size.

    The channels ``armada record`` writes (``McapSink``: one per key, its JSON Schema),
    made of the datagrams by the gateway's own builders (``armada.runtime.history_payloads``),
    and the raw datagrams on a derived channel; the ``armada.incident`` metadata.
    """
    part = path.with_name(path.name + PART_SUFFIX)
    sink = McapSink(path=part, prefix=prefix)
    builder = HistoryPayloads(event.arm)
    first_seq = answer.first_seq or 0
    try:
        sink.open(overwrite=True)
        raw = sink.derived_channel(raw_topic(event.arm), RAW_SCHEMA)
        for index, (ts, text) in enumerate(answer.datagrams):
            ts_ns = int(ts * 1e9)
            data = text.encode()
            sink.write(raw, data, ts_ns, ts_ns)
            for name, payload in builder.datagram(ts, first_seq + index, data):
                key = keys.arm_selector(name, event.arm, prefix)  # one key: no wildcard
                channel = sink.channels.get(key)
                if channel is None:
                    channel = sink.channel_for(key, KIND_SAMPLE)
                sink.write(channel, payload, ts_ns, ts_ns)
        meta = incident_metadata(event, answer, gaps)
        meta["undecodable"] = str(builder.undecodable)  # (in the raw channel only)
        sink.add_metadata(METADATA_NAME, meta)
        sink.close()
        with open(part, "rb+") as stream:
            os.fsync(stream.fileno())
        os.replace(part, path)
    except BaseException:
        with contextlib.suppress(OSError, RuntimeError):
            sink.close()
        with contextlib.suppress(OSError):
            part.unlink()
        raise
    return path.stat().st_size


def write_answer(path: str, event: bytes, answer: bytes, prefix: str) -> tuple[str, int, list[str]]:
    """In a writer process: the gateway's answer decoded and the file written; (why not,
    or "", the file's size, the gaps). Decoding an answer and rebuilding its payloads costs
    about 0.3 s of CPU per 15 s incident: on a thread of the service it took the GIL from
    the event loop (an alarm's latency went from 1.1 to 3 s during a run of raises)."""
    try:
        history = payloads.HistoryAnswer.decode(answer)
    except (ValidationError, ValueError) as exc:
        return f"an answer that does not decode ({str(exc)[:80]})", 0, []
    alarm = payloads.AlarmEvent.decode(event)
    if history.arm != alarm.arm:
        return f"an answer about arm {history.arm[:64]!r}", 0, []
    gaps = gaps_of(history)
    try:
        size = write_incident(Path(path), alarm, history, gaps, prefix=prefix)
    except OSError as exc:
        return f"cannot write {path}: {exc.strerror or exc}", 0, []
    return "", size, gaps


def read_incident(data: bytes) -> tuple[dict[str, str], list[tuple[float, bytes]]]:
    """An incident file's ``armada.incident`` metadata and its raw datagrams (receive
    time, bytes); ValueError when it is not an incident file."""
    topics: dict[str, list[tuple[float, bytes]]] = {}
    try:
        reader = make_reader(io.BytesIO(data))
        meta = next(
            (dict(m.metadata) for m in reader.iter_metadata() if m.name == METADATA_NAME), None
        )
        for _, channel, message in reader.iter_messages():
            topics.setdefault(channel.topic, []).append((message.log_time / 1e9, message.data))
    except (McapError, zstandard.ZstdError, struct.error, EOFError, ValueError) as exc:
        raise ValueError(f"{type(exc).__name__}: {exc}") from None
    if meta is None:
        raise ValueError(f"no {METADATA_NAME} metadata")
    return meta, topics.get(raw_topic(meta.get("arm", "")), [])


def read_channels(data: bytes) -> dict[str, list[tuple[float, bytes]]]:
    """Every channel of an incident file: topic -> (log time, message), in file order."""
    topics: dict[str, list[tuple[float, bytes]]] = {}
    for _, channel, message in make_reader(io.BytesIO(data)).iter_messages():
        topics.setdefault(channel.topic, []).append((message.log_time / 1e9, message.data))
    return topics


def describe_incident(data: bytes) -> str:
    """One line about an incident file: state, window, datagrams, gaps."""
    meta, messages = read_incident(data)
    gaps = json.loads(meta.get("gaps") or "[]")
    text = (
        f"{meta.get('state')}: arm {meta.get('arm')} {meta.get('kind')}, {len(messages)} "
        f"datagram(s) from {meta.get('since')} to {meta.get('until')}"
    )
    return f"{text}; gaps: {'; '.join(gaps)}" if gaps else text


class IncidentFiles:
    """The incident directory: its files counted, the oldest evicted beyond the bounds.

    Thread-safe (captures write on several threads).
    """

    def __init__(self, directory: Path, *, max_files: int, max_bytes: int) -> None:
        self.directory = directory
        self._max_files = max_files
        self._max_bytes = max_bytes
        self._lock = threading.Lock()
        #: name -> size, oldest first
        self._files: collections.OrderedDict[str, int] = collections.OrderedDict()
        self._bytes = 0

    def scan(self) -> None:
        """Create the directory; count what an earlier run left (oldest first by mtime)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        found: list[tuple[float, str, int]] = []
        for path in self.directory.glob(f"*{FILE_SUFFIX}{PART_SUFFIX}"):
            with contextlib.suppress(OSError):
                path.unlink()  # a capture cut by a stop
        for path in self.directory.glob(f"*{FILE_SUFFIX}"):
            with contextlib.suppress(OSError):
                st = path.stat()
                found.append((st.st_mtime, path.name, st.st_size))
        with self._lock:
            self._files = collections.OrderedDict((n, s) for _, n, s in sorted(found))
            self._bytes = sum(self._files.values())

    def added(self, name: str, size: int) -> list[str]:
        """Count a new file; evict the oldest others beyond the bounds. The evicted names."""
        evicted: list[str] = []
        with self._lock:
            self._bytes += size - self._files.get(name, 0)
            self._files[name] = size
            self._files.move_to_end(name)
            while len(self._files) > 1 and (
                len(self._files) > self._max_files or self._bytes > self._max_bytes
            ):
                oldest, oldest_size = self._files.popitem(last=False)
                self._bytes -= oldest_size
                with contextlib.suppress(FileNotFoundError):
                    (self.directory / oldest).unlink()
                evicted.append(oldest)
        return evicted

    def counts(self) -> tuple[int, int]:
        with self._lock:
            return len(self._files), self._bytes

    def path_of(self, alarm_id: str) -> Path:
        return self.directory / file_name(alarm_id)
