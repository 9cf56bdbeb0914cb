"""``armada fleet``, ``alarms``, ``ack``, ``forget``, ``incident``: their arguments and what
each prints (the small Zenoh client they ask through is ``fleet.client``).

``armada fleet --config FILE`` runs the fleet service. ``armada alarms``, ``armada ack`` and
``armada forget`` talk to a running one over Zenoh as a client of any endpoint that reaches
it (the site's router, or the service's own listen endpoint), through its queryables
``fleet/alarms``, ``fleet/ack`` and ``fleet/forget`` (``armada.contract.keys``);
``armada incident ID --out FILE`` fetches an alarm's incident file from ``fleet/incident``.
Building the parser imports neither Zenoh nor the service.

Exit status: 0 success; 1 the service refused (an unknown alarm or arm) or failed; 2 bad
arguments or configuration; 3 no Zenoh router, or no fleet service, reachable within
``--timeout``.
"""

from __future__ import annotations

import argparse
import getpass
import json
import re
import sys
import time
from collections.abc import Callable, Sequence
from datetime import datetime
from pathlib import Path
from typing import NamedTuple, TypeVar

from armada.contract import keys, payloads
from armada.runtime import zclient
from armada.runtime.display import clean, date_time_text
from fleet.client import (
    MAX_REPLIES,
    MAX_REPLY_BYTES,
    ask,
    client_session,
    decode_alarm_list,
    first_line,
)
from fleet.errors import RefusedError, UnreachableError

#: The public names, the client's among them (``fleet.client``), importable from here.
__all__ = [
    "DEFAULT_CONNECT",
    "DEFAULT_TIMEOUT_S",
    "EXIT_CONFIG",
    "EXIT_REFUSED",
    "EXIT_UNREACHABLE",
    "MAX_REPLIES",
    "MAX_REPLY_BYTES",
    "Subcommand",
    "ack",
    "acknowledge",
    "alarms",
    "ask",
    "client_session",
    "decode_alarm_list",
    "fetch_incident",
    "fleet",
    "forget",
    "forget_arm",
    "format_table",
    "incident",
    "list_alarms",
    "parse_since",
]

EXIT_REFUSED = 1
EXIT_CONFIG = 2
EXIT_UNREACHABLE = 3
DEFAULT_CONNECT = zclient.DEFAULT_CONNECT
DEFAULT_TIMEOUT_S = 3.0
#: Characters that would split a selector's parameters (``id=..;by=..``).
_SELECTOR_SEPARATORS = frozenset(";=&#")
_SECONDS_AGO = re.compile(r"(\d+(?:\.\d*)?)\s*([smhd]?)")
_UNIT_S = {"": 1.0, "s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}


class Subcommand(NamedTuple):
    """What ``armada.tools.cli`` needs of a subcommand."""

    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


# --- armada fleet --------------------------------------------------------------------------


def _add_fleet_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", required=True, type=Path, metavar="FILE", help="fleet configuration (TOML)"
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="validate the configuration, print a summary and exit (0 valid, 2 invalid)",
    )


def _run_fleet(args: argparse.Namespace) -> int:
    from armada.runtime.config import read_toml  # noqa: PLC0415
    from armada.runtime.errors import ConfigError  # noqa: PLC0415
    from fleet.config import parse_fleet_config  # noqa: PLC0415

    options = zclient.ServiceClientOptions.of(args)  # over the file's [zenoh]: they win
    try:
        data = options.over(read_toml(args.config, ConfigError))
        config = parse_fleet_config(data, options.source(args.config), base_dir=args.config.parent)
    except ConfigError as exc:
        print(f"armada fleet: invalid configuration\n{exc}", file=sys.stderr)
        return EXIT_CONFIG
    if args.check:
        zenoh_cfg = config.zenoh
        endpoints = ", ".join([*zenoh_cfg.connect, *zenoh_cfg.listen]) or "no endpoints"
        alertmanager = config.alertmanager.url or "no Alertmanager"
        print(
            f"{args.config}: valid; fleet {config.fleet.id}; zenoh {zenoh_cfg.mode} "
            f"({endpoints}); journal {config.journal.path}; {alertmanager}"
        )
        return 0
    from fleet.runner import run_until_signalled  # noqa: PLC0415

    return run_until_signalled(config)


fleet = Subcommand(_add_fleet_arguments, _run_fleet)


# --- arguments of armada alarms / armada ack -----------------------------------------------


def parse_since(text: str, *, now: Callable[[], float] = time.time) -> float:
    """``--since``: ISO 8601 (local time without an offset) or seconds ago -> Unix seconds."""
    ago = _SECONDS_AGO.fullmatch(text.strip())
    if ago:
        return now() - float(ago[1]) * _UNIT_S[ago[2]]
    try:
        moment = datetime.fromisoformat(text.strip())
    except ValueError:
        raise ValueError(
            f"{text!r} is neither ISO 8601 (2025-06-01T08:00:00) nor seconds ago (90, 15m, 2h, 1d)"
        ) from None
    if moment.tzinfo is None:
        moment = moment.astimezone()  # a naive time is the local time
    return moment.timestamp()


