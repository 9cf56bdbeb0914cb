"""What ``armada alarms``, ``ack``, ``forget`` and ``incident`` do once their arguments are
parsed (``fleet.cli``): ask the fleet service's queryable through ``fleet.client``, print
the answer (a table or JSON, one line per acknowledgement or forget, the incident file
written whole), and return the exit status.

Exit status: 0 success; 1 the service refused (an unknown alarm or arm) or failed; 2 bad
arguments or configuration; 3 no Zenoh router, or no fleet service, reachable within the
timeout.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

from armada.contract import keys, payloads
from armada.runtime import zclient
from armada.runtime.display import clean, date_time_text
from fleet.client import ask, client_session, decode_alarm_list, first_line
from fleet.errors import RefusedError, UnreachableError

EXIT_REFUSED = 1
EXIT_CONFIG = 2
EXIT_UNREACHABLE = 3


# --- the commands ----------------------------------------------------------------------------


def _latest_per_alarm(events: Sequence[payloads.AlarmEvent]) -> list[payloads.AlarmEvent]:
    """One row per alarm: its newest transition (by seq, then by order), oldest alarm first."""
    latest: dict[str, payloads.AlarmEvent] = {}
    for event in events:
        known = latest.get(event.id)
        if known is None or event.seq >= known.seq:
            latest[event.id] = event
    return sorted(latest.values(), key=lambda e: (e.raised_at, e.id))


def format_table(alarms: Sequence[payloads.AlarmEvent]) -> str:
    """A fixed-width table, one alarm per line; the text last (it is the longest)."""
    if not alarms:
        return "no alarms"
    header = ("ID", "ARM", "KIND", "SEVERITY", "STATE", "RAISED", "CLEARED", "CODE", "JOINT")
    rows = [
        (
            clean(a.id),
            clean(a.arm),
            a.kind,
            a.severity,
            clean(f"{a.state} by {a.acked_by}")
            if a.state == "acknowledged" and a.acked_by
            else a.state,
            date_time_text(a.raised_at),
            date_time_text(a.cleared_at),
            clean(a.hex or ("-" if a.code is None else str(a.code))),
            "-" if a.joint is None else str(a.joint),
        )
        for a in alarms
    ]
    widths = [max(len(row[i]) for row in (header, *rows)) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(header, widths, strict=True)) + "  TEXT"]
    lines.extend(
        "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) + f"  {clean(alarm.text)}"
        for row, alarm in zip(rows, alarms, strict=True)
    )
    return "\n".join(lines)


def _client_failure(
    command: str, exc: UnreachableError | RefusedError | zclient.ClientConfigError
) -> int:
    """Say on stderr why ``armada <command>`` got no answer to use; its exit status: no
    router or service in time, the service refused, or the options make no Zenoh config."""
    print(f"armada {command}: {exc}", file=sys.stderr)
    if isinstance(exc, UnreachableError):
        return EXIT_UNREACHABLE
    if isinstance(exc, RefusedError):
        return EXIT_REFUSED
    return EXIT_CONFIG


_Reply = TypeVar("_Reply")


def _query(
    command: str,
    key: str,
    parameters: dict[str, str],
    decode: Callable[[bytes], list[_Reply]],
    *,
    connect: Sequence[str],
    timeout_s: float,
    config_file: Path | None,
) -> list[_Reply] | int:
    """Ask the fleet service's queryable ``key``: its answers decoded, or, once it said
    why on stderr, the exit status (unreachable; refused, or no answer that decodes).

    Each answer is decoded on its own: one that does not decode (anyone who may answer
    the queryable can send anything) is refused with a note on stderr, and the others
    are still used.
    """
    deadline = time.monotonic() + timeout_s
    notes: list[str] = []
    try:
        with client_session(connect, deadline, config_file) as session:
            answers = ask(session, key, parameters, deadline, notes)
    except (UnreachableError, RefusedError, zclient.ClientConfigError) as exc:
        return _client_failure(command, exc)
    decoded: list[_Reply] = []
    good = 0
    for number, answer in enumerate(answers, 1):
        try:
            decoded.extend(decode(answer))
            good += 1
        except (ValueError, RecursionError) as exc:  # ValidationError is a ValueError; deep
            # nesting ([[[[...) makes json.loads recurse
            notes.append(f"reply {number} of {len(answers)} refused: {first_line(exc)}")
    for note in notes:
        print(f"armada {command}: {note}", file=sys.stderr)
    return decoded if good else EXIT_REFUSED


def list_alarms(
    *,
    connect: Sequence[str],
    prefix: str,
    timeout_s: float,
    active: bool,
    arm: str | None,
    since: float | None,
    as_json: bool,
    config_file: Path | None = None,
) -> int:
    parameters: dict[str, str] = {}
    if not active:
        parameters["all"] = "true"
    if arm:
        parameters["arm"] = arm
    if since is not None:
        parameters["since"] = f"{since:.3f}"
    events = _query(
        "alarms",
        keys.fleet_alarms_key(prefix),
        parameters,
        decode_alarm_list,
        connect=connect,
        timeout_s=timeout_s,
        config_file=config_file,
    )
    if isinstance(events, int):
        return events
    rows = _latest_per_alarm(events)
    if as_json:
        # through pydantic's JSON, which writes a time that is not finite as null (json.dumps
        # would write NaN, which is not JSON); ensure_ascii: no raw control character out
        dumped = [json.loads(row.model_dump_json(exclude_none=True)) for row in rows]
        print(json.dumps(dumped))
    else:
        print(format_table(rows))
    return 0


def acknowledge(
    alarm_id: str,
    *,
    by: str,
    connect: Sequence[str],
    prefix: str,
    timeout_s: float,
    config_file: Path | None = None,
    note: str = "",
) -> int:
    replies = _query(
        "ack",
        keys.fleet_ack_key(prefix),
        {"id": alarm_id, "by": by, **({"note": note} if note else {})},
        lambda answer: [payloads.AckReply.decode(answer)],
        connect=connect,
        timeout_s=timeout_s,
        config_file=config_file,
    )
    if isinstance(replies, int):
        return replies
    errors: list[str] = []
    for reply in replies:
        a = reply.alarm
        if reply.ok and a is not None and a.id == alarm_id:
            text = f"{a.arm} {a.kind} ({a.severity}): {a.text}"
            print(f"acknowledged {alarm_id} by {clean(by)}: {clean(text)}")
            return 0
        if reply.ok:  # a success about another alarm (or none) is no acknowledgement of this
            about = "no alarm" if a is None else f"alarm {a.id!r}"
            errors.append(f"a reply about {clean(about)}, not this one: ignored")
        else:
            errors.append(clean(reply.error or "refused"))
    print(f"armada ack: {alarm_id}: {'; '.join(errors)}", file=sys.stderr)
    return EXIT_REFUSED


def forget_arm(
    arm: str | None,
    *,
    by: str,
    reason: str,
    connect: Sequence[str],
    prefix: str,
    timeout_s: float,
    config_file: Path | None = None,
) -> int:
    """Forget ``arm``, or (``arm`` None) every arm offline now."""
    parameters = {"arm": arm, "by": by} if arm is not None else {"offline": "true", "by": by}
    if reason:
        parameters["reason"] = reason
    replies = _query(
        "forget",
        keys.fleet_forget_key(prefix),
        parameters,
        lambda answer: [payloads.ForgetReply.decode(answer)],
        connect=connect,
        timeout_s=timeout_s,
        config_file=config_file,
    )
    if isinstance(replies, int):
        return replies
    done = [r for r in replies if r.ok and (r.arm == arm if arm is not None else not r.arm)]
    for reply in done:
        total = len(reply.cleared) if reply.cleared_total is None else reply.cleared_total
        what = reply.arm if arm is not None else f"{len(reply.arms)} offline arm(s)"
        print(f"forgot {clean(what)} by {clean(by)}: {total} alarm(s) cleared")
        if arm is None and reply.arms:
            print(f"  arms: {clean(' '.join(reply.arms))}")
        for a in reply.cleared:
            where = "" if arm is not None else f" {a.arm}"
            print(f"  cleared {clean(f'{a.id}{where} {a.kind} ({a.severity}): {a.text}')}")
        if reply.warning:
            print(f"armada forget: {clean(what)}: {clean(reply.warning)}", file=sys.stderr)
    if done:
        return 0
    errors = "; ".join(
        f"a reply about arm {clean(repr(r.arm))}, not this one: ignored"
        if r.ok
        else clean(r.error or "refused")
        for r in replies
    )
    print(f"armada forget: {arm or 'offline arms'}: {errors}", file=sys.stderr)
    return EXIT_REFUSED


def fetch_incident(
    alarm_id: str,
    *,
    out: Path,
    force: bool,
    connect: Sequence[str],
    prefix: str,
    timeout_s: float,
    config_file: Path | None = None,
) -> int:
    """``armada incident``: the file written to ``out`` (whole, or not at all)."""
    from fleet.incidents import MAX_INCIDENT_FILE_BYTES, describe_incident  # noqa: PLC0415

    if out.exists() and not force:
        print(f"armada incident: {out} exists (--force overwrites it)", file=sys.stderr)
        return EXIT_CONFIG
    deadline = time.monotonic() + timeout_s
    try:
        with client_session(connect, deadline, config_file) as session:
            answers = ask(
                session,
                keys.fleet_incident_key(prefix),
                {"id": alarm_id},
                deadline,
                max_bytes=MAX_INCIDENT_FILE_BYTES,
            )
    except (UnreachableError, RefusedError, zclient.ClientConfigError) as exc:
        return _client_failure("incident", exc)
    data = answers[0]
    try:
        summary = describe_incident(data)
    except ValueError as exc:
        print(f"armada incident: the reply is not an incident file: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    part = out.with_name(out.name + ".part")
    try:
        part.write_bytes(data)
        part.replace(out)
    except OSError as exc:
        print(f"armada incident: cannot write {out}: {exc.strerror}", file=sys.stderr)
        return EXIT_CONFIG
    print(f"incident of alarm {alarm_id}: {len(data)} bytes to {out}; {clean(summary)}")
    return 0
