"""Fault injection: the request schemas, one arm's fault state, and scenario files.

A request is ``{"fault": <kind>, ...params}``, the same from the Python API
(``sim.inject(0, "joint_err", joint=3, bits=8)``), the control channel
(``{"arm":0,"fault":"joint_err","joint":3,"bits":8}``) and a scenario file::

    [[event]]
    at = 2.0          # seconds after the simulator started
    arm = 0           # or "all"
    fault = "arm_err"
    code = 0x100D

Kinds: arm_err, sys_err, err (codes list), joint_err (1-based joint, bits),
temp_ramp (joint, to_c, over_s), estop, stop_push, resume_push, reboot (down_s),
drop (percent), corrupt (percent, mode), takeover (ip, port), clear.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, TypeAdapter, ValidationError

from simulator.errors import FaultError, ScenarioError


def _to_int(value: Any) -> Any:
    """Codes may be given as ``"0x100D"`` in JSON, where hex literals do not exist."""
    if isinstance(value, str):
        try:
            return int(value, 0)
        except ValueError:
            return value
    return value


Code = Annotated[int, BeforeValidator(_to_int), Field(ge=0, le=2**31 - 1)]
Percent = Annotated[float, Field(ge=0.0, le=100.0)]


class _Fault(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ArmErrFault(_Fault):
    fault: Literal["arm_err"]
    code: Code


class SysErrFault(_Fault):
    fault: Literal["sys_err"]
    code: Code


class ErrListFault(_Fault):
    """Extra codes of the current format's ``err`` list (legacy: the first is ``arm_err``)."""

    fault: Literal["err"]
    codes: list[Code]


class JointErrFault(_Fault):
    fault: Literal["joint_err"]
    joint: Annotated[int, Field(ge=1, le=8)]
    bits: Code


class TempRampFault(_Fault):
    fault: Literal["temp_ramp"]
    joint: Annotated[int, Field(ge=1, le=8)]
    to_c: Annotated[float, Field(ge=-40.0, le=200.0)]
    over_s: Annotated[float, Field(ge=0.0)] = 10.0


class EstopFault(_Fault):
    fault: Literal["estop"]


class StopPushFault(_Fault):
    fault: Literal["stop_push"]


class ResumePushFault(_Fault):
    fault: Literal["resume_push"]


class RebootFault(_Fault):
    fault: Literal["reboot"]
    down_s: Annotated[float, Field(ge=0.0, le=3600.0)] = 1.0


class DropFault(_Fault):
    fault: Literal["drop"]
    percent: Percent


class CorruptFault(_Fault):
    fault: Literal["corrupt"]
    percent: Percent
    mode: Literal["truncate", "garbage", "mixed"] = "mixed"


class TakeoverFault(_Fault):
    """Another tool sends ``set_realtime_push``: the push goes to ``ip:port`` from now on."""

    fault: Literal["takeover"]
    ip: str = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535)]


class ClearFault(_Fault):
    fault: Literal["clear"]


FaultRequest = Annotated[
    ArmErrFault
    | SysErrFault
    | ErrListFault
    | JointErrFault
    | TempRampFault
    | EstopFault
    | StopPushFault
    | ResumePushFault
    | RebootFault
    | DropFault
    | CorruptFault
    | TakeoverFault
    | ClearFault,
    Field(discriminator="fault"),
]
_FAULT_ADAPTER: TypeAdapter[FaultRequest] = TypeAdapter(FaultRequest)
FAULT_KINDS: tuple[str, ...] = (
    "arm_err",
    "sys_err",
    "err",
    "joint_err",
    "temp_ramp",
    "estop",
    "stop_push",
    "resume_push",
    "reboot",
    "drop",
    "corrupt",
    "takeover",
    "clear",
)
ArmSelector = int | Literal["all"]


def parse_fault(kind: str, params: dict[str, Any]) -> FaultRequest:
    """Validate one fault request; FaultError with the first problem."""
    if kind not in FAULT_KINDS:
        raise FaultError(f"unknown fault {kind!r}: expected one of {', '.join(FAULT_KINDS)}")
    try:
        return _FAULT_ADAPTER.validate_python({**params, "fault": kind})
    except ValidationError as exc:
        first = exc.errors(include_url=False, include_input=False)[0]
        where = ".".join(str(p) for p in first["loc"][1:]) or kind
        raise FaultError(f"{kind}: {where}: {first['msg']}") from exc