def _since_argument(text: str) -> float:
    try:
        return parse_since(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _parameter_argument(text: str) -> str:
    """An id or name that travels as a selector parameter: no separators, not empty."""
    if not text or _SELECTOR_SEPARATORS & set(text):
        raise argparse.ArgumentTypeError(f"{text!r}: must not be empty or contain ; = & #")
    return text


def _add_connection_arguments(parser: argparse.ArgumentParser) -> None:
    zclient.add_arguments(
        parser,
        what="the fleet service",
        prefix_help="the service's [zenoh] key_prefix (default: none)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        metavar="SECONDS",
        help="how long to look for the router and the service (default: %(default)s)",
    )


def _add_alarms_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--active", action="store_true", help="only alarms not cleared (default: cleared ones too)"
    )
    parser.add_argument("--arm", type=_parameter_argument, metavar="ID", help="only this arm")
    parser.add_argument(
        "--since",
        type=_since_argument,
        metavar="T",
        help="only alarms with a transition since T: an ISO 8601 time (2025-06-01T08:00, local "
        "unless it has an offset or Z) or seconds ago (90; or 90s, 15m, 2h, 1d)",
    )
    parser.add_argument("--json", action="store_true", help="print a JSON list, not a table")
    _add_connection_arguments(parser)


def _add_ack_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "alarm_id", type=_parameter_argument, metavar="ALARM_ID", help="as `armada alarms` shows it"
    )
    parser.add_argument(
        "--by", type=_parameter_argument, metavar="NAME", help="who acknowledges (default: $USER)"
    )
    parser.add_argument(
        "--note",
        type=_parameter_argument,
        metavar="TEXT",
        help="a note kept with the acknowledgement (detail.ack_note; up to 256 characters)",
    )
    _add_connection_arguments(parser)


def _add_incident_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Fetch an alarm's incident file (the arm's seconds around the raise, an MCAP file as "
        "`armada record` writes it: `armada replay FILE` plays it, Foxglove opens it) from "
        "the fleet service. Exit 0 "
        "written, 1 refused (no incident, or it is pending or failed: the reason is said), "
        "2 bad arguments, 3 no router or no fleet service within --timeout."
    )
    parser.add_argument(
        "alarm_id", type=_parameter_argument, metavar="ALARM_ID", help="as `armada alarms` shows it"
    )
    parser.add_argument("--out", type=Path, required=True, metavar="FILE", help="where to write it")
    parser.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    _add_connection_arguments(parser)


def _add_forget_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Forget a decommissioned arm: the fleet service clears every active alarm of it (the "
        "clear says who forgot it and why; journaled, published and resolved in Alertmanager "
        "as any clear), and drops it from fleet/arms and its metrics. If the arm's data or "
        "liveliness token comes again, it is a new arm. --all-offline forgets every arm "
        "offline now in one call (e.g. after a flood of made-up arm ids). Exit 0 done, 1 "
        "refused (unknown arm), 2 bad arguments, 3 no router or no fleet service within "
        "--timeout."
    )
    parser.add_argument(
        "arm",
        nargs="?",
        type=_parameter_argument,
        metavar="ARM",
        help="the arm id, as `armada alarms` shows it",
    )
    parser.add_argument(
        "--all-offline",
        action="store_true",
        help="forget every arm that is offline now, instead of one ARM",
    )
    parser.add_argument(
        "--user",
        "--by",
        dest="by",
        type=_parameter_argument,
        metavar="U",
        help="who forgets it (default: $USER)",
    )
    parser.add_argument(
        "--reason",
        type=_parameter_argument,
        metavar="TEXT",
        help="why, in the clears' reason (e.g. 'decommissioned'; no ; = & #)",
    )
    _add_connection_arguments(parser)


# --- the client ----------------------------------------------------------------------------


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


def _run_incident(args: argparse.Namespace) -> int:
    return fetch_incident(
        args.alarm_id,
        out=args.out,
        force=args.force,
        connect=args.connect,
        config_file=args.zenoh_config,
        prefix=args.key_prefix,
        timeout_s=args.timeout,
    )


def _default_user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


def _run_alarms(args: argparse.Namespace) -> int:
    return list_alarms(
        connect=args.connect,
        config_file=args.zenoh_config,
        prefix=args.key_prefix,
        timeout_s=args.timeout,
        active=args.active,
        arm=args.arm,
        since=args.since,
        as_json=args.json,
    )


def _run_ack(args: argparse.Namespace) -> int:
    return acknowledge(
        args.alarm_id,
        by=args.by or _default_user(),
        note=args.note or "",
        connect=args.connect,
        config_file=args.zenoh_config,
        prefix=args.key_prefix,
        timeout_s=args.timeout,
    )


def _run_forget(args: argparse.Namespace) -> int:
    if (args.arm is None) == (not args.all_offline):
        print("armada forget: give one ARM or --all-offline", file=sys.stderr)
        return EXIT_CONFIG  # (2: bad arguments, as argparse exits)
    return forget_arm(
        None if args.all_offline else args.arm,
        by=args.by or _default_user(),
        reason=args.reason or "",
        connect=args.connect,
        config_file=args.zenoh_config,
        prefix=args.key_prefix,
        timeout_s=args.timeout,
    )


alarms = Subcommand(_add_alarms_arguments, _run_alarms)
ack = Subcommand(_add_ack_arguments, _run_ack)
forget = Subcommand(_add_forget_arguments, _run_forget)
incident = Subcommand(_add_incident_arguments, _run_incident)
