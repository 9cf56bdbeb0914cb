"""Gateway configuration: a TOML file validated into frozen pydantic models.

Shape of the file (every section but ``[[arms]]`` is optional; all keys are documented in
``config/gateway.example.toml``)::

    [gateway]   id, check_interval, connect_timeout, reply_timeout, workers, event_loop
    [zenoh]     mode, connect, listen, key_prefix, express, config_file
    [metrics]   listen = "127.0.0.1:9108", web_config (TLS and basic auth)
    [recording] dir, max_bytes, max_age, max_files (raw datagrams, rotated MCAP files)
    [history]   enabled, seconds, max_bytes_per_arm (recent raw datagrams, in memory)
    [[arms]]    id, host, port, udp_port, source_port, cycle, report_ip, stale_after,
                force_coordinate, custom = {...}, relay = ["ip:port", ...]

Validation is strict: an unknown key, a string where a number belongs, an address that
does not parse or a value out of range is an error, never coerced or ignored. Every
problem pydantic finds is reported at once, each as a dotted key (``arms[1].udp_port``)
and what is wrong with it, in one :class:`~gateway.errors.ConfigError` (the validators
shared with the fleet service are in :mod:`armada.runtime.config`). Checks across
arms (unique ids and controllers; arms that share a UDP port told apart by their
source) run once every field is valid.
"""

from __future__ import annotations

import ipaddress
import logging
import re
import socket
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Self

