"""Key expressions of the fleet service's queryables that :mod:`armada.keys` does not spell yet.

``<prefix>/fleet/forget`` (``?arm=<id>;by=<name>;reason=<text>``): an operator forgets a
decommissioned arm. Its place is :mod:`armada.keys` beside ``fleet_ack_key``; until it moves
there, the service, the CLI and the tests build it here (``armada.certs`` derives the same
key from ``keys.fleet_selector`` for the router's ACL, and a test holds the two together).
"""

from __future__ import annotations

from typing import Final

from armada import keys

#: The last chunk of the forget queryable's key.
FORGET: Final = "forget"


def fleet_forget_key(prefix: str = "") -> str:
    """Queryable: forget an arm (``?arm=<id>;by=<name>;reason=<text>``)."""
    return f"{keys.fleet_selector(prefix).removesuffix('/**')}/{FORGET}"
