"""``armada certs``: a site CA, one certificate per role, and a ready Zenoh config per role.

    armada certs init DIR [--listen tls/HOST:PORT] [--days N] [--key-prefix P] [--san NAME]
                          [--metrics-host NAME] [--new-ca]

writes, into ``DIR`` (created 0700 when missing)::

    ca.pem  ca.key                  the site CA (10 years); its key signs every certificate
    <role>.pem  <role>.key          per role: router, gateway, fleet, operator, reader
    <role>.json5                    the role's Zenoh config (absolute paths to the files above)
    metrics.pem  prometheus.pem     with --metrics-host: HTTPS for the metrics endpoints, the
    web-config.yml                  scraper's client certificate, and their web config

The role is the certificate's common name: the router's access control matches its
subjects on it. Keys are ECDSA P-256, PEM (PKCS#8), written 0600. The router's
certificate carries the listen host as its subject alternative name (an IP address or a
DNS name, plus ``--san`` extras), so clients verify the name they connect to.

Run again on the same ``DIR``, ``init`` keeps the site CA and issues fresh certificates
and configs for every role (rolling the leaf certificates; nothing a component trusts
changes); ``--new-ca`` replaces the CA too. ``router.json5`` is for
``armada router --config``; the others are the ``[zenoh] config_file`` of a gateway
(``gateway.json5``), a fleet service (``fleet.json5``) or a user program. Every file
has multicast scouting off, speaks only ``tls``, and authenticates both ends (mTLS).

The roles' access control and Zenoh configs are ``armada.tools.site_zenoh``; the CA and the
certificates, ``armada.tools.site_ca``.

``armada certs hash-password`` prints the bcrypt hash of a password read from standard
input, for ``basic_auth_users`` in a metrics web config (``armada.runtime.webconfig``).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import getpass
import ipaddress
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Final

from armada.tools.errors import CertsError
from armada.tools.site_ca import (  # the CA and its certificates; importable from here as before
    CA_DAYS,
    SiteCA,
    cert_pem,
    general_name,
    key_pem,
    looks_like_dns_name,
)
from armada.tools.site_zenoh import (  # the site's Zenoh side; importable from here as before
    DEFAULT_LISTEN,
    ROLES,
    Role,
    RoleFiles,
    access_control,
    client_config,
    render_json5,
    router_config,
    site_configs,
)

__all__ = [
    "BCRYPT_COST",
    "CA_DAYS",
    "DEFAULT_DAYS",
    "DEFAULT_LISTEN",
    "MAX_PASSWORD_BYTES",
    "ROLES",
    "Role",
    "RoleFiles",
    "SiteCA",
    "SiteReport",
    "access_control",
    "add_arguments",
    "cert_pem",
    "client_config",
    "hash_password",
    "init_site",
    "key_pem",
    "parse_listen",
    "render_json5",
    "router_config",
    "run",
    "site_configs",
    "write_file",
]

if TYPE_CHECKING:
    pass

DEFAULT_DAYS: Final = 365
#: ``--days`` range: a certificate valid for less than a day is a mistake, 10 years the CA's.
DAYS_RANGE: Final = (1, CA_DAYS)
EXIT_FAILED: Final = 1
EXIT_USAGE: Final = 2
#: bcrypt cost of ``hash-password`` (exporter-toolkit's examples use 10 as well).
BCRYPT_COST: Final = 10
#: bcrypt uses the first 72 bytes of a password; longer ones are refused, not cut.
MAX_PASSWORD_BYTES: Final = 72


# --- endpoints and names ------------------------------------------------------------------


def parse_listen(endpoint: str) -> tuple[str, int]:
    """``tls/HOST:PORT`` -> (host, port); the host an IP address (IPv6 in brackets) or name."""
    proto, slash, address = endpoint.partition("/")
    if proto != "tls" or not slash:
        raise CertsError(f"--listen {endpoint!r}: expected tls/HOST:PORT, e.g. {DEFAULT_LISTEN}")
    host, colon, port_text = address.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not colon or not host or not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise CertsError(f"--listen {endpoint!r}: expected tls/HOST:PORT with a port 1..65535")
    try:
        if ipaddress.ip_address(host).is_unspecified:
            raise CertsError(
                f"--listen {endpoint!r}: clients cannot connect to {host}; name the address "
                "they connect to (the router listens there, and its certificate names it)"
            )
    except ValueError:
        if not looks_like_dns_name(host):
            raise CertsError(
                f"--listen {endpoint!r}: {host!r} is not an IP address or name"
            ) from None
    return host, int(port_text)


def _check_prefix(prefix: str) -> None:
    """A key prefix as the gateway's ``[zenoh] key_prefix`` takes it (no wildcards)."""
    chunks = prefix.split("/")
    if prefix and (set(prefix) & set("*$?#") or "" in chunks):
        raise CertsError(f"--key-prefix {prefix!r}: chunks without wildcards, like site-a/hall-2")


