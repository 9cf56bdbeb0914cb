"""``armada record``: every sample of some key expressions into an MCAP file.

    Zenoh subscribers, one per key expression (and a liveliness subscriber on each)
        (Zenoh's threads only append (key, bytes, receive time) to a bounded Inbox;
         what does not fit is counted, never waited for)
    --> the writer thread: one MCAP channel per key (topic ``/<key>``), created on its first
        sample, with the JSON Schema of its payload type (armada.contract.payloads; a permissive one
        for other keys); log time = receive time, publish time = the payload's ``ts``
    --> McapSink: zstd chunks, each handed to the OS when it is full or 1 s old, so a file
        cut by a crash or a full disk is readable up to its last complete chunk
    main thread: a progress line on stderr; Ctrl-C, SIGTERM or ``--duration`` stop it, and
    the file is closed with its summary (a valid, indexed MCAP file).

With ``--since 30s`` the file begins with the recent past, from the gateways' history
(``armada.tools.record_history``); live telemetry samples the history already gave (by the
arm's ``seq``) are not written twice.

Liveliness tokens (``arm/<id>/alive``) are recorded too, as ``{"alive": true|false}``
messages on the token's key (channel metadata ``armada.kind = liveliness``), so that a
replay can declare and withdraw them as the gateway did.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import orjson

from armada.contract import keys, payloads
from armada.runtime import zclient
from armada.runtime.mcapfile import (
    KIND_LIVELINESS,
    KIND_SAMPLE,
    McapSink,
    json_schema,
    payload_ts_ns,
)
from armada.tools.record_history import (  # --since; its names importable from here as before
    HISTORY_METADATA,
    HISTORY_TIMEOUT_S,
    MAX_HISTORY_ARMS,
    MAX_SINCE_S,
    HistoryWritten,
    ask_history,
    history_arms,
    history_gaps,
    write_history,
)

__all__ = [
    "ACTIVE_ALARMS_TOPIC",
    "HISTORY_METADATA",
    "HISTORY_TIMEOUT_S",
    "INBOX_MAX_BYTES",
    "INBOX_MAX_SAMPLES",
    "MAX_ACTIVE_ALARMS",
    "MAX_CHANNELS",
    "MAX_HISTORY_ARMS",
    "MAX_KEY_CHARS",
    "MAX_PAYLOAD_BYTES",
    "MAX_SINCE_S",
    "WAIT_S",
    "ActiveAlarms",
    "Counters",
    "HistoryWritten",
    "Inbox",
    "Recorder",
    "active_alarms_schema",
    "add_arguments",
    "ask_history",
    "history_arms",
    "history_gaps",
    "parse_since",
    "progress_line",
    "run",
    "selectors",
    "subscribed",
    "write_history",
]

_logger = logging.getLogger(__name__)

#: Derived: every active alarm after each transition, for Foxglove's Table panel.
ACTIVE_ALARMS_TOPIC = "/fleet/active_alarms"
MAX_ACTIVE_ALARMS = 10_000

#: Bounds on what the bus can make the recorder hold (each documented in docs/recording.md).
INBOX_MAX_SAMPLES = 200_000
INBOX_MAX_BYTES = 256 * 1024 * 1024
MAX_PAYLOAD_BYTES = 1024 * 1024
MAX_CHANNELS = 10_000
MAX_KEY_CHARS = 1024
#: The writer looks for samples at least this often.
WAIT_S = 0.05

# --- the active alarms, derived from the events ------------------------------------------


def active_alarms_schema() -> dict[str, Any]:
    return {
        "title": "armada.ActiveAlarms",
        "description": "the active alarms after a transition, oldest first",
        "type": "object",
        "properties": {
            "alarms": {"type": "array", "items": json_schema(payloads.AlarmEvent)},
            "count": {"type": "integer"},
        },
    }


class ActiveAlarms:
    """The active alarms, kept from the fleet's alarm events (at most MAX_ACTIVE_ALARMS)."""

    def __init__(self, prefix: str = "") -> None:
        self._head = keys.fleet_alarms_key(prefix) + "/"
        self._active: dict[str, dict[str, Any]] = {}

    def take(self, key: str, data: bytes) -> bytes | None:
        """After an alarm event: the active list as a message; ``None`` for other keys."""
        if not key.startswith(self._head):
            return None
        try:
            event = payloads.AlarmEvent.decode(data)
        except ValueError:  # pydantic's ValidationError is one
            return None
        if event.state == "cleared":
            self._active.pop(event.id, None)
        elif event.id in self._active or len(self._active) < MAX_ACTIVE_ALARMS:
            self._active[event.id] = event.model_dump(exclude_none=True)
        alarms = sorted(self._active.values(), key=lambda a: a["raised_at"])
        return orjson.dumps({"alarms": alarms, "count": len(alarms)})


