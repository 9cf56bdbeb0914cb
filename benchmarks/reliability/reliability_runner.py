"""What the scripts of benchmarks/reliability/ share: the scenarios' import path, a work
directory, the shared stack started once, and saving each Result as JSON.

The scenarios themselves are the functions of testbed/reliability/*.py (the CI tests,
tests/system/test_reliability_*.py, run the same code at a smaller size); each script maps
its options onto them and writes one ``results/<name>.json`` per scenario, which
``report.py`` turns into docs/reliability.md. Nothing here imports ``tests`` (import-linter
holds it).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
# testbed/ (the scenarios, the stack) is the checkout's, not installed: it does not ship
sys.path.insert(0, str(REPO))

from testbed.results import RESULTS_DIR, Result, save_result  # noqa: E402
from testbed.stack import Stack  # noqa: E402


@dataclass
class Context:
    """What a scenario gets: the options, a fresh work directory, the shared stack."""

    args: argparse.Namespace
    tmp: Path
    _shared: Callable[[Path], contextlib.AbstractContextManager[Stack]] | None
    _exit: contextlib.ExitStack = field(default_factory=contextlib.ExitStack)
    _stack: Stack | None = None

    def duration(self, default: float) -> float:
        return float(self.args.duration) if self.args.duration is not None else default

    @property
    def stack(self) -> Stack:
        """The shared stack, started at its first use and kept for the following scenarios."""
        if self._stack is None:
            assert self._shared is not None, "this script has no shared stack"
            folder = self.tmp / "shared"
            folder.mkdir()
            self._stack = self._exit.enter_context(self._shared(folder))
        return self._stack

    def workdir(self, name: str) -> Path:
        folder = self.tmp / name
        folder.mkdir(exist_ok=True)
        return folder


@dataclass(frozen=True)
class Scenario:
    name: str
    run: Callable[[Context], Result]
    help: str = ""


def parser(description: str, scenarios: Sequence[Scenario]) -> argparse.ArgumentParser:
    names = ", ".join(s.name for s in scenarios)
    parser = argparse.ArgumentParser(
        description=description,
        epilog="Scenarios (in order): " + "; ".join(f"{s.name}: {s.help}" for s in scenarios),
    )
    parser.add_argument("--only", help=f"comma-separated scenarios to run (default: all: {names})")
    parser.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="how long each fault lasts or is observed, seconds (default: each scenario's own)",
    )
    parser.add_argument(
        "--out", type=Path, default=RESULTS_DIR, help="where the JSON results go (%(default)s)"
    )
    parser.add_argument("--keep", action="store_true", help="keep the work directory (logs)")
    return parser


def selected(scenarios: Sequence[Scenario], only: str | None) -> list[Scenario]:
    if not only:
        return list(scenarios)
    wanted = [n.strip() for n in only.split(",") if n.strip()]
    known = {s.name: s for s in scenarios}
    unknown = [n for n in wanted if n not in known]
    if unknown:
        raise SystemExit(f"unknown scenario(s) {', '.join(unknown)}; known: {', '.join(known)}")
    return [known[n] for n in wanted]


@contextlib.contextmanager
def _workdir(keep: bool) -> Iterator[Path]:
    if keep:
        path = Path(tempfile.mkdtemp(prefix="armada-reliability-"))
        print(f"work directory (kept): {path}", file=sys.stderr)
        yield path
    else:
        with tempfile.TemporaryDirectory(prefix="armada-reliability-") as name:
            yield Path(name)


def run(
    args: argparse.Namespace,
    scenarios: Sequence[Scenario],
    shared: Callable[[Path], contextlib.AbstractContextManager[Stack]] | None = None,
) -> int:
    """Run the selected scenarios in order; 0 when every one passed."""
    chosen = selected(scenarios, args.only)
    failed = 0
    with _workdir(args.keep) as tmp:
        context = Context(args, tmp, shared)
        with context._exit:
            for scenario in chosen:
                started = time.monotonic()
                print(f"--- {scenario.name}", file=sys.stderr, flush=True)
                result = scenario.run(context)
                path = save_result(result, args.out)
                failed += not result.passed
                print(_summary(result, time.monotonic() - started, path), flush=True)
    return 1 if failed else 0


def _summary(result: Result, seconds: float, path: Path) -> str:
    lines = [f"{result.name}: {result.verdict} ({seconds:.0f} s) -> {path}", f"  {result.figure}"]
    lines += [f"  FAILED: {c.text}" for c in result.checks if not c.ok]
    lines += [f"  target missed: {t.text}" for t in result.targets if not t.ok]
    return "\n".join(lines)


def option(args: argparse.Namespace, name: str, default: Any) -> Any:
    value = getattr(args, name, None)
    return default if value is None else value