# --- writing the site directory ------------------------------------------------------------


def write_file(path: Path, data: bytes, *, mode: int) -> None:
    """Replace ``path`` atomically with ``data``, created with ``mode`` (never wider first)."""
    temporary = path.with_name(f".{path.name}.tmp")
    with contextlib.suppress(FileNotFoundError):
        temporary.unlink()
    fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.fchmod(fd, mode)  # the umask may have narrowed it; never widens a key beyond 0600
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    temporary.replace(path)


@dataclass(frozen=True, slots=True)
class SiteReport:
    """What ``init_site`` did: whether it made a new CA, and the files it wrote."""

    new_ca: bool
    written: tuple[Path, ...]


def init_site(
    directory: Path,
    *,
    listen: str = DEFAULT_LISTEN,
    days: int = DEFAULT_DAYS,
    prefix: str = "",
    extra_names: Sequence[str] = (),
    metrics_hosts: Sequence[str] = (),
    new_ca: bool = False,
    now: Callable[[], datetime.datetime] | None = None,
) -> SiteReport:
    """Make (or renew) a site in ``directory``: CA, every role's key, certificate, config."""
    if not DAYS_RANGE[0] <= days <= DAYS_RANGE[1]:
        raise CertsError(f"--days {days}: must be {DAYS_RANGE[0]}..{DAYS_RANGE[1]}")
    host, _ = parse_listen(listen)
    names = [host, *extra_names]
    for name in (*names, *metrics_hosts):
        general_name(name)  # refuse a bad --san or --metrics-host before anything is written
    _check_prefix(prefix)
    moment = (now or _utc_now)()
    directory = directory.absolute()
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise CertsError(f"cannot create {directory}: {exc.strerror or exc}") from exc
    ca_cert, ca_key = directory / "ca.pem", directory / "ca.key"
    written: list[Path] = []
    reuse = not new_ca and ca_cert.exists() and ca_key.exists()
    try:
        if reuse:
            ca = SiteCA.load(ca_cert, ca_key)
        else:
            ca = SiteCA.create(now=moment)
            write_file(ca_key, key_pem(ca.key), mode=0o600)
            write_file(ca_cert, cert_pem(ca.cert), mode=0o644)
            written += [ca_key, ca_cert]
        header = (
            f"Made by `armada certs init` on {moment:%Y-%m-%d %H:%M} UTC; the router: {listen}.\n"
            "Multicast scouting off, tls only, mutual authentication by the site CA."
        )
        configs = site_configs(directory, listen=listen, prefix=prefix)
        for role in ROLES:
            files = RoleFiles.of(directory, role)
            is_router = role == "router"
            key, cert = ca.issue(
                role,
                now=moment,
                days=days,
                names=names if is_router else (),
                server=is_router,
                client=True,  # a router connecting to another router is its client
            )
            write_file(files.key, key_pem(key), mode=0o600)
            write_file(files.cert, cert_pem(cert), mode=0o644)
            text = render_json5(configs[role], header=header)
            write_file(files.config, text.encode(), mode=0o644)
            written += [files.key, files.cert, files.config]
        if metrics_hosts:
            written += _write_metrics_tls(directory, ca, moment, days, metrics_hosts)
    except OSError as exc:
        raise CertsError(f"cannot write into {directory}: {exc.strerror or exc}") from exc
    return SiteReport(new_ca=not reuse, written=tuple(written))


#: The web config ``--metrics-host`` writes (the exporter-toolkit format, armada.runtime.webconfig).
WEB_CONFIG_TEMPLATE: Final = """\
# Made by `armada certs init`: the metrics endpoint serves HTTPS with metrics.pem
# (for {names}) and accepts only clients with a certificate of this site's CA
# (prometheus.pem). `[metrics] web_config` of the gateway and the fleet service.
# Add a password: basic_auth_users: {{prometheus: <armada certs hash-password>}}
tls_server_config:
  cert_file: metrics.pem
  key_file: metrics.key
  client_auth_type: RequireAndVerifyClientCert
  client_ca_file: ca.pem
"""