# --- Zenoh's threads hand over -------------------------------------------------------------


@dataclass
class Counters:
    received: int = 0
    #: the inbox was full (the writer fell behind)
    dropped: int = 0
    #: larger than MAX_PAYLOAD_BYTES
    too_large: int = 0
    #: a new key beyond MAX_CHANNELS or longer than MAX_KEY_CHARS
    refused_keys: int = 0
    written: int = 0
    bytes_in: int = 0


class Inbox:
    """Samples from Zenoh's threads to the writer: bounded in samples and bytes."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[tuple[str, bytes, int, str]] = []
        self._bytes = 0
        self.ready = threading.Event()
        self.counters = Counters()

    def put(self, key: str, data: bytes, kind: str = KIND_SAMPLE) -> None:
        """From a Zenoh callback: append and return, never wait."""
        now_ns = time.time_ns()
        size = len(data)
        with self._lock:
            counters = self.counters
            counters.received += 1
            if size > MAX_PAYLOAD_BYTES:
                counters.too_large += 1
                return
            if len(self._items) >= INBOX_MAX_SAMPLES or self._bytes + size > INBOX_MAX_BYTES:
                counters.dropped += 1
                return
            if not self._items:
                self.ready.set()
            self._items.append((key, data, now_ns, kind))
            self._bytes += size

    def on_sample(self, sample: Any) -> None:
        self.put(str(sample.key_expr), sample.payload.to_bytes())

    def on_token(self, sample: Any) -> None:
        import zenoh  # noqa: PLC0415 - the CLI parser must not import Zenoh

        alive = sample.kind == zenoh.SampleKind.PUT
        body = b'{"alive":true}' if alive else b'{"alive":false}'
        self.put(str(sample.key_expr), body, KIND_LIVELINESS)

    def drain(self) -> list[tuple[str, bytes, int, str]]:
        with self._lock:
            items, self._items = self._items, []
            self._bytes = 0
            self.ready.clear()
        return items


# --- the writer thread ---------------------------------------------------------------------


class Recorder:
    """Drains the inbox into the sink on its own thread (``start`` / ``stop``)."""

    def __init__(
        self, *, inbox: Inbox, sink: McapSink, written_through: dict[str, int] | None = None
    ) -> None:
        self.inbox = inbox
        self.sink = sink
        #: ``--since``: per arm, the last ``seq`` the history wrote; live telemetry samples
        #: up to it are already in the file. Checked per (arm, key) until one is past it
        self._written_through = dict(written_through or {})
        self._past_it: set[tuple[str, str]] = set()
        self._active = ActiveAlarms(sink.prefix)
        self._active_channel: int | None = None
        #: why the writer stopped before it was asked to (a failed write, or a bug)
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="armada-record-writer")
        self._thread.start()

    @property
    def unstarted(self) -> bool:
        return self._thread is None

    def stop(self, timeout_s: float = 10.0) -> None:
        """Write what was handed over, then close the file."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self.inbox.ready.wait(WAIT_S)
                self._write(self.inbox.drain())
                self.sink.flush_if_old()
            self._write(self.inbox.drain())
            self.sink.close()
        except OSError as exc:
            self.error = exc
            _logger.error(
                "cannot write %s: %s; recording stopped, the file is readable up to its "
                "last complete chunk (%d bytes)",
                self.sink.path,
                exc,
                self.sink.bytes_written,
            )
        except Exception as exc:  # a bug: say so, keep what was written
            self.error = exc
            _logger.exception("the writer stopped; %s ends at its last chunk", self.sink.path)

    def _write(self, items: list[tuple[str, bytes, int, str]]) -> None:
        sink, counters = self.sink, self.inbox.counters
        channels = sink.channels
        written = size = 0
        for key, data, log_ns, kind in items:
            if self._written_through and kind == KIND_SAMPLE and self._already_written(key, data):
                continue
            channel_id = channels.get(key)
            if channel_id is None:
                if len(channels) >= MAX_CHANNELS or len(key) > MAX_KEY_CHARS:
                    counters.refused_keys += 1
                    continue
                channel_id = sink.channel_for(key, kind)
            publish_ns = log_ns if kind == KIND_LIVELINESS else (payload_ts_ns(data) or log_ns)
            sink.write(channel_id, data, log_ns, publish_ns)
            derived = self._active.take(key, data)
            if derived is not None:
                if self._active_channel is None:
                    topic, schema = ACTIVE_ALARMS_TOPIC, active_alarms_schema()
                    self._active_channel = sink.derived_channel(topic, schema)
                sink.write(self._active_channel, derived, log_ns, publish_ns)
            written += 1
            size += len(data)
        counters.written += written
        counters.bytes_in += size

    def _already_written(self, key: str, data: bytes) -> bool:
        """A live telemetry sample whose datagram the history wrote (``--since``)."""
        parsed = keys.parse_arm_key(key, self.sink.prefix)
        if parsed is None or parsed in self._past_it or parsed[1] not in keys.TELEMETRY_KEYS:
            return False
        through = self._written_through.get(parsed[0])
        if through is None:
            return False
        try:
            seq = orjson.loads(data).get("seq")
        except (orjson.JSONDecodeError, AttributeError):
            return False
        if isinstance(seq, int) and seq <= through:
            return True
        self._past_it.add(parsed)
        return False


