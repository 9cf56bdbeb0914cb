"""An alarm as an Alertmanager alert: its labels (the alert's identity, the same for every
transition of one alarm), its annotations (the text, which may change), the times in RFC
3339 and a batch as JSON. Pure: ``fleet.alertmanager.AlertmanagerNotifier`` delivers them.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from typing import Any, Final, get_args

import orjson

from armada.contract.payloads import AlarmEvent, AlarmKind

#: ``alertname`` of each alarm kind: ``arm_error`` -> ``ArmadaArmError``.
ALERT_NAMES: Final[dict[str, str]] = {
    kind: "Armada" + "".join(part.capitalize() for part in kind.split("_"))
    for kind in get_args(AlarmKind)
}
#: Label on every alert that is held (and inhibited in Alertmanager) while its arm is offline.
HELD_LABEL: Final = "held_while_offline"
#: Bound of every annotation value (characters).
ANNOTATION_MAX_CHARS: Final = 1000


def alert_labels(event: AlarmEvent, fleet_id: str, key_prefix: str = "") -> dict[str, str]:
    """The alert's identity: the same for every transition of one alarm.

    ``key_prefix`` (the service's ``[zenoh] key_prefix``, left out when empty) with ``arm``
    names the arm across sites: the shipped inhibit rules match on both, so one site's
    offline arm does not silence another site's arm of the same id.
    """
    labels = {
        "alertname": ALERT_NAMES[event.kind],
        "arm": event.arm,
        "kind": event.kind,
        "severity": event.severity,
        "fleet": fleet_id,
        "alarm_id": event.id,
    }
    if key_prefix:
        labels["key_prefix"] = key_prefix
    if event.code is not None:
        labels["code"] = str(event.code)
    if event.joint is not None:
        labels["joint"] = str(event.joint)
    if event.kind != "arm_offline":
        labels[HELD_LABEL] = "true"
    return labels


def alert_annotations(event: AlarmEvent, *, held: bool) -> dict[str, str]:
    """Text of the alert; may change between transitions without changing its identity."""
    where = " ".join(
        part
        for part in (
            event.arm,
            f"joint {event.joint}" if event.joint is not None else "",
            event.hex or "",
        )
        if part
    )
    notes = {
        "summary": f"{where}: {event.text}",
        "description": (
            f"{event.kind} ({event.severity}) on arm {event.arm} "
            f"since {iso_time(event.raised_at)}: {event.text}"
        ),
        "text": event.text,
        "alarm_state": event.state,
        "raised_at": iso_time(event.raised_at),
    }
    if event.hex is not None:
        notes["hex"] = event.hex
    if event.acked_at is not None:
        notes["acked_at"] = iso_time(event.acked_at)
        notes["acked_by"] = event.acked_by or ""
    if event.cleared_at is not None:
        notes["cleared_at"] = iso_time(event.cleared_at)
    if event.detail:
        notes["detail"] = orjson.dumps(event.detail, default=str).decode()
        for fact in ("cause", "remedy", "ack_note"):  # the vendor's meaning, the ack's note
            if isinstance(value := event.detail.get(fact), str) and value:
                notes[fact] = value
    if held:
        notes["held"] = "true"
        notes["description"] += " (held: the arm is offline)"
    return {key: value[:ANNOTATION_MAX_CHARS] for key, value in notes.items()}


def iso_time(ts: float) -> str:
    """RFC 3339 in UTC; a time that is not one (NaN, out of range) becomes the epoch."""
    try:
        return datetime.fromtimestamp(ts, UTC).isoformat()
    except (ValueError, OverflowError, OSError):
        return "1970-01-01T00:00:00+00:00"


def encode_alerts(alerts: list[dict[str, Any]]) -> bytes:
    try:
        return orjson.dumps(alerts)
    except orjson.JSONEncodeError:  # a lone surrogate in some text: escape it instead
        return json.dumps(alerts).encode()
