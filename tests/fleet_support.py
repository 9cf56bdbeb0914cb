"""Shared pieces of the fleet tests: an ``armada router`` process, Zenoh clients, fleet configs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO

import zenoh

ARMADA = [sys.executable, "-m", "armada.cli"]
REPO = Path(__file__).resolve().parents[1]
#: How long a process gets to print its first line / to exit after a signal.
START_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 2.0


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

    def __init__(self, args: Sequence[str], *, env: dict[str, str] | None = None) -> None:
        self.args = [*ARMADA, *args]
        self.proc = subprocess.Popen(
            self.args,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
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


class RouterProcess(ArmadaProcess):
    """``armada router`` listening on ``tcp/127.0.0.1:<port>``."""

    def __init__(self, port: int, *extra: str) -> None:
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        super().__init__(["router", "--listen", self.endpoint, *extra])
        self.banner = self.stdout.wait_for("listening on")


@contextmanager
def router_process(port: int, *extra: str) -> Iterator[RouterProcess]:
    router = RouterProcess(port, *extra)
    try:
        yield router
    finally:
        router.kill()


def client_conf(*endpoints: str, mode: str = "client") -> zenoh.Config:
    """A client (or peer) of explicit endpoints; multicast scouting off, listens nowhere."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
    conf.insert_json5("listen/endpoints", "[]")
    return conf


def open_client(*endpoints: str, timeout_s: float = 10.0) -> zenoh.Session:
    """A client session, retried while the router is not up yet."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(client_conf(*endpoints))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@contextmanager
def zenoh_clients(*endpoints: str, count: int = 1) -> Iterator[list[zenoh.Session]]:
    sessions: list[zenoh.Session] = []
    try:
        for _ in range(count):
            sessions.append(open_client(*endpoints))
        yield sessions
    finally:
        for session in sessions:
            session.close()