# --- the command ---------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    zclient.add_arguments(parser, what="a router or gateway peer")
    parser.add_argument(
        "--keys",
        action="append",
        metavar="EXPR",
        help="key expression to record, repeatable (default: <prefix>/arm/**, <prefix>/fleet/**)",
    )
    parser.add_argument("--out", required=True, type=Path, metavar="FILE.mcap", help="the file")
    parser.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    parser.add_argument(
        "--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)"
    )
    parser.add_argument(
        "--since",
        type=parse_since,
        metavar="S",
        help=f"begin with the last S seconds (30, 30s, 1m; at most {MAX_SINCE_S:g} s) from "
        "the gateways' history",
    )
    parser.add_argument(
        "--progress",
        type=float,
        metavar="S",
        help="a progress line every S seconds (default: 1 on a terminal, 10 otherwise; 0: none)",
    )


def parse_since(text: str) -> float:
    """``--since``: seconds (``30``, ``30s``, ``1.5s``, ``1m``), above 0, at most MAX_SINCE_S."""
    number, scale = text.strip(), 1.0
    if number.endswith("m"):
        number, scale = number[:-1], 60.0
    elif number.endswith("s"):
        number = number[:-1]
    try:
        seconds = float(number) * scale
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a duration: {text!r} (e.g. 30s)") from None
    if not 0 < seconds <= MAX_SINCE_S:
        raise argparse.ArgumentTypeError(
            f"{text!r}: the gateways answer at most {MAX_SINCE_S:g} s of history"
        )
    return seconds


def selectors(args: argparse.Namespace) -> list[str]:
    if args.keys:
        return list(args.keys)
    prefix = args.key_prefix
    return [keys.all_arms_selector(prefix), keys.fleet_selector(prefix)]


@contextmanager
def subscribed(session: Any, exprs: list[str], inbox: Inbox) -> Iterator[None]:
    """Samples and liveliness tokens of every expression into the inbox."""
    handles: list[Any] = []
    try:
        for expr in exprs:
            handles.append(session.declare_subscriber(expr, inbox.on_sample))
            liveliness = session.liveliness()
            handles.append(liveliness.declare_subscriber(expr, inbox.on_token, history=True))
        yield
    finally:
        for handle in handles:
            handle.undeclare()


