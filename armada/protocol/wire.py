"""What crosses the wire, as pydantic v2 schemas. No I/O, no unit scaling.

UDP realtime datagram (one JSON object, every ``cycle`` x 5 ms)::

    {"state": "realtime_arm_joint_state",
     "joint_status": {"joint_position": [..N], "joint_current": [..N], ...},
     "waypoint": {"position": [x, y, z], "euler": [rx, ry, rz], "quat": [w, x, y, z]},
     legacy firmware:  "arm_err": 0, "sys_err": 0
     current firmware: "err": [0]   (or "err": 0)
     optional: six_force_sensor | one_force_sensor, lift_state, expand_state,
               aloha_state, hand, arm_current_status, rm_plus_state, rm_plus_base}

The datagram schemas are TypedDicts validated by one ``TypeAdapter`` in strict mode:
a string where a number belongs is refused, not coerced, and the validated value is a
plain dict, the cheapest thing pydantic can build. Unknown keys are ignored (new
firmware adds keys).

TCP commands and replies (``\\r\\n``-framed JSON) are BaseModels below.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, NotRequired

from pydantic import BaseModel, ConfigDict, Field, StrictBool, TypeAdapter
from typing_extensions import TypedDict

INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1
MAX_JOINTS = 8
DATAGRAM_STATE = "realtime_arm_joint_state"

Int32 = Annotated[int, Field(ge=INT32_MIN, le=INT32_MAX)]
JointArray = Annotated[list[Int32], Field(min_length=1, max_length=MAX_JOINTS)]
Vec3 = Annotated[list[Int32], Field(min_length=3, max_length=3)]
Vec4 = Annotated[list[Int32], Field(min_length=4, max_length=4)]
Vec6 = Annotated[list[Int32], Field(min_length=6, max_length=6)]
Vec1 = Annotated[list[Int32], Field(min_length=1, max_length=1)]
HandArray = Annotated[list[Int32], Field(max_length=MAX_JOINTS)]

_STRICT = ConfigDict(strict=True, extra="ignore")


class JointStatusWire(TypedDict):
    __pydantic_config__ = _STRICT  # type: ignore[misc]
    joint_position: JointArray
    joint_current: JointArray
    joint_temperature: JointArray
    joint_voltage: JointArray
    joint_en_flag: JointArray
    joint_err_code: JointArray
    joint_speed: NotRequired[JointArray]


class WaypointWire(TypedDict):
    __pydantic_config__ = _STRICT  # type: ignore[misc]
    position: Vec3
    euler: Vec3
    quat: Vec4


class SixForceWire(TypedDict):
    __pydantic_config__ = _STRICT  # type: ignore[misc]
    force: Vec6
    zero_force: Vec6
    coordinate: Int32


class OneForceWire(TypedDict):
    __pydantic_config__ = _STRICT  # type: ignore[misc]
    force: Vec1
    zero_force: Vec1
    coordinate: Int32


class LiftWire(TypedDict):
    __pydantic_config__ = _STRICT  # type: ignore[misc]
    height: Int32
    pos: Int32
    current: Int32
    err_flag: Int32
    en_flag: Int32


class ExpandWire(TypedDict):
    __pydantic_config__ = _STRICT  # type: ignore[misc]
    pos: Int32
    current: Int32
    err_flag: Int32
    en_flag: Int32
    mode: Int32
    joint_id: Int32


class AlohaWire(TypedDict):
    __pydantic_config__ = _STRICT  # type: ignore[misc]
    io1_state: Int32
    io2_state: Int32


class HandWire(TypedDict):
    __pydantic_config__ = _STRICT  # type: ignore[misc]
    hand_pos: HandArray
    hand_angle: HandArray
    hand_force: HandArray
    hand_state: HandArray
    hand_err: Int32


#: ``rm_plus_state`` / ``rm_plus_base``: the device's data, or why there is none.
#: ``left_to_right``: pydantic's default "smart" union validates an object twice (the
#: two sections cost ~2x their parse time); the branches cannot both match anyway.
PlusWire = Annotated[
    dict[str, Any] | Literal["disable", "offline"], Field(union_mode="left_to_right")
]


class DatagramWire(TypedDict):
    """One realtime push datagram, either firmware generation."""

    __pydantic_config__ = _STRICT  # type: ignore[misc]
    state: Literal["realtime_arm_joint_state"]
    joint_status: JointStatusWire
    waypoint: WaypointWire
    arm_err: NotRequired[Int32]
    sys_err: NotRequired[Int32]
    err: NotRequired[list[Int32] | Int32]
    arm_current_status: NotRequired[str]
    six_force_sensor: NotRequired[SixForceWire]
    one_force_sensor: NotRequired[OneForceWire]
    lift_state: NotRequired[LiftWire]
    expand_state: NotRequired[ExpandWire]
    aloha_state: NotRequired[AlohaWire]
    hand: NotRequired[HandWire]
    rm_plus_state: NotRequired[PlusWire]
    rm_plus_base: NotRequired[PlusWire]


DATAGRAM_ADAPTER: TypeAdapter[DatagramWire] = TypeAdapter(DatagramWire)


# --- TCP command channel ---------------------------------------------------------------

CUSTOM_KEYS = (
    "joint_speed",
    "lift_state",
    "expand_state",
    "arm_current_status",
    "aloha_state",
    "hand",
    "rm_plus_base",
    "rm_plus_state",
)


class _Message(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


class PushCustom(_Message):
    """Optional extras of the push; a key left out keeps its previous setting."""

    joint_speed: StrictBool | None = None
    lift_state: StrictBool | None = None
    expand_state: StrictBool | None = None
    arm_current_status: StrictBool | None = None
    aloha_state: StrictBool | None = None
    hand: StrictBool | None = None
    rm_plus_base: StrictBool | None = None
    rm_plus_state: StrictBool | None = None

    def given(self) -> dict[str, bool]:
        """The keys that were set, as the wire wants them."""
        return {k: v for k, v in self.model_dump().items() if v is not None}


class SetRealtimePush(_Message):
    """``{"command":"set_realtime_push","cycle":1,"enable":true,"port":8089,"ip":...}``"""

    command: Literal["set_realtime_push"] = "set_realtime_push"
    cycle: Annotated[int, Field(ge=1, le=10_000)] = 1
    enable: StrictBool = True
    port: Annotated[int, Field(ge=1, le=65535)] = 8089
    ip: str = ""
    force_coordinate: Annotated[int, Field(ge=-1, le=2)] | None = None
    custom: PushCustom | None = None

    def to_wire(self) -> dict[str, Any]:
        body = self.model_dump(exclude_none=True, exclude={"custom"})
        if self.custom is not None:
            body["custom"] = self.custom.given()
        return body


class RealtimePushConfig(_Message):
    """The reply to ``get_realtime_push``; older firmware omits ``custom``."""

    command: Literal["get_realtime_push"] = "get_realtime_push"
    cycle: int
    enable: StrictBool
    port: int
    ip: str
    force_coordinate: int | None = None
    custom: dict[str, bool] | None = None


class CommandReply(_Message):
    """``{"command":"set_realtime_push","state":true}``: a write command's verdict."""

    command: str
    state: StrictBool


class CommandRequest(BaseModel):
    """Any command: only ``command`` is common to all; the rest depends on it."""

    model_config = ConfigDict(extra="allow", frozen=True)
    command: Annotated[str, Field(min_length=1, max_length=128)]