def parse_arm_selector(value: Any, arm_count: int) -> list[int]:
    """``0`` -> ``[0]``, ``"all"`` -> every arm; FaultError when out of range."""
    if value == "all":
        return list(range(arm_count))
    if isinstance(value, bool) or not isinstance(value, int):
        raise FaultError(f"arm must be an index or 'all', not {value!r}")
    if not 0 <= value < arm_count:
        raise FaultError(f"arm {value} out of range: {arm_count} arms (0..{arm_count - 1})")
    return [value]


@dataclass(slots=True)
class TemperatureRamp:
    """A joint's temperature going linearly from ``start_c`` to ``to_c``, then holding."""

    start_c: float
    to_c: float
    start_s: float
    over_s: float

    def value_c(self, now_s: float) -> float:
        if self.over_s <= 0.0 or now_s >= self.start_s + self.over_s:
            return self.to_c
        progress = max(0.0, (now_s - self.start_s) / self.over_s)
        return self.start_c + (self.to_c - self.start_c) * progress


@dataclass(slots=True)
class FaultState:
    """One arm's active faults, read by the signal model and the pusher every datagram."""

    arm_err: int = 0
    sys_err: int = 0
    err_codes: tuple[int, ...] = ()
    joint_err: dict[int, int] = field(default_factory=dict)  # 0-based joint -> bits
    temp_ramps: dict[int, TemperatureRamp] = field(default_factory=dict)  # 0-based joint
    estop: bool = False
    push_stopped: bool = False
    drop_percent: float = 0.0
    corrupt_percent: float = 0.0
    corrupt_mode: str = "mixed"

    def current_err(self) -> list[int]:
        """The current format's ``err`` list: every active code, ``[0]`` when healthy."""
        codes = [c for c in (self.arm_err, self.sys_err, *self.err_codes) if c]
        return codes or [0]

    def legacy_arm_err(self) -> int:
        return self.arm_err or (self.err_codes[0] if self.err_codes else 0)

    def summary(self) -> list[str]:
        """Short texts of the active faults, for the live printout and the control channel."""
        found: list[str] = []
        if self.arm_err:
            found.append(f"arm_err=0x{self.arm_err:04X}")
        if self.sys_err:
            found.append(f"sys_err=0x{self.sys_err:04X}")
        found.extend(f"err=0x{c:04X}" for c in self.err_codes if c)
        found.extend(f"j{j + 1}_err=0x{b:04X}" for j, b in sorted(self.joint_err.items()) if b)
        found.extend(f"j{j + 1}_temp->{r.to_c:g}C" for j, r in sorted(self.temp_ramps.items()))
        if self.estop:
            found.append("estop")
        if self.push_stopped:
            found.append("push_stopped")
        if self.drop_percent:
            found.append(f"drop={self.drop_percent:g}%")
        if self.corrupt_percent:
            found.append(f"corrupt={self.corrupt_percent:g}%/{self.corrupt_mode}")
        return found


@dataclass(frozen=True, slots=True)
class ScenarioEvent:
    """One timed fault: ``at_s`` after start, on the arms named by ``arm``."""

    at_s: float
    arm: ArmSelector
    request: FaultRequest


def load_scenario(path: str | Path) -> list[ScenarioEvent]:
    """Read a TOML scenario file (``[[event]]`` tables), sorted by time."""
    name = str(path)
    try:
        with open(path, "rb") as stream:
            document = tomllib.load(stream)
    except OSError as exc:
        raise ScenarioError(name, f"cannot read: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(name, f"not TOML: {exc}") from exc
    raw_events = document.get("event", [])
    if not isinstance(raw_events, list):
        raise ScenarioError(name, "'event' must be an array of tables ([[event]])")
    return sorted(
        (_scenario_event(name, number, raw) for number, raw in enumerate(raw_events, 1)),
        key=lambda event: event.at_s,
    )


def _scenario_event(name: str, number: int, raw: Any) -> ScenarioEvent:
    if not isinstance(raw, dict):
        raise ScenarioError(name, f"event {number}: not a table")
    params = dict(raw)
    at_s = params.pop("at", None)
    arm = params.pop("arm", "all")
    kind = params.pop("fault", None)
    if isinstance(at_s, bool) or not isinstance(at_s, int | float) or at_s < 0:
        raise ScenarioError(name, f"event {number}: 'at' must be seconds >= 0, not {at_s!r}")
    if arm != "all" and (isinstance(arm, bool) or not isinstance(arm, int) or arm < 0):
        raise ScenarioError(name, f"event {number}: 'arm' must be an index or 'all'")
    if not isinstance(kind, str):
        raise ScenarioError(name, f"event {number}: 'fault' missing")
    try:
        request = parse_fault(kind, params)
    except FaultError as exc:
        raise ScenarioError(name, f"event {number}: {exc}") from exc
    return ScenarioEvent(float(at_s), arm, request)
