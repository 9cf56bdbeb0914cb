"""The Zenoh client options and session of every Armada tool that joins the bus.

``armada watch``, ``record``, ``replay``, ``foxglove``, ``alarms``, ``ack`` and ``forget``
take the same options, from :func:`add_arguments`, and open their session with
:func:`open_session`, so a site made by ``armada certs init`` is joined the same way by
all of them (``--zenoh-config <site>/<role>.json5``)::

    --connect ENDPOINT     where the router (or a gateway peer) is; repeatable
    --zenoh-config FILE    a Zenoh JSON5 file, e.g. ``armada certs init``'s reader.json5 or
                           operator.json5 for a site with mutual TLS and access control
    --key-prefix P         the deployment's ``[zenoh] key_prefix`` (``--prefix``: the old
                           spelling, still taken, with a deprecation note)

The services, ``armada gateway`` and ``armada fleet``, read their session from the
``[zenoh]`` table of their ``--config`` file; :func:`add_service_arguments` gives them the
same ``--connect``, ``--zenoh-config`` and ``--key-prefix``, and
:class:`ServiceClientOptions` sets what was given over that table before it is validated:
the command line wins (``--connect`` replaces ``connect``, ``--zenoh-config`` replaces
``config_file``, ``--key-prefix`` replaces ``key_prefix``).

Multicast scouting is always off: the config starts as every Armada session's does
(:func:`armada.runtime.session.base_config`) and is opened by the same retrying loop
(:func:`armada.runtime.session.open_retrying`). With neither ``--connect`` nor
``--zenoh-config`` the tools connect to ``DEFAULT_CONNECT``; with a file and no
``--connect`` they use the file's endpoints. Building a parser never imports Zenoh.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from armada.runtime.endpoints import zenoh_error_text
from armada.runtime.errors import ClientConfigError, ClientError, RouterUnreachableError

if TYPE_CHECKING:
    import zenoh

DEFAULT_CONNECT: Final = "tcp/127.0.0.1:7447"
#: How long a tool retries opening its session while the router is not up (a client's
#: ``zenoh.open`` fails at once when nothing listens at its endpoints).
OPEN_TIMEOUT_S: Final = 10.0
#: Pause between two attempts to open the session.
OPEN_RETRY_S: Final = 0.2
#: Characters a key prefix must not hold: Zenoh wildcards and its special characters (the
#: rule of the gateway's and the fleet service's ``[zenoh] key_prefix``).
_KEY_EXPR_SPECIAL: Final = frozenset("*$?#")
PREFIX_DEPRECATED: Final = "--prefix is deprecated and will go; use --key-prefix (same value)"


@dataclass(frozen=True, slots=True)
class ClientOptions:
    """What :func:`add_arguments` parsed: where to connect, with which config, which prefix."""

    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    key_prefix: str | None = ""

    @classmethod
    def of(cls, args: argparse.Namespace) -> ClientOptions:
        return cls(tuple(args.connect), args.zenoh_config, args.key_prefix)

    @property
    def prefix(self) -> str:
        """The key prefix, '' when none was given."""
        return self.key_prefix or ""

    def where(self) -> str:
        """Where a client of these options connects, for messages."""
        return endpoints_text(self.connect, self.config_file)


def check_key_prefix(text: str) -> str:
    """``--key-prefix``: empty, or ``/``-separated key chunks without wildcards."""
    if text and (text.startswith("/") or text.endswith("/") or "//" in text):
        raise argparse.ArgumentTypeError(f"{text!r}: no leading, trailing or doubled '/'")
    if set(text) & _KEY_EXPR_SPECIAL:
        raise argparse.ArgumentTypeError(f"{text!r}: '*', '$', '?' and '#' are not allowed")
    return text


class _DeprecatedPrefix(argparse.Action):
    """``--prefix P``: stores P as ``--key-prefix`` would, and says it is deprecated."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        print(f"{parser.prog}: {PREFIX_DEPRECATED}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_arguments(
    parser: argparse.ArgumentParser,
    *,
    what: str = "the deployment",
    prefix_default: str | None = "",
    prefix_help: str = "the deployment's [zenoh] key_prefix (default: none)",
) -> None:
    """The client options every tool on the bus takes (see the module's docstring)."""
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
    parser.add_argument(
        "--key-prefix",
        type=check_key_prefix,
        default=prefix_default,
        metavar="P",
        help=prefix_help,
    )
    parser.add_argument(
        "--prefix",
        dest="key_prefix",
        type=check_key_prefix,
        action=_DeprecatedPrefix,
        metavar="P",
        help="deprecated spelling of --key-prefix",
    )


#: The [zenoh] key each service option sets, and the option's spelling.
_SERVICE_OPTIONS: Final = {
    "connect": "--connect",
    "config_file": "--zenoh-config",
    "key_prefix": "--key-prefix",
}


