"""``armada record --since``: the recent past at the head of the file, from the gateways'
history (``arm/<id>/history``, :class:`armada.contract.payloads.HistoryAnswer`).

Before the recorder's thread starts (the subscribers already fill its inbox), each
recorded arm's gateway is asked its history, one arm at a time (one answer in memory), and
the raw datagrams are written as the payloads the gateway published for them
(``armada.runtime.history_payloads``): the same channels and schemas, log time = publish
time = the gateway's receive time. What the history lacked is stated in the file's
``armada.history`` metadata, one record per arm.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Any, Final

from armada.contract import keys, payloads
from armada.runtime.mcapfile import KIND_SAMPLE, McapSink

#: ``--since``: the longest past a recording may start with (one history query per arm).
MAX_SINCE_S: Final = payloads.MAX_HISTORY_WINDOW_S
#: How long one arm's history query may take (the gateway caps its answer at 16 MiB).
HISTORY_TIMEOUT_S: Final = 10.0
#: Arms whose history is asked at most (one after another: one answer in memory at once).
MAX_HISTORY_ARMS: Final = 1000
#: The metadata record of each arm's history (``armada.history``).
HISTORY_METADATA: Final = "armada.history"


# --- the recent past (--since) --------------------------------------------------------------


def _intersects(exprs: list[str], key: str) -> bool:
    import zenoh  # noqa: PLC0415 - the CLI parser must not import Zenoh

    target = zenoh.KeyExpr(key)
    return any(zenoh.KeyExpr(expr).intersects(target) for expr in exprs)


def history_arms(session: Any, exprs: list[str], prefix: str) -> list[str]:
    """The arms the recording covers, as their gateways know them: every configured arm
    answers a ``get`` of its ``link`` (an arm offline now still has its last seconds)."""
    found: set[str] = set()
    for reply in session.get(keys.arm_selector("link", prefix=prefix), timeout=HISTORY_TIMEOUT_S):
        if reply.ok is None:
            continue
        parsed = keys.parse_arm_key(str(reply.ok.key_expr), prefix)
        if parsed is not None:
            found.add(parsed[0])
    covered = [
        arm for arm in sorted(found) if _intersects(exprs, keys.arm_base(arm, prefix) + "/**")
    ]
    return covered[:MAX_HISTORY_ARMS]


def ask_history(
    session: Any, arm: str, prefix: str, since: float, until: float
) -> payloads.HistoryAnswer | str:
    """One arm's history answer, or why there is none."""
    selector = f"{keys.arm_history_key(arm, prefix)}?{keys.history_parameters(since, until)}"
    problems: list[str] = []
    for reply in session.get(selector, timeout=HISTORY_TIMEOUT_S):
        if reply.ok is None:
            problems.append(reply.err.payload.to_string() if reply.err is not None else "no reply")
            continue
        try:
            return payloads.HistoryAnswer.decode(reply.ok.payload.to_bytes())
        except ValueError as exc:  # pydantic's ValidationError is one
            problems.append(f"an answer that does not decode: {str(exc)[:200]}")
    return "; ".join(problems) or "no gateway answered (history off, or an older gateway)"


def history_gaps(answer: payloads.HistoryAnswer) -> list[str]:
    """What the answer's window lacks, in words (the file's metadata and the console)."""
    gaps: list[str] = []
    if answer.started_at > answer.since:
        gaps.append(
            f"the gateway began holding the arm {answer.started_at - answer.since:.1f} s into "
            "the window (it, or its worker, restarted or was started then)"
        )
    if answer.kept_since is None:
        gaps.append("the gateway holds no datagram of the arm")
    elif answer.kept_since > max(answer.since, answer.started_at) + 1.0:
        gaps.append(
            f"the history holds only from {answer.kept_since - answer.since:.1f} s into the window"
        )
    if answer.truncated:
        gaps.append("the answer was cut at its size cap")
    if answer.lost:
        gaps.append(f"{answer.lost} datagrams the push cycle made expected did not come")
    return gaps


@dataclass
class HistoryWritten:
    """What :func:`write_history` wrote: per arm the last ``seq`` (live samples up to it are
    not written again), and the counts the recorder's ``Counters`` add."""

    through: dict[str, int] = field(default_factory=dict)
    written: int = 0
    bytes_in: int = 0
    #: samples of a new key beyond ``max_channels``
    refused_keys: int = 0


def write_history(
    session: Any, sink: McapSink, exprs: list[str], since_s: float, *, max_channels: int
) -> HistoryWritten:
    """Write the last ``since_s`` seconds of every covered arm (one arm at a time: one
    answer in memory), a new channel only below ``max_channels``."""
    from armada.runtime.history_payloads import HistoryPayloads  # noqa: PLC0415 - heavy, --since only

    prefix = sink.prefix
    until = time.time()
    since = until - since_s
    done = HistoryWritten()
    for arm in history_arms(session, exprs, prefix):
        answer = ask_history(session, arm, prefix, since, until)
        if isinstance(answer, str):
            print(f"armada record: no history of {arm}: {answer}", file=sys.stderr)
            sink.add_metadata(HISTORY_METADATA, {"arm": arm, "error": answer})
            continue
        names = [
            name for name in keys.ARM_KEYS if _intersects(exprs, keys.arm_key(arm, name, prefix))
        ]
        builder = HistoryPayloads(arm, names)
        first_seq = answer.first_seq or 0
        for index, (ts, text) in enumerate(answer.datagrams):
            ts_ns = int(ts * 1e9)
            for name, payload in builder.datagram(ts, first_seq + index, text.encode()):
                key = keys.arm_selector(name, arm, prefix)  # one key: no wildcard
                channel_id = sink.channels.get(key)
                if channel_id is None:
                    if len(sink.channels) >= max_channels:
                        done.refused_keys += 1
                        continue
                    channel_id = sink.channel_for(key, KIND_SAMPLE)
                sink.write(channel_id, payload, ts_ns, ts_ns)
                done.written += 1
                done.bytes_in += len(payload)
        if answer.datagrams and answer.first_seq is not None:
            done.through[arm] = answer.first_seq + len(answer.datagrams) - 1
        gaps = history_gaps(answer)
        sink.add_metadata(HISTORY_METADATA, _history_record(answer, gaps))
        print(
            f"history of {arm}: {len(answer.datagrams)} datagrams"
            + (f"; {'; '.join(gaps)}" if gaps else ", the whole window"),
            file=sys.stderr,
        )
    return done


def _history_record(answer: payloads.HistoryAnswer, gaps: list[str]) -> dict[str, str]:
    record = {
        "arm": answer.arm,
        "since": repr(answer.since),
        "until": repr(answer.until),
        "started_at": repr(answer.started_at),
        "kept_since": "" if answer.kept_since is None else repr(answer.kept_since),
        "truncated": str(answer.truncated).lower(),
        "lost": "" if answer.lost is None else str(answer.lost),
        "datagrams": str(len(answer.datagrams)),
    }
    if answer.datagrams:
        record["first_ts"] = repr(answer.datagrams[0][0])
        record["last_ts"] = repr(answer.datagrams[-1][0])
    record["gaps"] = "; ".join(gaps)
    return record
