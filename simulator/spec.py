"""What a simulated arm *is*: model, DOF, force sensor, firmware, optional sections.

Declarative and immutable, separate from the runtime state (push config, faults),
which lives in ``controller`` and ``faults``::

    ArmSpec(model="RM75-6F")            -> dof 7, six-axis force sensor
    ArmSpec(dof=6, force="one_axis")    -> model "RM65-ZF"
    ArmSpec(dof=6, model="RM75-B")      -> SpecError (the model says 7 joints)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

from simulator.errors import SpecError

Firmware = Literal["current", "legacy"]
ForceType = Literal["six_axis", "one_axis", "none"]
Section = Literal["lift", "expand", "hand", "aloha", "plus"]

FIRMWARES: tuple[Firmware, ...] = get_args(Firmware)
FORCE_TYPES: tuple[ForceType, ...] = get_args(ForceType)
SECTIONS: tuple[Section, ...] = get_args(Section)
#: what an arm is when nothing else is said (the CLI's defaults too)
DEFAULT_DOF = 6
DEFAULT_FORCE: ForceType = "six_axis"
DEFAULT_FIRMWARE: Firmware = "current"

#: model family prefix -> number of joints
FAMILY_DOF: dict[str, int] = {"RM65": 6, "RM75": 7, "GEN72": 7}
#: default family for a DOF when no model is given; its keys are the DOFs there are
DOF_FAMILY: dict[int, str] = {6: "RM65", 7: "RM75"}
DOFS: tuple[int, ...] = tuple(DOF_FAMILY)
#: model suffix -> force sensor
SUFFIX_FORCE: dict[str, ForceType] = {"B": "none", "ZF": "one_axis", "6F": "six_axis"}
FORCE_SUFFIX: dict[ForceType, str] = {v: k for k, v in SUFFIX_FORCE.items()}

#: joint limits in degrees, (min, max) per joint
JOINT_LIMITS_DEG: dict[int, tuple[tuple[float, float], ...]] = {
    6: ((-178, 178), (-130, 130), (-135, 135), (-178, 178), (-128, 128), (-360, 360)),
    7: (
        (-178, 178),
        (-130, 130),
        (-178, 178),
        (-135, 135),
        (-178, 178),
        (-128, 128),
        (-360, 360),
    ),
}
#: a comfortable pose well inside the limits, degrees
HOME_DEG: dict[int, tuple[float, ...]] = {
    6: (0.0, 20.0, 70.0, 0.0, 90.0, 0.0),
    7: (0.0, 20.0, 0.0, 70.0, 0.0, 90.0, 0.0),
}
MAX_SPEED_DEG_S = 180.0
MAX_ACC_DEG_S2 = 600.0


def parse_model(model: str) -> tuple[int, ForceType]:
    """``"RM75-6F"`` -> ``(7, "six_axis")``; SpecError for anything else."""
    family, sep, suffix = model.upper().partition("-")
    if not sep or family not in FAMILY_DOF or suffix not in SUFFIX_FORCE:
        raise SpecError(
            f"unknown model {model!r}: expected <{'|'.join(FAMILY_DOF)}>-<"
            f"{'|'.join(SUFFIX_FORCE)}>, e.g. RM75-6F"
        )
    return FAMILY_DOF[family], SUFFIX_FORCE[suffix]


@dataclass(frozen=True, init=False)
class ArmSpec:
    """One simulated controller: a ``model``, or a ``dof`` and ``force``, or both if they agree.

    ``motion=False`` publishes constant values (the home pose, base currents and
    temperatures) so tests can compare published values exactly.
    ``sections``: which optional devices exist (lift, expand, hand, aloha, plus).
    """

    dof: int
    model: str
    firmware: Firmware
    force: ForceType
    motion: bool
    sections: frozenset[Section]
    home_deg: tuple[float, ...]

    def __init__(
        self,
        *,
        dof: int | None = None,
        model: str | None = None,
        firmware: Firmware = DEFAULT_FIRMWARE,
        force: ForceType | None = None,
        motion: bool = True,
        sections: frozenset[Section] | frozenset[str] = frozenset(),
        home_deg: tuple[float, ...] | None = None,
    ) -> None:
        resolved_dof, resolved_force, resolved_model = _resolve(dof, model, force)
        if firmware not in FIRMWARES:
            raise SpecError(f"unknown firmware {firmware!r}: expected one of {FIRMWARES}")
        unknown = set(sections) - set(SECTIONS)
        if unknown:
            raise SpecError(f"unknown sections {sorted(unknown)}: expected some of {SECTIONS}")
        home = HOME_DEG[resolved_dof] if home_deg is None else tuple(home_deg)
        _check_home(home, resolved_dof)
        object.__setattr__(self, "dof", resolved_dof)
        object.__setattr__(self, "model", resolved_model)
        object.__setattr__(self, "firmware", firmware)
        object.__setattr__(self, "force", resolved_force)
        object.__setattr__(self, "motion", motion)
        object.__setattr__(self, "sections", frozenset(sections))
        object.__setattr__(self, "home_deg", home)

    @property
    def limits_deg(self) -> tuple[tuple[float, float], ...]:
        return JOINT_LIMITS_DEG[self.dof]


def _resolve(
    dof: int | None, model: str | None, force: ForceType | None
) -> tuple[int, ForceType, str]:
    if force is not None and force not in FORCE_TYPES:
        raise SpecError(f"unknown force type {force!r}: expected one of {FORCE_TYPES}")
    if model is None:
        resolved_dof = DEFAULT_DOF if dof is None else dof
        if resolved_dof not in DOF_FAMILY:
            raise SpecError(f"dof must be one of {DOFS}, not {resolved_dof}")
        resolved_force: ForceType = DEFAULT_FORCE if force is None else force
        return (
            resolved_dof,
            resolved_force,
            f"{DOF_FAMILY[resolved_dof]}-{FORCE_SUFFIX[resolved_force]}",
        )
    model_dof, model_force = parse_model(model)
    if dof is not None and dof != model_dof:
        raise SpecError(f"model {model} has {model_dof} joints but dof={dof} was asked for")
    if force is not None and force != model_force:
        raise SpecError(f"model {model} has force sensor {model_force!r}, not {force!r}")
    return model_dof, model_force, model.upper()


def _check_home(home: tuple[float, ...], dof: int) -> None:
    if len(home) != dof:
        raise SpecError(f"home_deg has {len(home)} values for {dof} joints")
    for joint, (value, (low, high)) in enumerate(zip(home, JOINT_LIMITS_DEG[dof], strict=True)):
        if not low <= value <= high:
            raise SpecError(f"home_deg joint {joint + 1} = {value} outside [{low}, {high}]")