def add_service_arguments(parser: argparse.ArgumentParser) -> None:
    """``armada gateway`` / ``armada fleet``: the client options, over the config's [zenoh]."""
    group = parser.add_argument_group(
        "Zenoh options",
        "set over the config file's [zenoh] table: the command line wins (each option "
        "replaces that key; the rest of the table stays)",
    )
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (a router, or a peer), repeatable; replaces "
        "[zenoh] connect",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="Zenoh JSON5 config of this service (e.g. an `armada certs init` role file, "
        "relative to the working directory); replaces [zenoh] config_file",
    )
    group.add_argument(
        "--key-prefix",
        type=check_key_prefix,
        metavar="P",
        help="the deployment's key prefix; replaces [zenoh] key_prefix",
    )


@dataclass(frozen=True, slots=True)
class ServiceClientOptions:
    """What :func:`add_service_arguments` parsed; ``None`` / empty: not given, the config's."""

    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    key_prefix: str | None = None

    @classmethod
    def of(cls, args: argparse.Namespace) -> ServiceClientOptions:
        """The options in ``args`` (none when the parser had no service options)."""
        return cls(
            tuple(getattr(args, "connect", None) or ()),
            getattr(args, "zenoh_config", None),
            getattr(args, "key_prefix", None),
        )

    def zenoh_table(self) -> dict[str, Any]:
        """The [zenoh] keys given on the command line (a file relative to the working
        directory, made absolute: the config's own paths are relative to its directory)."""
        table: dict[str, Any] = {}
        if self.connect:
            table["connect"] = list(self.connect)
        if self.config_file is not None:
            table["config_file"] = str(self.config_file.absolute())
        if self.key_prefix is not None:
            table["key_prefix"] = self.key_prefix
        return table

    def over(self, data: Mapping[str, Any]) -> dict[str, Any]:
        """A config file's tables with the given options over its [zenoh] table."""
        table = self.zenoh_table()
        zenoh_table = data.get("zenoh", {})
        if not table or not isinstance(zenoh_table, Mapping):
            return dict(data)  # not a table: its validation says so
        return {**data, "zenoh": {**zenoh_table, **table}}

    def source(self, path: Path) -> str:
        """The config's name in error messages, with the options that went over it."""
        given = [_SERVICE_OPTIONS[key] for key in self.zenoh_table()]
        return f"{path} with {', '.join(given)} from the command line" if given else str(path)


def client_config(connect: Sequence[str], config_file: Path | None = None) -> zenoh.Config:
    """A client config: the file (if any), mode client, no multicast, the endpoints."""
    from armada.runtime.session import base_config  # noqa: PLC0415 - imports Zenoh

    conf = base_config(config_file, "client")
    if connect or config_file is None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect) or [DEFAULT_CONNECT]))
    return conf


def endpoints_text(connect: Sequence[str], config_file: Path | None = None) -> str:
    """Where a client of these options connects, for messages."""
    if connect:
        return ", ".join(connect)
    return f"the endpoints of {config_file}" if config_file else DEFAULT_CONNECT


def open_session(options: ClientOptions, *, timeout_s: float = OPEN_TIMEOUT_S) -> zenoh.Session:
    """The tool's client session, retried for ``timeout_s`` while the router is not up.

    A config that cannot work (a bad endpoint, a file that does not parse or whose
    certificates are missing) fails at once, as :class:`ClientConfigError`; nothing at
    the endpoints, or a handshake refused, until the timeout, as
    :class:`RouterUnreachableError`.
    """
    import zenoh  # noqa: PLC0415

    from armada.runtime.session import open_retrying  # noqa: PLC0415

    try:
        conf = client_config(options.connect, options.config_file)
    except zenoh.ZError as exc:
        what = f"--zenoh-config {options.config_file}" if options.config_file else "--connect"
        raise ClientConfigError(f"cannot use {what}: {_error_text(exc)}") from exc
    try:
        return open_retrying(
            lambda: conf,
            retry=True,
            deadline=time.monotonic() + timeout_s,
            retry_initial_s=OPEN_RETRY_S,
            retry_max_s=OPEN_RETRY_S,
        )
    except zenoh.ZError as exc:
        raise RouterUnreachableError(
            f"no Zenoh router reachable at {options.where()}: {_error_text(exc)}"
        ) from exc


def _error_text(exc: BaseException) -> str:
    return zenoh_error_text(exc)


__all__ = [
    "DEFAULT_CONNECT",
    "ClientConfigError",
    "ClientError",
    "ClientOptions",
    "RouterUnreachableError",
    "ServiceClientOptions",
    "add_arguments",
    "add_service_arguments",
    "check_key_prefix",
    "client_config",
    "endpoints_text",
    "open_session",
]
