"""``armada fleet``, ``alarms``, ``ack``, ``forget``, ``incident``: their arguments (what each
command then does and prints is ``fleet.commands``; the small Zenoh client they ask
through, ``fleet.client``).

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
import re
import sys
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import NamedTuple

from armada.runtime import zclient
from fleet.client import MAX_REPLIES, MAX_REPLY_BYTES, ask, client_session, decode_alarm_list
from fleet.commands import (
    EXIT_CONFIG,
    EXIT_REFUSED,
    EXIT_UNREACHABLE,
    acknowledge,
    fetch_incident,
    forget_arm,
    format_table,
    list_alarms,
)

#: The public names, the commands' (``fleet.commands``) and the client's (``fleet.client``)
#: among them, importable from here.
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
