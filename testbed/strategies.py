"""Hypothesis strategies and document helpers for datagram tests.

Valid datagrams of either firmware generation (with unknown keys sprinkled in), JSON and
hostile values to put in them, and helpers to walk, replace and drop their paths. Shared
by tests/protocol/test_decode_properties.py and testbed/reliability/input.py.
"""

from __future__ import annotations

import copy
import json
from typing import Any

from hypothesis import strategies as st

from armada.contract.protocol.codes import JOINT_FRAME_LOSS
from armada.contract.protocol.wire import (
    INT32_MAX,
    INT32_MIN,
    INT64_MAX,
    INT64_MIN,
    MAX_FREE_FORM_DEPTH,
    MAX_FREE_FORM_STRING,
    MAX_JOINTS,
)
from testbed.paths import DATA

Doc = dict[str, Any]
Path_ = tuple[str | int, ...]

STATE = "realtime_arm_joint_state"
FIXTURES = [
    json.loads((DATA / name).read_bytes())
    for name in (
        "legacy-6dof.json",
        "legacy-7dof.json",
        "current-7dof-plus.json",
        "current-6dof-faults.json",
        "current-7dof-err-int.json",
    )
]
REQUIRED_JOINT_KEYS = (
    "joint_position",
    "joint_current",
    "joint_temperature",
    "joint_voltage",
    "joint_en_flag",
    "joint_err_code",
)
ERROR_KEYS = frozenset({"err", "arm_err", "sys_err"})
REQUIRED_TOP = frozenset({"state", "joint_status", "waypoint"})
FREE_FORM = frozenset({"rm_plus_state", "rm_plus_base"})
#: Extra (unknown) keys the strategies add all start with this, so tests can tell them apart.
EXTRA_PREFIX = "x_"
KNOWN_STATUSES = ("idle", "move_J", "move_L", "stop", "pause", "current_drag", "movev_canfd")

# --- strategies ---------------------------------------------------------------------------

int32s = st.integers(INT32_MIN, INT32_MAX)
edge_ints = st.sampled_from([0, 1, -1, INT32_MIN, INT32_MAX, INT32_MIN - 1, INT32_MAX + 1])
json_scalars = (
    st.none()
    | st.booleans()
    | int32s
    | edge_ints
    | st.integers()
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8)
)
json_values = st.recursive(
    json_scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
#: What a device may put in ``rm_plus_*``: any JSON within the decoder's bounds.
free_form_scalars = (
    st.none()
    | st.booleans()
    | st.integers(INT64_MIN, INT64_MAX)
    | st.sampled_from([INT64_MIN, INT64_MAX])
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8)
)
free_form_values = st.recursive(
    free_form_scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
#: Anything at all, including what is beyond every bound (huge integers, deep nesting,
#: long strings, non-finite floats); the decoder must refuse it or publish it whole.
hostile_scalars = (
    json_scalars
    | st.integers(INT64_MAX - 2, 2**200)
    | st.integers(-(2**200), INT64_MIN + 2)
    | st.floats()
    | st.text(min_size=MAX_FREE_FORM_STRING - 2, max_size=MAX_FREE_FORM_STRING + 2)
)


def nested(value: Any, levels: int) -> Any:
    for _ in range(levels):
        value = [value]
    return value


hostile_values = st.recursive(
    hostile_scalars,
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=6), inner, max_size=4)
        | st.builds(nested, inner, st.integers(MAX_FREE_FORM_DEPTH - 2, MAX_FREE_FORM_DEPTH + 2))
    ),
    max_leaves=12,
)
extra_keys = st.text(max_size=6).map(lambda s: EXTRA_PREFIX + s)
flag_values = st.sampled_from([0, 1]) | int32s
err_codes = st.sampled_from([0, 0x1001, 0x100D, 0x2003, 0x5009, 0x7777]) | int32s
joint_flags = (
    st.sampled_from([0, 0x0001, 0x0041, 0x8000, JOINT_FRAME_LOSS, JOINT_FRAME_LOSS | 2]) | int32s
)


def vec(n: int) -> st.SearchStrategy[list[int]]:
    return st.lists(int32s, min_size=n, max_size=n)


