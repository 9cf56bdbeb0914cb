"""Replies to the read-only commands the official SDK sends when it connects.

Each reply is exactly the shape the SDK accepts (protocol README, "What the official
SDK sends when it connects"); the SDK matches it by its ``state`` string, or by
``command`` when there is no such string (``get_DH_data``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from simulator.spec import MAX_ACC_DEG_S2, MAX_SPEED_DEG_S, ArmSpec

_ZERO_POSE = [0, 0, 0, 0, 0, 0]


def _software_info(spec: ArmSpec) -> dict[str, Any]:
    return {"state": "arm_software_info", "Product_version": spec.model}


def _trajectory(spec: ArmSpec) -> dict[str, Any]:
    return {"state": "arm_current_trajectory", "type": "none", "data": [0] * spec.dof}


def _work_frame(spec: ArmSpec) -> dict[str, Any]:
    return {"state": "current_work_frame", "frame_name": "World", "pose": _ZERO_POSE}


def _tool_frame(spec: ArmSpec) -> dict[str, Any]:
    return {
        "state": "current_tool_frame",
        "tool_name": "Arm_Tip",
        "pose": _ZERO_POSE,
        "payload": 0,
        "position": [0, 0, 0],
    }


def _install_pose(spec: ArmSpec) -> dict[str, Any]:
    return {"state": "install_pose", "pose": [0, 0, 0]}


def _min_pos(spec: ArmSpec) -> dict[str, Any]:
    return {"state": "joint_min_pos", "min_pos": [round(low * 1000) for low, _ in spec.limits_deg]}


def _max_pos(spec: ArmSpec) -> dict[str, Any]:
    return {"state": "joint_max_pos", "max_pos": [round(hi * 1000) for _, hi in spec.limits_deg]}


def _max_acc(spec: ArmSpec) -> dict[str, Any]:
    return {"state": "joint_max_acc", "joint_acc": [round(MAX_ACC_DEG_S2 * 1000)] * spec.dof}


def _max_speed(spec: ArmSpec) -> dict[str, Any]:
    return {"state": "joint_max_speed", "joint_speed": [round(MAX_SPEED_DEG_S * 1000)] * spec.dof}


def _dh(spec: ArmSpec) -> dict[str, Any]:
    reply: dict[str, Any] = {"command": "get_DH_data"}
    for joint in range(1, 8):
        reply[f"joint_{joint}"] = [0, 0, 0, 0]
    return reply


REPLIES: dict[str, Callable[[ArmSpec], dict[str, Any]]] = {
    "get_arm_software_info": _software_info,
    "get_arm_current_trajectory": _trajectory,
    "get_current_work_frame": _work_frame,
    "get_current_tool_frame": _tool_frame,
    "get_install_pose": _install_pose,
    "get_joint_min_pos": _min_pos,
    "get_joint_max_pos": _max_pos,
    "get_joint_max_acc": _max_acc,
    "get_joint_max_speed": _max_speed,
    "get_DH_data": _dh,
}
#: everything the SDK sends on connect, in its order (get_realtime_push is the controller's)
SDK_CONNECT_COMMANDS = (
    "get_arm_software_info",
    "get_arm_current_trajectory",
    "get_realtime_push",
    "get_current_work_frame",
    "get_current_tool_frame",
    "get_install_pose",
    "get_joint_min_pos",
    "get_joint_max_pos",
    "get_joint_max_acc",
    "get_joint_max_speed",
    "get_DH_data",
)


def reply(name: str, spec: ArmSpec) -> dict[str, Any] | None:
    """The reply to a read-only command, or None when the simulator does not know it."""
    build = REPLIES.get(name)
    return None if build is None else build(spec)
