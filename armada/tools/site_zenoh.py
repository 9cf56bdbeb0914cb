"""The Zenoh side of a secured site (``armada certs init``): the roles, what each may send
into the bus and see of it (the router's access control), and each role's Zenoh config:
mTLS only, multicast scouting off, absolute paths to the role's files. No cryptography:
``armada.tools.certs`` makes the CA and the certificates these configs point to.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal, get_args

from armada.contract import keys

Role = Literal["router", "gateway", "fleet", "operator", "reader"]
ROLES: Final[tuple[Role, ...]] = get_args(Role)
#: Where the router listens (and every client connects) unless ``--listen`` says otherwise.
DEFAULT_LISTEN: Final = "tls/127.0.0.1:7447"


# --- key expressions each role may use -------------------------------------------------------


def access_control(prefix: str = "") -> dict[str, Any]:
    """The router's ``access_control``: what each role's identity may send into the bus.

    Everything is denied unless a rule allows it. Ingress rules (what a client may send
    to the router) carry the policy: gateways put, hold liveliness tokens and answer
    queries on ``arm/**``; the fleet identity does the same on ``fleet/**``; readers,
    operators and the fleet service subscribe and query; only operators query
    ``fleet/ack`` and ``fleet/forget``. Egress (what the router hands to a client) is open on
    the readable keys to every identity of the site CA, since it only forwards what an
    ingress rule let in; ``fleet/ack`` and ``fleet/forget`` are shown only to the fleet
    service and operators, so a reader's ``armada ack`` or ``armada forget`` finds no service
    instead of waiting for an answer that never comes. ``fleet/incident`` (an alarm's
    incident file) is readable: readers and operators query it; a gateway does not. The
    fleet services' presence tokens (``fleet/service/**``, one service per fleet id) are
    seen only by the fleet identity.
    ``@adv`` chunks are the zenoh-ext advanced publishers' caches, heartbeats and
    detection tokens (the fleet's alarm events, the gateway's event keys); wildcards do
    not match ``@`` chunks, so they are named.
    """
    alarms = keys.fleet_alarms_key(prefix)
    arm = [keys.all_arms_selector(prefix), f"{keys.all_arms_selector(prefix)}/@adv/**"]
    fleet = keys.fleet_selector(prefix)
    fleet_out = [fleet, f"{fleet}/@adv/**"]
    presence = [keys.fleet_service_selector(prefix)]
    readable = [
        *arm,
        alarms,
        f"{alarms}/**",
        f"{alarms}/**/@adv/**",
        keys.fleet_arms_key(prefix),
        keys.fleet_incident_key(prefix),  # incident files: operators and readers fetch them
    ]
    operator_only = [keys.fleet_ack_key(prefix), keys.fleet_forget_key(prefix)]
    publish: list[str] = ["put", "delete", "liveliness_token", "declare_queryable", "reply"]
    read: list[str] = [
        "declare_subscriber",
        "query",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ]
    everything = [*publish, *read]
    rules = [
        _rule("gateway-publishes-arms", "ingress", publish, arm),
        _rule("fleet-publishes-alarms", "ingress", publish, fleet_out),
        _rule("read-arms-and-alarms", "ingress", read, readable),
        _rule("fleet-sees-fleet", "ingress", read, presence),
        _rule("acknowledge-alarms", "ingress", ["query"], operator_only),
        _rule("deliver-readable", "egress", everything, readable),
        _rule("deliver-acknowledgements", "egress", everything, operator_only),
        _rule("deliver-fleet-presence", "egress", everything, presence),
    ]
    subjects = [{"id": role, "cert_common_names": [role]} for role in ROLES if role != "router"]
    policies = [
        {"id": "gateway", "rules": ["gateway-publishes-arms"], "subjects": ["gateway"]},
        {
            "id": "fleet",
            "rules": ["fleet-publishes-alarms", "read-arms-and-alarms", "fleet-sees-fleet"],
            "subjects": ["fleet"],
        },
        {
            "id": "operator",
            "rules": ["read-arms-and-alarms", "acknowledge-alarms"],
            "subjects": ["operator"],
        },
        {"id": "reader", "rules": ["read-arms-and-alarms"], "subjects": ["reader"]},
        {
            "id": "site",
            "rules": ["deliver-readable"],
            "subjects": ["gateway", "fleet", "operator", "reader"],
        },
        {"id": "ack", "rules": ["deliver-acknowledgements"], "subjects": ["fleet", "operator"]},
        {"id": "presence", "rules": ["deliver-fleet-presence"], "subjects": ["fleet"]},
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _rule(
    rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]
) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(key_exprs),
    }


# --- the Zenoh configs --------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RoleFiles:
    """Where one role's certificate, key and Zenoh config are written."""

    cert: Path
    key: Path
    config: Path

    @classmethod
    def of(cls, directory: Path, role: str) -> RoleFiles:
        return cls(
            directory / f"{role}.pem", directory / f"{role}.key", directory / f"{role}.json5"
        )


def router_config(*, ca: Path, files: RoleFiles, endpoint: str, prefix: str = "") -> dict[str, Any]:
    """The router: listens on ``endpoint`` with mTLS only, and carries the access control."""
    return {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(ca),
                    "listen_private_key": str(files.key),
                    "listen_certificate": str(files.cert),
                    "enable_mtls": True,
                    "close_link_on_expiration": True,
                },
            }
        },
        "access_control": access_control(prefix),
    }


def client_config(*, ca: Path, files: RoleFiles, endpoint: str) -> dict[str, Any]:
    """A client of the router at ``endpoint``, authenticated by its own certificate."""
    return {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(ca),
                    "connect_private_key": str(files.key),
                    "connect_certificate": str(files.cert),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                    "close_link_on_expiration": True,
                },
            }
        },
    }


def site_configs(directory: Path, *, listen: str, prefix: str = "") -> dict[Role, dict[str, Any]]:
    """Every role's Zenoh config for a site whose files are in ``directory``."""
    ca = directory / "ca.pem"
    configs: dict[Role, dict[str, Any]] = {}
    for role in ROLES:
        files = RoleFiles.of(directory, role)
        if role == "router":
            configs[role] = router_config(ca=ca, files=files, endpoint=listen, prefix=prefix)
        else:
            configs[role] = client_config(ca=ca, files=files, endpoint=listen)
    return configs


def render_json5(config: dict[str, Any], *, header: str) -> str:
    """A config as JSON5 text (JSON with a comment on top)."""
    comment = "".join(f"// {line}\n" for line in header.splitlines())
    return comment + json.dumps(config, indent=2) + "\n"