@st.composite
def sections(draw: st.DrawFn) -> Doc:
    """The optional top-level sections, each present or not."""
    doc: Doc = {}
    if draw(st.booleans()):
        doc["arm_current_status"] = draw(st.sampled_from(KNOWN_STATUSES) | st.text(max_size=12))
    force = draw(st.sampled_from(["none", "six", "one", "both"]))
    if force in {"six", "both"}:
        doc["six_force_sensor"] = {
            "force": draw(vec(6)),
            "zero_force": draw(vec(6)),
            "coordinate": draw(int32s),
        }
    if force in {"one", "both"}:
        doc["one_force_sensor"] = {
            "force": draw(vec(1)),
            "zero_force": draw(vec(1)),
            "coordinate": draw(int32s),
        }
    if draw(st.booleans()):
        doc["lift_state"] = {
            "height": draw(int32s),
            "pos": draw(int32s),
            "current": draw(int32s),
            "err_flag": draw(joint_flags),
            "en_flag": draw(flag_values),
        }
    if draw(st.booleans()):
        doc["expand_state"] = {
            "pos": draw(int32s),
            "current": draw(int32s),
            "err_flag": draw(joint_flags),
            "en_flag": draw(flag_values),
            "mode": draw(st.integers(0, 4) | int32s),
            "joint_id": draw(int32s),
        }
    if draw(st.booleans()):
        doc["aloha_state"] = {"io1_state": draw(flag_values), "io2_state": draw(flag_values)}
    if draw(st.booleans()):
        hand_len = draw(st.integers(0, MAX_JOINTS))
        doc["hand"] = {
            key: draw(vec(hand_len))
            for key in ("hand_pos", "hand_angle", "hand_force", "hand_state")
        }
        doc["hand"]["hand_err"] = draw(int32s)
    plus = st.sampled_from(["disable", "offline"]) | st.dictionaries(
        st.text(max_size=8), free_form_values, max_size=5
    )
    for key in ("rm_plus_state", "rm_plus_base"):
        if draw(st.booleans()):
            doc[key] = draw(plus)
    return doc


@st.composite
def datagrams(draw: st.DrawFn) -> Doc:
    """A valid datagram of either firmware generation, with unknown keys sprinkled in."""
    dof = draw(st.integers(1, MAX_JOINTS))
    joint_status: Doc = {key: draw(vec(dof)) for key in REQUIRED_JOINT_KEYS}
    joint_status["joint_en_flag"] = draw(st.lists(flag_values, min_size=dof, max_size=dof))
    joint_status["joint_err_code"] = draw(st.lists(joint_flags, min_size=dof, max_size=dof))
    if draw(st.booleans()):
        joint_status["joint_speed"] = draw(vec(dof))
    doc: Doc = {
        "state": STATE,
        "joint_status": joint_status,
        "waypoint": {"position": draw(vec(3)), "euler": draw(vec(3)), "quat": draw(vec(4))},
    }
    shape = draw(st.sampled_from(["legacy", "legacy_arm", "legacy_sys", "err_list", "err_int"]))
    if shape in {"legacy", "legacy_arm"}:
        doc["arm_err"] = draw(err_codes)
    if shape in {"legacy", "legacy_sys"}:
        doc["sys_err"] = draw(err_codes)
    if shape == "err_list":
        doc["err"] = draw(st.lists(err_codes, max_size=4))
    if shape == "err_int":
        doc["err"] = draw(err_codes)
    doc.update(draw(sections()))
    for target in (doc, doc["joint_status"], doc["waypoint"]):
        target.update(draw(st.dictionaries(extra_keys, json_values, max_size=2)))
    return doc


any_datagram = datagrams() | st.sampled_from(FIXTURES)

# --- helpers ------------------------------------------------------------------------------


def encode(doc: Any) -> bytes:
    return json.dumps(doc, separators=(",", ":")).encode()


def paths(node: Any, prefix: Path_ = ()) -> list[Path_]:
    """Every path to a value below ``node`` (dict keys and list indices)."""
    found: list[Path_] = []
    children: list[tuple[str | int, Any]] = (
        list(node.items())
        if isinstance(node, dict)
        else list(enumerate(node))
        if isinstance(node, list)
        else []
    )
    for key, child in children:
        found.append((*prefix, key))
        found.extend(paths(child, (*prefix, key)))
    return found


def in_schema(path: Path_) -> bool:
    """True when the path is in the typed part of the schema (not free-form, not extra)."""
    return (
        not any(isinstance(p, str) and p.startswith(EXTRA_PREFIX) for p in path)
        and path[0] not in FREE_FORM
    )


def replaced(doc: Doc, path: Path_, value: Any) -> Doc:
    out = copy.deepcopy(doc)
    target: Any = out
    for part in path[:-1]:
        target = target[part]
    target[path[-1]] = value
    return out


def dropped(doc: Doc, path: Path_) -> Doc:
    out = copy.deepcopy(doc)
    target: Any = out
    for part in path[:-1]:
        target = target[part]
    del target[path[-1]]
    return out
