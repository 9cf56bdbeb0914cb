"""Opening the gateway's Zenoh session from its configuration."""

from __future__ import annotations

import json
import logging
import time

import zenoh

from gateway.config import ZenohConfig
from gateway.errors import GatewayError

_logger = logging.getLogger(__name__)


class ZenohSessionError(GatewayError):
    """The Zenoh session could not be opened."""


def build_zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """The session config: the optional file, then our keys over it.

    Multicast scouting is always off: peers are connected by explicit endpoints.
    """
    conf = zenoh.Config.from_file(str(cfg.config_file)) if cfg.config_file else zenoh.Config()
    if cfg.config_file and conf.get_json("scouting/multicast/enabled") == "true":
        _logger.warning(
            "%s enables multicast scouting; Armada turns it off and connects by endpoints",
            cfg.config_file,
        )
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    return conf


def open_session(cfg: ZenohConfig, *, attempts: int = 30, delay_s: float = 0.5) -> zenoh.Session:
    """Open the session; a client retries while its router is not up yet."""
    last: Exception | None = None
    for attempt in range(1, attempts + 1):
        try:
            return zenoh.open(build_zenoh_config(cfg))
        except zenoh.ZError as exc:
            last = exc
            if cfg.mode != "client":
                break
            _logger.info("zenoh router not reachable yet (attempt %d): %s", attempt, exc)
            time.sleep(delay_s)
    raise ZenohSessionError(f"cannot open the Zenoh session: {last}") from last
