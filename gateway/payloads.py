"""The JSON bodies published on Zenoh, built from a decoded ``ArmState``.

Every payload starts with ``arm`` (id), ``ts`` (gateway receive time, Unix seconds) and
``seq`` (per-arm datagram counter); field names carry their unit.
"""

from __future__ import annotations

from typing import Any

from armada.protocol import ArmState
from armada.protocol.codes import ActiveError
from armada.protocol.decode import (
    AlohaReading,
    ExpandReading,
    ForceReading,
    HandReading,
    JointsReading,
    LiftReading,
    PoseReading,
)
from gateway.monitor import ArmMonitor

Body = dict[str, Any]


def joints_body(joints: JointsReading) -> Body:
    body: Body = {
        "position_deg": joints.position_deg,
        "current_ma": joints.current_ma,
        "voltage_v": joints.voltage_v,
        "temperature_c": joints.temperature_c,
        "enabled": joints.enabled,
        "error_code": joints.error_code,
    }
    if joints.speed_rpm is not None:
        body["speed_rpm"] = joints.speed_rpm
        body["speed_raw"] = joints.speed_raw
    return body


def pose_body(pose: PoseReading) -> Body:
    return {
        "position_m": pose.position_m,
        "euler_rad": pose.euler_rad,
        "quat_wxyz": pose.quat_wxyz,
    }


def force_body(force: ForceReading) -> Body:
    return {
        "sensor": force.sensor,
        "force": {"force_n": force.force_n, "torque_nm": force.torque_nm},
        "external_force": {
            "force_n": force.external_force_n,
            "torque_nm": force.external_torque_nm,
        },
        "frame": force.frame_name,
    }


def error_entry(error: ActiveError) -> Body:
    entry: Body = {"source": error.source, "code": error.code, "hex": error.hex, "text": error.text}
    if error.joint is not None:
        entry["joint"] = error.joint
    return entry


def errors_body(state: ArmState) -> Body:
    errors = state.errors
    return {"ok": not errors, "errors": [error_entry(e) for e in errors]}


def lift_body(lift: LiftReading) -> Body:
    return {
        "height_m": lift.height_m,
        "position_deg": lift.position_deg,
        "current_ma": lift.current_ma,
        "error_code": lift.error_code,
        "enabled": lift.enabled,
    }


def expand_body(expand: ExpandReading) -> Body:
    return {
        "position_deg": expand.position_deg,
        "current_ma": expand.current_ma,
        "error_code": expand.error_code,
        "enabled": expand.enabled,
        "mode": expand.mode_name,
        "mode_code": expand.mode,
        "joint_id": expand.joint_id,
    }


def hand_body(hand: HandReading) -> Body:
    return {
        "position": hand.position,
        "angle": hand.angle,
        "force_mn": hand.force_mn,
        "state": hand.state,
        "error": hand.error,
    }


def aloha_body(aloha: AlohaReading) -> Body:
    return {"io1": aloha.io1, "io2": aloha.io2}


def plus_body(state: ArmState) -> Body | None:
    if state.plus_state is None and state.plus_base is None:
        return None
    return {"state": state.plus_state, "base": state.plus_base}


def link_body(monitor: ArmMonitor) -> Body:
    counters = monitor.counters
    return {
        "push_state": monitor.push_state,
        "controller_connected": monitor.controller_connected,
        "push_target": monitor.info.push_target,
        "last_datagram_ts": monitor.last_datagram_ts or None,
        "rate_hz": round(monitor.rate_hz, 2),
        "datagrams": counters.datagrams,
        "decode_errors": sum(counters.decode_errors.values()),
        "decode_errors_by_reason": {k: v for k, v in counters.decode_errors.items() if v},
        "rejected": counters.rejected,
        "reassertions": sum(counters.reassertions.values()),
        "reassertions_by_reason": {k: v for k, v in counters.reassertions.items() if v},
        "takeovers": counters.takeovers,
    }


def optional_sections(state: ArmState) -> list[tuple[str, Body]]:
    """The sections present in this datagram beyond joints/pose: (key chunk, body)."""
    found: list[tuple[str, Body]] = []
    raw = state.raw
    # The key tests spare absent sections the lazy property's call on every datagram.
    if "lift_state" in raw and (lift := state.lift) is not None:
        found.append(("lift", lift_body(lift)))
    if "expand_state" in raw and (expand := state.expand) is not None:
        found.append(("expand", expand_body(expand)))
    if "hand" in raw and (hand := state.hand) is not None:
        found.append(("hand", hand_body(hand)))
    if "aloha_state" in raw and (aloha := state.aloha) is not None:
        found.append(("aloha", aloha_body(aloha)))
    if (plus := plus_body(state)) is not None:
        found.append(("plus", plus))
    return found
