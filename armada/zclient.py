"""The Zenoh client session of Armada's command-line tools (watch, alarms, ack, record, ...).

    --connect ENDPOINT     where the router (or a gateway peer) is; repeatable
    --zenoh-config FILE    a Zenoh JSON5 file, e.g. ``armada certs init``'s operator.json5
                           or reader.json5 for a site with mutual TLS and access control

Multicast scouting is always off. With neither option the tools connect to
``DEFAULT_CONNECT``; with a file and no ``--connect`` they use the file's endpoints.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def add_arguments(parser: argparse.ArgumentParser, *, what: str = "the deployment") -> None:
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"Zenoh endpoint that reaches {what}, repeatable (default: {DEFAULT_CONNECT}, "
        "or the --zenoh-config file's)",
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="Zenoh JSON5 config of this client (TLS certificates, e.g. an `armada certs "
        "init` role file); --connect overrides its endpoints",
    )


def client_config(connect: Sequence[str], config_file: Path | None = None) -> zenoh.Config:
    """A client config: the file (if any), mode client, no multicast, the endpoints."""
    import zenoh  # noqa: PLC0415 - building a CLI parser must not import Zenoh

    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if connect or config_file is None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect) or [DEFAULT_CONNECT]))
    return conf


def endpoints_text(connect: Sequence[str], config_file: Path | None = None) -> str:
    """Where a client of these options connects, for messages."""
    if connect:
        return ", ".join(connect)
    return f"the endpoints of {config_file}" if config_file else DEFAULT_CONNECT
