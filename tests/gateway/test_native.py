"""The compiled hot path (``armada.runtime.native``): built, current, and the same as its source.

The differential tests compare each compiled module with its own source run interpreted
(loaded under another name from the same ``.py`` file): every decision and reason of the
decoder, and every payload byte, on the fixture datagrams and on generated ones.

The wheel tests build this package's wheel the way the Docker image's build stage does
(from what it copies, ``setup.py`` with ``ARMADA_COMPILE=1``), install it apart from the
source tree, and ask it what it runs.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings

from armada.contract import keys
from armada.contract.protocol import DecodeError, decode
from armada.runtime import native, payloads
from testbed.paths import DATA, REPO
from testbed.strategies import any_datagram, encode
from tests.support.deploy import build_stage_sources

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


PURE_DECODE = interpreted("armada.contract.protocol.decode")
PURE_PAYLOADS = interpreted("armada.runtime.payloads")


def test_the_hot_path_is_compiled_from_its_current_source() -> None:
    found = native.status()
    if not CI and any(m.state == "interpreted" for m in found):
        pytest.skip(f"not compiled here ({native.describe(found)}): ./dev setup builds it")
    assert [m.state for m in found] == ["compiled"] * len(native.COMPILED_MODULES), found
    assert (
        native.describe(found)
        == "compiled (mypyc): armada.contract.protocol.decode, armada.runtime.payloads"
    )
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


# --- the wheel ---------------------------------------------------------------------------

PIP = (sys.executable, "-m", "pip")
#: As the image's build stage builds this package: with what is installed, offline.
WHEEL_OPTIONS = ("--no-deps", "--no-build-isolation", "--no-index")
#: What the installed package is asked, run apart from the source tree.
_ASK_INSTALLED = """
import json, sys
from pathlib import Path
from armada.contract import keys
from armada.runtime import native
from armada.contract.protocol import decode
from armada.runtime import payloads
state = decode.decode_datagram(Path(sys.argv[1]).read_bytes())
built = payloads.DatagramPayloads("a1", state, 1.5, 7, b'"dof":7', b'{"ok":true,"errors":[]}')
print(json.dumps({
    "status": [[m.name, m.state] for m in native.status()],
    "describe": native.describe(native.status()),
    "decode": decode.__file__,
    "payloads": {key: (built.payload(key) or b"").decode() for key in keys.TELEMETRY_KEYS},
}))
"""


def build_wheel(tmp_path: Path, *, compiled: bool) -> Path:
    """The wheel built from a copy of the image's build inputs (no leftover extension)."""
    source = tmp_path / "src"
    for name in build_stage_sources():
        if (REPO / name).is_dir():
            ignore = shutil.ignore_patterns("*.so", "__pycache__", "*.sqlite3*")
            shutil.copytree(REPO / name, source / name, ignore=ignore)
        else:
            source.mkdir(exist_ok=True)
            shutil.copy2(REPO / name, source / name)
    env = {k: v for k, v in os.environ.items() if k != "ARMADA_COMPILE"}
    if compiled:
        env["ARMADA_COMPILE"] = "1"
    out = tmp_path / "wheels"
    done = subprocess.run(
        [*PIP, "wheel", *WHEEL_OPTIONS, "--wheel-dir", str(out), str(source)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    (wheel,) = out.glob("armada_telemetry-*.whl")
    return wheel


def ask_installed(wheel: Path, tmp_path: Path) -> dict[str, Any]:
    site = tmp_path / "site"
    subprocess.run(
        [*PIP, "install", "--no-deps", "--no-index", "--target", str(site), str(wheel)],
        capture_output=True,
        timeout=300,
        check=True,
    )
    done = subprocess.run(
        [sys.executable, "-c", _ASK_INSTALLED, str(DATA / "current-7dof-plus.json")],
        env={**os.environ, "PYTHONPATH": str(site)},
        cwd=tmp_path,  # not the source tree
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    answer: dict[str, Any] = json.loads(done.stdout)
    assert Path(answer["decode"]).is_relative_to(site), "imported from the source tree"
    return answer


def expected_payloads() -> dict[str, str]:
    state = decode.decode_datagram((DATA / "current-7dof-plus.json").read_bytes())
    built = payloads.DatagramPayloads("a1", state, 1.5, 7, b'"dof":7', b'{"ok":true,"errors":[]}')
    return {key: (built.payload(key) or b"").decode() for key in keys.TELEMETRY_KEYS}


def require_compiler() -> None:
    if shutil.which("cc") or shutil.which("gcc"):
        return
    if CI:
        pytest.fail("no C compiler: ./dev setup needs one to compile the hot path")
    pytest.skip("no C compiler")


@pytest.mark.timeout(900)
def test_a_wheel_built_with_armada_compile_runs_the_hot_path_compiled(tmp_path: Path) -> None:
    require_compiler()
    wheel = build_wheel(tmp_path, compiled=True)
    assert not wheel.name.endswith("-none-any.whl"), wheel.name  # a platform wheel
    answer = ask_installed(wheel, tmp_path)
    assert answer["status"] == [[name, "compiled"] for name in native.COMPILED_MODULES]
    assert answer["describe"].startswith("compiled (mypyc): ")
    assert answer["decode"].endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES))
    assert answer["payloads"] == expected_payloads()


@pytest.mark.timeout(600)
def test_a_plain_wheel_runs_the_same_modules_interpreted(tmp_path: Path) -> None:
    wheel = build_wheel(tmp_path, compiled=False)
    assert wheel.name.endswith("-py3-none-any.whl"), wheel.name
    answer = ask_installed(wheel, tmp_path)
    assert answer["status"] == [[name, "interpreted"] for name in native.COMPILED_MODULES]
    assert answer["decode"].endswith(".py")
    assert answer["payloads"] == expected_payloads()


def test_armada_compile_takes_1_or_0_and_refuses_anything_else() -> None:
    env = {**os.environ, "ARMADA_COMPILE": "yes"}
    done = subprocess.run(
        [sys.executable, "setup.py", "--name"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode != 0
    assert "ARMADA_COMPILE='yes': expected 1" in done.stderr
