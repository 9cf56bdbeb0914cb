"""The tests' one process runner: an ``armada <command>`` child with its output collected,
waited on by the lines it prints, and the ``armada router`` on a loopback port."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import IO

from testbed.gateway import free_tcp_port
from testbed.paths import REPO

#: The ``armada`` command, run from this checkout's interpreter.
ARMADA = [sys.executable, "-m", "armada.tools.cli"]
#: How long a process may take to say it is up (a loaded 2-core machine, tests in parallel).
START_TIMEOUT_S = 30.0
#: How long a process gets to exit after a signal before the test fails: a deadline for a
#: clean exit on a loaded machine. How fast a program stops is checked where that is the
#: subject, against its own bound (test_fleet_cli's and test_gateway_cli's "within 2 s",
#: test_router's signals).
STOP_TIMEOUT_S = 10.0


def run_armada(*args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    """``armada <args>`` to completion, output captured."""
    return subprocess.run(
        [*ARMADA, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s, check=False
    )


class LineReader:
    """Collects a process's output lines on a thread, so a test can wait for one."""

    def __init__(self, stream: IO[str]) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    def wait_for(self, text: str, timeout_s: float = START_TIMEOUT_S) -> str:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.lines:
                    if text in line:
                        return line
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no line with {text!r} in {timeout_s}s: {self.lines}")
                self._cond.wait(left)

    def text(self) -> str:
        with self._cond:
            return "\n".join(self.lines)


class ArmadaProcess:
    """An ``armada <command> ...`` child process with its stdout and stderr collected."""

    def __init__(
        self,
        args: Sequence[str],
        *,
        env: dict[str, str] | None = None,
        max_file_bytes: int | None = None,
    ) -> None:
        """``max_file_bytes``: RLIMIT_FSIZE of the child, a disk that fills up (Python
        ignores SIGXFSZ, so a write beyond it fails with EFBIG)."""
        self.args = [*ARMADA, *args]

        def limit() -> None:
            if max_file_bytes is not None:
                resource.setrlimit(resource.RLIMIT_FSIZE, (max_file_bytes, max_file_bytes))

        self.proc = subprocess.Popen(
            self.args,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
            preexec_fn=limit if max_file_bytes is not None else None,  # noqa: PLW1509
        )
        assert self.proc.stdout is not None and self.proc.stderr is not None
        self.stdout = LineReader(self.proc.stdout)
        self.stderr = LineReader(self.proc.stderr)

    def stop(self, sig: signal.Signals = signal.SIGTERM, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """Send ``sig`` and wait; the exit status. Fails if it does not exit in time."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(
                f"{self.args} did not exit within {timeout_s}s of {sig.name}"
            ) from None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


def wait_for_line(
    process: ArmadaProcess, text: str, timeout_s: float, *, stdout: bool = False
) -> str:
    """The first line with ``text`` (stderr, or stdout); fails at once if the process exits
    first, and the error says how it ended."""
    reader = process.stdout if stdout else process.stderr
    deadline = time.monotonic() + timeout_s
    while True:
        exited = process.proc.poll() is not None
        try:
            return reader.wait_for(text, 0.25 if not exited else 0.5)
        except AssertionError:
            if exited or time.monotonic() > deadline:
                break
    code = process.proc.poll()
    tail = "\n".join(process.stderr.lines[-15:])
    raise AssertionError(
        f"{' '.join(process.args[2:4])}: no {text!r} within {timeout_s:g}s "
        f"({'running' if code is None else f'exit {code}'}); stderr:\n{tail}"
    )


class RouterProcess(ArmadaProcess):
    """``armada router`` listening on ``tcp/127.0.0.1:<port>`` (a free port by default);
    ``extra`` are more of its options. Waits until it listens unless ``wait`` is false
    (then :meth:`wait_ready` does, so that other processes can start meanwhile)."""

    def __init__(self, port: int | None = None, *extra: str, wait: bool = True) -> None:
        self.port = port or free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.banner = ""
        super().__init__(["router", "--listen", self.endpoint, *extra])
        if wait:
            try:
                self.wait_ready()
            except BaseException:
                self.kill()
                raise

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> None:
        self.banner = wait_for_line(self, "listening on", timeout_s, stdout=True)


@contextmanager
def router_process(port: int | None = None, *extra: str) -> Iterator[RouterProcess]:
    """A listening :class:`RouterProcess`, killed at the end."""
    router = RouterProcess(port, *extra)
    try:
        yield router
    finally:
        router.kill()