def progress_line(counters: Counters, sink: McapSink, elapsed_s: float, rate: float) -> str:
    minutes, seconds = divmod(int(elapsed_s), 60)
    lost = counters.dropped + counters.too_large + counters.refused_keys
    return (
        f"recording: {counters.written} samples, {rate:.0f}/s, "
        f"{sink.bytes_written / 1e6:.1f} MB, {minutes // 60}:{minutes % 60:02d}:{seconds:02d} "
        f"elapsed, {len(sink.channels)} channels, {lost} dropped"
    )


def _stop_on_sigterm(stop: threading.Event) -> Callable[[], None]:
    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = signal.signal(signal.SIGTERM, handler)

    def restore() -> None:
        signal.signal(signal.SIGTERM, previous)

    return restore


def run(args: argparse.Namespace) -> int:
    exprs = selectors(args)
    options = zclient.ClientOptions.of(args)
    sink = McapSink(path=args.out, prefix=options.prefix)
    try:
        sink.open(overwrite=args.force)
    except FileExistsError:
        print(f"armada record: {args.out} exists (--force overwrites it)", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"armada record: cannot write {args.out}: {exc}", file=sys.stderr)
        return 1
    try:
        session = zclient.open_session(options)
    except zclient.ClientError as exc:
        sink.close()
        print(f"armada record: {exc}", file=sys.stderr)
        return 1
    inbox = Inbox()
    recorder = Recorder(inbox=inbox, sink=sink)
    stop = threading.Event()
    restore = _stop_on_sigterm(stop)
    interval_s = args.progress if args.progress is not None else (1.0 if _tty() else 10.0)
    started = time.monotonic()
    try:
        with subscribed(session, exprs, inbox):
            if args.since is not None:  # the live samples wait in the inbox meanwhile
                history = write_history(session, sink, exprs, args.since, max_channels=MAX_CHANNELS)
                inbox.counters.written += history.written
                inbox.counters.bytes_in += history.bytes_in
                inbox.counters.refused_keys += history.refused_keys
                recorder = Recorder(inbox=inbox, sink=sink, written_through=history.through)
            recorder.start()
            print(f"recording {', '.join(exprs)} into {args.out}", file=sys.stderr, flush=True)
            _wait(args, stop, recorder, started, interval_s)
    except KeyboardInterrupt:
        pass
    finally:
        restore()
        session.close()
        recorder.stop()
        if recorder.unstarted:  # stopped while the history was written: close it here
            with suppress(OSError):
                sink.close()
    return _summary(args, recorder, started)


def _tty() -> bool:
    return sys.stderr.isatty()


def _wait(
    args: argparse.Namespace,
    stop: threading.Event,
    recorder: Recorder,
    started: float,
    interval_s: float,
) -> None:
    counters, sink = recorder.inbox.counters, recorder.sink
    last_at, last_written = started, 0
    next_line = started + interval_s if interval_s > 0 else float("inf")
    end = started + args.duration if args.duration is not None else float("inf")
    while not stop.is_set() and recorder.error is None:
        now = time.monotonic()
        if now >= end:
            return
        if now >= next_line:
            rate = (counters.written - last_written) / max(now - last_at, 1e-9)
            last_at, last_written = now, counters.written
            line = progress_line(counters, sink, now - started, rate)
            print(f"\r{line}" if _tty() else line, end="" if _tty() else "\n", file=sys.stderr)
            sys.stderr.flush()
            next_line = now + interval_s
        stop.wait(min(0.1, max(0.0, min(end, next_line) - now)))


def _summary(args: argparse.Namespace, recorder: Recorder, started: float) -> int:
    counters, sink = recorder.inbox.counters, recorder.sink
    if _tty():
        print(file=sys.stderr)
    elapsed = time.monotonic() - started
    print(
        f"recorded {counters.written} samples on {len(sink.channels)} channels into "
        f"{args.out} ({sink.bytes_written / 1e6:.1f} MB) in {elapsed:.1f} s; dropped "
        f"{counters.dropped} (writer behind), {counters.too_large} (over "
        f"{MAX_PAYLOAD_BYTES} bytes), {counters.refused_keys} (keys refused)",
        file=sys.stderr,
    )
    if recorder.error is not None:
        print(
            f"armada record: {args.out}: {recorder.error}; the file is readable up to its "
            f"last complete chunk ({sink.messages_on_disk} samples)",
            file=sys.stderr,
        )
        return 1
    return 0
