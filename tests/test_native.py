"""The compiled hot path (``armada.native``): built, current, and the same as its source.

The differential tests compare each compiled module with its own source run interpreted
(loaded under another name from the same ``.py`` file): every decision and reason of the
decoder, and every payload byte, on the fixture datagrams and on generated ones.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import os
import sys
import types
from pathlib import Path
from typing import Any

import pytest
from datagram_strategies import any_datagram, encode
from datagram_support import DATA
from hypothesis import HealthCheck, given, settings

from armada import keys, native
from armada.protocol import DecodeError, decode
from gateway import payloads

CI = os.environ.get("CI", "").lower() == "true"


def interpreted(name: str) -> types.ModuleType:
    """``name``'s source, run by the interpreter whatever is compiled."""
    alias = "interpreted_" + name.replace(".", "_")
    spec = importlib.util.spec_from_file_location(alias, native.source_of(name))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[alias] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


PURE_DECODE = interpreted("armada.protocol.decode")
PURE_PAYLOADS = interpreted("gateway.payloads")


def test_the_hot_path_is_compiled_from_its_current_source() -> None:
    found = native.status()
    if not CI and any(m.state == "interpreted" for m in found):
        pytest.skip(f"not compiled here ({native.describe(found)}): ./dev setup builds it")
    assert [m.state for m in found] == ["compiled"] * len(native.COMPILED_MODULES), found
    assert native.describe(found) == "compiled (mypyc): armada.protocol.decode, gateway.payloads"
    for name in native.COMPILED_MODULES:
        assert native.extensions_of(name), name


def test_a_build_is_stale_when_its_source_is_not_the_one_recorded(tmp_path: Path) -> None:
    if any(m.state != "compiled" for m in native.status()):
        pytest.skip("needs the compiled build (see the test above)")
    name = native.COMPILED_MODULES[0]
    manifest = tmp_path / "native.json"
    manifest.write_text(json.dumps({name: native.digest(native.source_of(name))}))
    assert native.module_status(name, manifest).state == "compiled"
    manifest.write_text(json.dumps({name: "0" * 64}))
    stale = native.module_status(name, manifest)
    assert stale.state == "stale" and "source changed" in stale.detail
    assert native.module_status(name, tmp_path / "none.json").state == "stale"


def test_a_module_compiled_no_more_loses_its_build(tmp_path: Path) -> None:
    """Python would import a leftover extension in place of the source beside it."""
    if any(m.state != "compiled" for m in native.status()):
        pytest.skip("needs the compiled build (see the first test)")
    ghost = "gateway.compiled_no_more"
    source = native.source_of(ghost)
    leftover = source.with_name(source.stem + importlib.machinery.EXTENSION_SUFFIXES[0])
    leftover.write_bytes(b"")  # gitignored, removed below whatever happens
    try:
        recorded = {n: native.digest(native.source_of(n)) for n in native.COMPILED_MODULES}
        manifest = tmp_path / "native.json"
        manifest.write_text(json.dumps({**recorded, ghost: "0" * 64}))
        assert native.extensions_of(ghost) == [leftover]
        assert native.build(manifest) == 0  # the others are current: nothing compiled
        assert not leftover.exists()
        assert json.loads(manifest.read_text()) == recorded
    finally:
        leftover.unlink(missing_ok=True)


def outcome(module: types.ModuleType, data: bytes) -> tuple[str, Any]:
    try:
        state = module.decode_datagram(data)
    except DecodeError as exc:
        return "refused", (exc.reason, exc.detail)
    return "accepted", state


def assert_same(data: bytes) -> None:
    compiled_kind, compiled = outcome(decode, data)
    pure_kind, pure = outcome(PURE_DECODE, data)
    assert compiled_kind == pure_kind, data
    if compiled_kind == "refused":
        assert compiled == pure
        return
    head = (b'"dof":7', b'{"ok":true,"errors":[]}')
    built = payloads.DatagramPayloads("a1", compiled, 1.5, 7, *head)
    expected = PURE_PAYLOADS.DatagramPayloads("a1", pure, 1.5, 7, *head)
    for key in keys.TELEMETRY_KEYS:
        assert built.payload(key) == expected.payload(key), (key, data)
    assert compiled.errors == pure.errors


@pytest.mark.parametrize("path", sorted(DATA.glob("*.json")), ids=lambda p: p.stem)
def test_compiled_and_interpreted_agree_on_the_fixtures(path: Path) -> None:
    assert_same(path.read_bytes())


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(doc=any_datagram)
def test_compiled_and_interpreted_agree_on_generated_datagrams(doc: object) -> None:
    assert_same(encode(doc))