def _write_metrics_tls(
    directory: Path, ca: SiteCA, now: datetime.datetime, days: int, hosts: Sequence[str]
) -> list[Path]:
    """metrics.pem/.key (a server certificate for ``hosts``), prometheus.pem/.key (its
    client certificate) and web-config.yml."""
    written: list[Path] = []
    for name, server in (("metrics", True), ("prometheus", False)):
        key, cert = ca.issue(
            name,
            now=now,
            days=days,
            names=hosts if server else (),
            server=server,
            client=not server,
        )
        files = RoleFiles.of(directory, name)
        write_file(files.key, key_pem(key), mode=0o600)
        write_file(files.cert, cert_pem(cert), mode=0o644)
        written += [files.key, files.cert]
    web = directory / "web-config.yml"
    write_file(web, WEB_CONFIG_TEMPLATE.format(names=", ".join(hosts)).encode(), mode=0o644)
    return [*written, web]


def _utc_now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


# --- passwords for the metrics web config ------------------------------------------------------


def hash_password(password: bytes, *, cost: int = BCRYPT_COST) -> str:
    """The bcrypt hash of ``password`` for ``basic_auth_users``."""
    import bcrypt  # noqa: PLC0415

    if not password:
        raise CertsError("the password is empty")
    if len(password) > MAX_PASSWORD_BYTES:
        raise CertsError(
            f"the password is over {MAX_PASSWORD_BYTES} bytes (bcrypt ignores the rest)"
        )
    hashed: bytes = bcrypt.hashpw(password, bcrypt.gensalt(cost))
    return hashed.decode("ascii")


# --- the command line ----------------------------------------------------------------------


def _days(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of days") from None
    if not DAYS_RANGE[0] <= value <= DAYS_RANGE[1]:
        raise argparse.ArgumentTypeError(f"{value}: must be {DAYS_RANGE[0]}..{DAYS_RANGE[1]}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="certs_action", metavar="ACTION", required=True)
    init = actions.add_parser(
        "init",
        help="make a site CA, a certificate and a Zenoh config per role (renews them when "
        "DIR has a CA)",
        description="Make a site CA (or keep DIR's), a key and certificate per role "
        f"({', '.join(ROLES)}; the role is the common name) and a Zenoh config per role, "
        "DIR/<role>.json5: the router listens on --listen with mutual TLS and the access "
        "control; the other roles connect to it.",
    )
    init.add_argument("directory", type=Path, metavar="DIR", help="the site directory")
    init.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        metavar="tls/HOST:PORT",
        help="where the router listens and clients connect; HOST is the router "
        "certificate's name (default: %(default)s)",
    )
    init.add_argument(
        "--days",
        type=_days,
        default=DEFAULT_DAYS,
        metavar="N",
        help=f"validity of the role certificates in days (default: %(default)s; the CA: {CA_DAYS})",
    )
    init.add_argument(
        "--key-prefix",
        default="",
        metavar="P",
        help="the [zenoh] key_prefix of the site's gateways and fleet service (default: none)",
    )
    init.add_argument(
        "--san",
        action="append",
        default=[],
        metavar="NAME",
        help="another IP address or DNS name of the router, repeatable",
    )
    init.add_argument(
        "--metrics-host",
        action="append",
        default=[],
        metavar="NAME",
        help="also make metrics.pem (HTTPS for this IP or DNS name, repeatable), "
        "prometheus.pem (the scraper's client certificate) and web-config.yml",
    )
    init.add_argument(
        "--new-ca",
        action="store_true",
        help="replace DIR's CA too (every component must then get the new files)",
    )
    actions.add_parser(
        "hash-password",
        help="print the bcrypt hash of a password read from standard input",
        description="Print the bcrypt hash (cost 10) of the password on standard input (one "
        "line; the newline is not part of it), for basic_auth_users in a metrics web config.",
    )


def _read_password() -> bytes:
    """One line of standard input, or a prompt without echo on a terminal."""
    if sys.stdin.isatty():
        return getpass.getpass("password: ").encode()
    return sys.stdin.buffer.readline().rstrip(b"\r\n")


def run(args: argparse.Namespace) -> int:
    try:
        if args.certs_action == "hash-password":
            print(hash_password(_read_password()))
            return 0
        report = init_site(
            args.directory,
            listen=args.listen,
            days=args.days,
            prefix=args.key_prefix,
            extra_names=args.san,
            metrics_hosts=args.metrics_host,
            new_ca=args.new_ca,
        )
    except CertsError as exc:
        print(f"armada certs: {exc}", file=sys.stderr)
        return EXIT_USAGE
    directory = args.directory.absolute()
    ca = "a new site CA" if report.new_ca else "the site CA already there"
    print(f"armada certs: {directory}: {ca}, {len(ROLES)} roles, router on {args.listen}")
    for role in ROLES:
        print(f"  {role:<9} {directory / role}.json5")
    return 0
