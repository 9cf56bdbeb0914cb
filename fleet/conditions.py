"""What each alarm kind is about: its condition key, and what its alarm says.

Pure functions of the gateway's payloads and the arm's rules; :mod:`fleet.rules` decides
when a condition is present and when an alarm is raised or cleared. Texts for codes are the
vendor's, as the gateway's error entries carry them (``armada.contract.protocol.codes``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

from armada.contract import payloads
from armada.contract.payloads import AlarmEvent, AlarmKind, ErrorEntry, Severity
from armada.contract.protocol.meanings import meaning
from fleet.config import ArmRules
from fleet.trend import Fit

#: The status the protocol documents as emergency stop (``slow_stop`` is a normal stop).
EMERGENCY_STOP_STATUSES: Final = frozenset({"stop"})
#: Kinds held while their arm is offline: they come from the arm's data. The link kinds
#: are not held: the gateway's ``link`` goes on while the arm is silent, and says why.
HELD_KINDS: Final[frozenset[AlarmKind]] = frozenset(
    {"arm_error", "joint_error", "joint_overtemp", "joint_overtemp_predicted", "emergency_stop"}
)
#: Error entry sources that are arm / system codes (the others are joint bits).
CODE_SOURCES: Final = frozenset({"arm", "system"})

#: (kind, qualifier): one condition of one arm
Key = tuple[AlarmKind, str]


def condition_key(
    kind: AlarmKind,
    *,
    severity: Severity,
    code: int | None,
    joint: int | None,
    detail: Mapping[str, Any] | None,
) -> Key:
    """The condition an alarm is about, from the fields of its event, so that an event
    restored from the journal finds its condition: one per code (``arm_error``), per source,
    joint and bit (``joint_error``), per joint and severity (``joint_overtemp``), per joint
    (``joint_overtemp_predicted``), one per arm for the other kinds."""
    if kind == "arm_error":
        return kind, f"{code}"
    if kind == "joint_error":
        source = (detail or {}).get("source", "joint")
        return kind, f"{source}/{joint or 0}/{code}"
    if kind == "joint_overtemp":
        return kind, f"{joint}/{severity}"
    if kind == "joint_overtemp_predicted":
        return kind, f"{joint}"
    return kind, ""


def event_key(event: AlarmEvent) -> Key:
    return condition_key(
        event.kind, severity=event.severity, code=event.code, joint=event.joint, detail=event.detail
    )


@functools.lru_cache(maxsize=256)  # kinds x MAX_JOINTS x severities: a few dozen keys
def joint_key(kind: AlarmKind, joint: int, severity: Severity = "warning") -> Key:
    return condition_key(kind, severity=severity, code=None, joint=joint, detail=None)


@dataclass(frozen=True, slots=True)
class Spec:
    """What raising an alarm of a kind needs beyond its arm."""

    kind: AlarmKind
    severity: Severity
    text: str
    code: int | None = None
    hex: str | None = None
    joint: int | None = None
    detail: dict[str, Any] | None = None

    @property
    def key(self) -> Key:
        return condition_key(
            self.kind, severity=self.severity, code=self.code, joint=self.joint, detail=self.detail
        )


# --- from errors ------------------------------------------------------------------------


def error_spec(entry: ErrorEntry) -> Spec:
    """``arm_error`` for an arm/system code, ``joint_error`` for a joint, lift or expand bit
    (``joint`` is set for joints only; ``detail.source`` tells lift and expand apart)."""
    kind: AlarmKind = "arm_error" if entry.source in CODE_SOURCES else "joint_error"
    joint = entry.joint if entry.source == "joint" else None
    detail: dict[str, object] = {"source": entry.source}
    means = meaning(entry.source, entry.code)
    if (
        means is not None
    ):  # the vendor's cause, remedy and level (armada/contract/protocol/meanings.py)
        detail.update({"cause": means.cause, "remedy": means.remedy, "vendor_level": means.level})
    return Spec(kind, "critical", entry.text, entry.code, entry.hex, joint, detail)


# --- from status ------------------------------------------------------------------------


def emergency_stop(status: str) -> Spec | None:
    if status not in EMERGENCY_STOP_STATUSES:
        return None
    text = f"emergency stop (status {status!r})"
    return Spec("emergency_stop", "critical", text, detail={"status": status})


# --- from link --------------------------------------------------------------------------


def push_conflict(link: payloads.Link) -> Spec | None:
    if link.push_state != "conflict":
        return None
    text = "another tool keeps taking the realtime push (the gateway is in conflict)"
    detail = {"takeovers": link.takeovers, "push_target": link.push_target}
    return Spec("push_conflict", "warning", text, detail=detail)


def controller_link_down(link: payloads.Link) -> Spec | None:
    """TCP link lost while datagrams still arrive, or up while the push has gone stale."""
    if link.push_state == "streaming" and not link.controller_connected:
        text = "the gateway lost its TCP link to the controller while data still flows"
    elif link.push_state == "stale" and link.controller_connected:
        text = "the gateway's TCP link to the controller is up but no data arrives"
    else:
        return None
    detail = {"controller_connected": link.controller_connected, "push_state": link.push_state}
    return Spec("controller_link_down", "warning", text, detail=detail)


# --- from thermal -----------------------------------------------------------------------


def overtemp(
    joint: int, value_c: float, severity: Severity, threshold_c: float, rules: ArmRules
) -> Spec:
    text = (
        f"joint {joint} at {value_c:.1f} °C, at or above the {severity} threshold "
        f"{threshold_c:g} °C"
    )
    detail = {
        "temperature_c": value_c,
        "threshold_c": threshold_c,
        "clears_below_c": threshold_c - rules.hysteresis_c,
    }
    return Spec("joint_overtemp", severity, text, joint=joint, detail=detail)


def overtemp_predicted(joint: int, fit: Fit, in_s: float, rules: ArmRules, now: float) -> Spec:
    """Says when: ``detail.predicted_at`` (our clock) and ``in_s``, with the fitted rate."""
    crit = rules.overtemp_crit_c
    rate_c_per_min = fit.rate_c_per_s * 60
    text = (
        f"joint {joint} will reach {crit:g} °C in {in_s / 60:.1f} min "
        f"at {rate_c_per_min:+.2f} °C/min (now {_now_c(fit):.1f} °C)"
    )
    detail = {
        "predicted_at": now + in_s,
        "in_s": round(in_s, 1),
        "rate_c_per_min": round(rate_c_per_min, 3),
        "temperature_c": round(_now_c(fit), 2),
        "threshold_c": crit,
        "samples": fit.samples,
        "window_s": rules.predict_window_s,
    }
    return Spec("joint_overtemp_predicted", "warning", text, joint=joint, detail=detail)


def _now_c(fit: Fit) -> float:
    return fit.fitted_c if math.isnan(fit.latest_c) else fit.latest_c


# --- from silence -----------------------------------------------------------------------


def arm_offline(rules: ArmRules, *, silent: bool, last_seen: float | None) -> Spec:
    if silent:
        text = f"no data from the arm for {rules.offline_after_s:g} s"
    else:
        text = "the gateway withdrew the arm's liveliness token (the arm is not streaming)"
    detail = {"reason": "silent" if silent else "token_withdrawn", "last_seen": last_seen}
    return Spec("arm_offline", "critical", text, detail=detail)