from pydantic import (
    AfterValidator,
    BeforeValidator,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from armada.contract.protocol.units import PUSH_CYCLE_S
from armada.contract.protocol.wire import PushCustom
from armada.runtime.config import (
    ArmId,
    Host,
    HostPort,
    Section,
    WebConfigFile,
    ZenohConfig,
    invalid,
    is_ip,
    parse_metrics_listen,
    parse_port,
    problems_from,
    read_toml,
    require_str,
    show,
    split_host_port,
)
from armada.runtime.errors import FindingsError, Loc
from gateway import eventloop
from gateway.errors import ConfigError
from gateway.push import PushPolicy

_logger = logging.getLogger(__name__)

#: The ``custom`` switches the controller's ``set_realtime_push`` knows.
CUSTOM_SWITCHES: tuple[str, ...] = tuple(PushCustom.model_fields)
#: Push period of ``cycle = 1`` (the protocol's unit).
CYCLE_PERIOD_S = PUSH_CYCLE_S
#: The push owner's timing defaults are its own; the config's defaults are read from them.
_POLICY = PushPolicy()

# Ranges of every duration (seconds, inclusive), documented in config/gateway.example.toml
# and docs/gateway.md "Limits and defaults". Beyond them a config cannot work: a check
# every nanosecond floods the controller, a timeout of 1e300 s never fires.
#: ``[gateway] check_interval``: re-reading the push target at most 10 times a second.
CHECK_INTERVAL_RANGE_S = (0.1, 3600.0)
#: ``[gateway] connect_timeout`` and ``reply_timeout``.
TIMEOUT_RANGE_S = (0.05, 60.0)
#: ``[[arms]] stale_after``: above 0 (and longer than the push period), at most a minute.
STALE_AFTER_MAX_S = 60.0
#: ``[gateway] workers``: processes the arms are split over (1 = one process, no supervisor).
WORKERS_RANGE = (1, 64)
#: Zenoh transports that listen on a TCP port (the others, udp and quic, on a UDP port).
ZENOH_TCP_PROTOCOLS = frozenset({"tcp", "tls", "ws"})

_GATEWAY_ID = re.compile(r"[A-Za-z0-9_.-]+")


# --- the gateway's own values (the shared validators: armada.runtime.config) -----------


def _check_destination_ip(value: str) -> str:
    try:
        address = ipaddress.ip_address(value)
    except ValueError:
        raise invalid(f"not an IP address: {value!r}") from None
    if address.is_unspecified:
        raise invalid(f"{value} is the unspecified address, not a destination")
    return value


def _check_report_ip(value: str) -> str:
    if value == "auto":
        return value
    if not is_ip(value):
        raise invalid(f'expected "auto" or an IP address, got {value!r}')
    return _check_destination_ip(value)


def _check_gateway_id(value: str) -> str:
    if _GATEWAY_ID.fullmatch(value):
        return value
    raise invalid(f"{value!r} is not a valid gateway id (letters, digits, '_', '.', '-' only)")


def _parse_relay(value: object) -> HostPort:
    text = require_str(value, "127.0.0.1:9000")
    host, port = split_host_port(text)
    _check_destination_ip(host)
    return HostPort(host, parse_port(port, text, lowest=1))


ReportIp = Annotated[str, AfterValidator(_check_report_ip)]
RelayTarget = Annotated[tuple[str, int], BeforeValidator(_parse_relay)]
GatewayId = Annotated[str, AfterValidator(_check_gateway_id)]


# --- models ----------------------------------------------------------------------------


class GatewaySection(Section):
    """``[gateway]``: identity and timing of the gateway itself."""

    id: GatewayId = Field(default_factory=socket.gethostname, validate_default=True)
    #: How often each arm's push target is re-read with ``get_realtime_push``.
    check_interval_s: float = Field(
        default=_POLICY.check_interval_s,
        ge=CHECK_INTERVAL_RANGE_S[0],
        le=CHECK_INTERVAL_RANGE_S[1],
        alias="check_interval",
    )
    connect_timeout_s: float = Field(
        default=_POLICY.connect_timeout_s,
        ge=TIMEOUT_RANGE_S[0],
        le=TIMEOUT_RANGE_S[1],
        alias="connect_timeout",
    )
    reply_timeout_s: float = Field(
        default=_POLICY.reply_timeout_s,
        ge=TIMEOUT_RANGE_S[0],
        le=TIMEOUT_RANGE_S[1],
        alias="reply_timeout",
    )
    #: Worker processes the arms are split over (arms ``i::workers`` each, the arms of a
    #: shared ``udp_port`` in one worker); above 1 the process started becomes their
    #: supervisor (gateway.supervisor).
    workers: int = Field(default=1, ge=WORKERS_RANGE[0], le=WORKERS_RANGE[1])
    #: The event loop of the processes that receive datagrams (gateway.eventloop).
    event_loop: eventloop.EventLoopChoice = "auto"

    @field_validator("event_loop")
    @classmethod
    def _loop_installed(cls, value: eventloop.EventLoopChoice) -> eventloop.EventLoopChoice:
        if value == "uvloop" and not eventloop.uvloop_available():
            raise ValueError(
                'uvloop is not installed here: install it (pip install uvloop), or set "auto"'
                ' (uvloop where it is installed) or "asyncio"'
            )
        return value


class MetricsConfig(Section):
    """``[metrics]``: where the Prometheus exporter listens."""

    listen: Annotated[HostPort, BeforeValidator(parse_metrics_listen)] = HostPort("127.0.0.1", 9108)
    #: An exporter-toolkit web config file (TLS, basic auth); see armada.runtime.webconfig.
    web_config: WebConfigFile = None

    @property
    def listen_host(self) -> str:
        """Host or IP to bind (IPv6 without brackets)."""
        return self.listen.host

    @property
    def listen_port(self) -> int:
        """TCP port to bind; 0 picks a free one."""
        return self.listen.port


class ArmConfig(Section):
    """One ``[[arms]]`` table: a controller whose realtime push the gateway owns."""

    id: ArmId
    host: Host
    port: int = Field(default=8080, ge=1, le=65535)
    #: The gateway's UDP port this controller pushes to. Arms may share one (one socket,
    #: the datagrams told apart by their source: ``host``, and ``source_port`` where
    #: several of them share an address); 0: a free port of the arm's own.
    udp_port: int = Field(default=8089, ge=0, le=65535)
    #: The UDP port the controller sends its push from; unset: any. Needed on each of
    #: the arms that share a ``udp_port`` and a controller address.
    source_port: int | None = Field(default=None, ge=1, le=65535)
    cycle: int = Field(default=1, ge=1, le=100)
    report_ip: ReportIp = "auto"
    stale_after_s: float = Field(default=0.5, gt=0, le=STALE_AFTER_MAX_S, alias="stale_after")
    force_coordinate: int | None = Field(default=None, ge=0, le=2)
    custom: dict[str, bool] = Field(default_factory=dict)
    relay: list[RelayTarget] = Field(default_factory=list)

    @property
    def push_period_s(self) -> float:
        """Time between two datagrams the controller sends."""
        return self.cycle * CYCLE_PERIOD_S

    @field_validator("custom")
    @classmethod
    def _check_custom(cls, value: dict[str, bool]) -> dict[str, bool]:
        known = ", ".join(CUSTOM_SWITCHES)
        findings: list[tuple[Loc, str]] = [
            ((key,), f"unknown key (known: {known})") for key in value if key not in CUSTOM_SWITCHES
        ]
        if value.get("lift_state") and value.get("expand_state"):
            findings.append(
                (("expand_state",), "the controller sends lift_state or expand_state, not both")
            )
        if findings:
            raise FindingsError(findings)
        return value

    @field_validator("relay")
    @classmethod
    def _check_relay_unique(cls, value: list[tuple[str, int]]) -> list[tuple[str, int]]:
        first: dict[tuple[str, int], int] = {}
        findings: list[tuple[Loc, str]] = []
        for index, target in enumerate(value):
            if target in first:
                findings.append(((index,), f"duplicate relay target (also relay[{first[target]}])"))
            first.setdefault(target, index)
        if findings:
            raise FindingsError(findings)
        return value

    @model_validator(mode="after")
    def _stale_after_exceeds_period(self) -> Self:
        if self.stale_after_s <= self.push_period_s:
            raise FindingsError(
                [
                    (
                        ("stale_after",),
                        f"{self.stale_after_s} s is not longer than the push period "
                        f"{self.push_period_s:g} s (cycle {self.cycle})",
                    )
                ]
            )
        return self


#: ``[recording]`` ranges: a file of at least 1 MiB and 1 s (rawlog's floor), at most
#: 100 GB and a week; at most 100000 files kept.
RECORDING_MAX_BYTES_RANGE = (1024 * 1024, 100_000_000_000)
RECORDING_MAX_AGE_RANGE_S = (1.0, 7 * 86400.0)
RECORDING_MAX_FILES = 100_000


class RecordingConfig(Section):
    """``[recording]``: every arm's raw datagrams into rotated MCAP files (off without ``dir``)."""

    #: An existing directory, relative to the config file; unset: no recording.
    dir: Path | None = None
    max_bytes: int = Field(
        default=256_000_000, ge=RECORDING_MAX_BYTES_RANGE[0], le=RECORDING_MAX_BYTES_RANGE[1]
    )
    max_age_s: float = Field(
        default=3600.0,
        ge=RECORDING_MAX_AGE_RANGE_S[0],
        le=RECORDING_MAX_AGE_RANGE_S[1],
        alias="max_age",
    )
    #: The oldest files beyond this many are deleted; unset: none are.
    max_files: int | None = Field(default=None, ge=1, le=RECORDING_MAX_FILES)

    @field_validator("dir", mode="before")
    @classmethod
    def _resolve_dir(cls, value: object, info: ValidationInfo) -> Path | None:
        if not isinstance(value, str | Path):
            raise invalid(f"expected a directory path string, got {show(value)}")
        if value == "":
            return None
        base_dir = (info.context or {}).get("base_dir") or Path.cwd()
        path = (Path(base_dir) / value).absolute()
        if not path.is_dir():
            raise invalid(f"recording directory not found: {str(path)!r}")
        return path


#: ``[history]`` ranges: at least 1 s (one chunk) and at most an hour of history; a bound
#: per arm of 64 KiB to 1 GiB. The default bound holds 30 s at 200 Hz raw (~670 bytes a
#: datagram: 4 MB), so a compressor that falls behind never cuts the 30 s; compressed, the
#: same 30 s take about 0.45 MB (docs/incidents.md).
HISTORY_SECONDS_RANGE_S = (1.0, 3600.0)
HISTORY_MAX_BYTES_RANGE = (64 * 1024, 1024 * 1024 * 1024)


class HistoryConfig(Section):
    """``[history]``: each arm's recent raw datagrams in memory, for ``arm/<id>/history``."""

    enabled: bool = True
    #: The history holds the datagrams received in the last this many seconds of the
    #: arm's stream (the newest datagram's receive time minus ``seconds``).
    seconds: float = Field(
        default=30.0, ge=HISTORY_SECONDS_RANGE_S[0], le=HISTORY_SECONDS_RANGE_S[1]
    )
    #: What one arm's history may hold in memory (bytes, compressed where compressed):
    #: the oldest seconds go first when it would hold more.
    max_bytes_per_arm: int = Field(
        default=4 * 1024 * 1024, ge=HISTORY_MAX_BYTES_RANGE[0], le=HISTORY_MAX_BYTES_RANGE[1]
    )


class GatewayConfig(Section):
    """The whole gateway configuration file."""

    gateway: GatewaySection = Field(default_factory=GatewaySection)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    metrics: MetricsConfig = Field(default_factory=MetricsConfig)
    recording: RecordingConfig = Field(default_factory=RecordingConfig)
    history: HistoryConfig = Field(default_factory=HistoryConfig)
    arms: list[ArmConfig]

    @field_validator("arms")
    @classmethod
    def _at_least_one_arm(cls, value: list[ArmConfig]) -> list[ArmConfig]:
        if not value:
            raise invalid("at least one [[arms]] table is required")
        return value

    @model_validator(mode="after")
    def _arms_distinct(self) -> Self:
        findings = _cross_check_arms(self.arms) + _cross_check_ports(self)
        findings += _cross_check_workers(self)
        if findings:
            raise FindingsError(findings)
        return self

    def arm(self, arm_id: str) -> ArmConfig:
        """The arm with this id; ``KeyError`` if there is none."""
        for arm in self.arms:
            if arm.id == arm_id:
                return arm
        raise KeyError(arm_id)


def _same_host(host: str) -> str:
    """A form of ``host`` equal for every spelling of one address (no name is resolved)."""
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return host.lower().rstrip(".")
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return str(address)


def _overlap(host_a: str, host_b: str) -> bool:
    """Two listen hosts that cannot both bind one port (equal, or one is a wildcard)."""
    a, b = _same_host(host_a), _same_host(host_b)
    return a == b or {a, b} & {"0.0.0.0", "::"} != set()


def _cross_check_arms(arms: Sequence[ArmConfig]) -> list[tuple[Loc, str]]:
    """Unique arm ids and controllers, arms sharing a UDP port told apart by their source,
    no relay into our own port."""
    findings: list[tuple[Loc, str]] = []
    by_id: dict[str, int] = {}
    by_udp_port: dict[int, int] = {}
    by_controller: dict[tuple[str, int], int] = {}
    for index, arm in enumerate(arms):
        controller = (_same_host(arm.host), arm.port)
        if controller in by_controller:
            other = by_controller[controller]
            findings.append(
                (
                    ("arms", index, "host"),
                    f"controller {arm.host}:{arm.port} is already arms[{other}] "
                    f"({arms[other].id!r}); two arms on one controller take its push "
                    "from each other",
                )
            )
        by_controller.setdefault(controller, index)
        if arm.id in by_id:
            findings.append(
                (("arms", index, "id"), f"duplicate arm id {arm.id!r} (also arms[{by_id[arm.id]}])")
            )
        by_id.setdefault(arm.id, index)
        if arm.udp_port:
            by_udp_port.setdefault(arm.udp_port, index)
    findings += _cross_check_sources(arms)
    for index, arm in enumerate(arms):
        for relay_index, (host, port) in enumerate(arm.relay):
            if port in by_udp_port and ipaddress.ip_address(host).is_loopback:
                owner = by_udp_port[port]
                findings.append(
                    (
                        ("arms", index, "relay", relay_index),
                        f"{host}:{port} is the gateway's own UDP port of arms[{owner}] "
                        "(the datagrams would loop)",
                    )
                )
    return findings


def port_groups(arms: Sequence[ArmConfig]) -> list[list[int]]:
    """The indices of ``arms`` by the socket they push to, in config order: the arms of one
    ``udp_port`` together (one shared socket), each arm of ``udp_port = 0`` alone."""
    groups: list[list[int]] = []
    by_port: dict[int, list[int]] = {}
    for index, arm in enumerate(arms):
        if arm.udp_port == 0:
            groups.append([index])
        elif arm.udp_port in by_port:
            by_port[arm.udp_port].append(index)
        else:
            by_port[arm.udp_port] = [index]
            groups.append(by_port[arm.udp_port])
    return groups


def _cross_check_sources(arms: Sequence[ArmConfig]) -> list[tuple[Loc, str]]:
    """Arms that share a ``udp_port`` and a controller address need distinct source ports
    (set on each of them): otherwise no datagram could be told to be one arm's."""
    findings: list[tuple[Loc, str]] = []
    for group in port_groups(arms):
        by_host: dict[str, list[int]] = {}
        for index in group:
            by_host.setdefault(_same_host(arms[index].host), []).append(index)
        for indices in by_host.values():
            if len(indices) < 2:
                continue
            seen: dict[int, int] = {}
            first = indices[0]
            for index in indices:
                arm = arms[index]
                if arm.source_port is None:
                    findings.append(
                        (
                            ("arms", index, "source_port"),
                            f"arms[{index}] ({arm.id!r}) shares UDP port {arm.udp_port} and "
                            f"host {arm.host} with arms[{first if index != first else indices[1]}]:"
                            " set source_port on each (the UDP port its controller sends "
                            "from) to tell their datagrams apart, or give each its own udp_port",
                        )
                    )
                elif arm.source_port in seen:
                    other = seen[arm.source_port]
                    findings.append(
                        (
                            ("arms", index, "source_port"),
                            f"source port {arm.source_port} of {arm.host} on UDP port "
                            f"{arm.udp_port} is already arms[{other}] ({arms[other].id!r})",
                        )
                    )
                else:
                    seen[arm.source_port] = index
    return findings


def _cross_check_ports(config: GatewayConfig) -> list[tuple[Loc, str]]:
    """Listen addresses that would collide at start: metrics vs Zenoh, Zenoh vs arms."""
    findings: list[tuple[Loc, str]] = []
    metrics = config.metrics.listen
    udp_ports = {arm.udp_port: index for index, arm in enumerate(config.arms) if arm.udp_port}
    seen: dict[str, int] = {}
    for index, endpoint in enumerate(config.zenoh.listen):
        where: Loc = ("zenoh", "listen", index)
        if endpoint in seen:
            findings.append((where, f"duplicate endpoint (also zenoh.listen[{seen[endpoint]}])"))
        seen.setdefault(endpoint, index)
        proto, _, address = endpoint.partition("/")
        host, port_text = split_host_port(address)
        port = int(port_text)
        if port == 0:
            continue
        if proto in ZENOH_TCP_PROTOCOLS:
            if port == metrics.port and _overlap(host, metrics.host):
                findings.append((where, f"TCP port {port} is also the [metrics] listen port"))
        elif port in udp_ports:
            arm = udp_ports[port]
            findings.append((where, f"UDP port {port} is also arms[{arm}].udp_port"))
    return findings


def _cross_check_workers(config: GatewayConfig) -> list[tuple[Loc, str]]:
    """``workers``: each worker needs an arm (a port's arms are one worker's); N processes
    cannot listen on one endpoint."""
    workers = config.gateway.workers
    findings: list[tuple[Loc, str]] = []
    groups = len(port_groups(config.arms))
    if workers > groups:
        shared = (
            f" on {groups} UDP port(s) (the arms of a shared port stay in one worker)"
            if groups < len(config.arms)
            else ""
        )
        findings.append(
            (
                ("gateway", "workers"),
                f"{workers} workers for {len(config.arms)} arm(s){shared}: each worker needs "
                "at least one arm",
            )
        )
    if workers > 1 and config.zenoh.listen:
        findings.append(
            (
                ("zenoh", "listen"),
                f"with [gateway] workers = {workers}, {workers} processes cannot listen on "
                "one endpoint: run `armada router --listen <endpoint>` there and set "
                'mode = "client", connect = ["<endpoint>"] (docs/scale-out.md)',
            )
        )
    return findings


# --- entry points ----------------------------------------------------------------------


def load_config(path: Path) -> GatewayConfig:
    """Read and validate a gateway TOML file; relative paths in it are relative to its dir."""
    source = str(path)
    data = read_toml(path, ConfigError)
    config = parse_config(data, source=source, base_dir=path.parent)
    _logger.debug("loaded %s: gateway %s, %d arm(s)", source, config.gateway.id, len(config.arms))
    return config


def parse_config(
    data: Mapping[str, Any], *, source: str = "<config>", base_dir: Path | None = None
) -> GatewayConfig:
    """Validate an already parsed configuration (e.g. a dict in a test).

    ``source`` names it in error messages; ``base_dir`` resolves ``zenoh.config_file``
    (default: the current directory).
    """
    context = {"base_dir": base_dir if base_dir is not None else Path.cwd()}
    try:
        return GatewayConfig.model_validate(dict(data), context=context)
    except ValidationError as exc:
        raise ConfigError(source, problems_from(exc)) from exc
