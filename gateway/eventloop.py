"""The event loop that runs the receive path: uvloop where it is installed.

The gateway wakes once per datagram (50 arms x 200 Hz: 10,000 wake-ups a second, most of
them with one datagram to read), so the loop's own round costs as much as a stage of the
data path: asyncio's loop and selector, written in Python, take about 9-10 µs of CPU per
datagram at 50 arms on the benchmark machine, uvloop's (libuv, in C) about 7, what a bare
``selectors`` loop takes (docs/benchmarks.md, "The event loop"). The loop runs the same
code either way (asyncio's API: ``add_reader``, ``call_soon_threadsafe``, signal handlers).

``[gateway] event_loop`` chooses:

- ``"auto"`` (the default): uvloop when it imports (Linux and macOS, where pip installs it
  with Armada), asyncio's otherwise; the log says which at start;
- ``"uvloop"``: refused when the config is read if uvloop does not import;
- ``"asyncio"``: the standard library's loop.
"""

from __future__ import annotations

import asyncio
import importlib.metadata
import importlib.util
from collections.abc import Callable, Coroutine
from typing import Any, Literal

EventLoopChoice = Literal["auto", "uvloop", "asyncio"]
EventLoopName = Literal["uvloop", "asyncio"]
LoopFactory = Callable[[], asyncio.AbstractEventLoop]


def uvloop_available() -> bool:
    return importlib.util.find_spec("uvloop") is not None


def resolve(choice: EventLoopChoice) -> EventLoopName:
    """The loop ``choice`` runs on this host."""
    if choice == "auto":
        return "uvloop" if uvloop_available() else "asyncio"
    return choice


def loop_factory(choice: EventLoopChoice) -> LoopFactory | None:
    """What makes the loop (``asyncio.Runner(loop_factory=...)``); None: asyncio's own."""
    if resolve(choice) == "uvloop":
        import uvloop  # noqa: PLC0415 - optional: only where it runs

        return uvloop.new_event_loop
    return None


def run(main: Coroutine[Any, Any, None], choice: EventLoopChoice) -> None:
    """``asyncio.run(main)`` on the loop ``choice`` names (``armada gateway``, benchmarks)."""
    with asyncio.Runner(loop_factory=loop_factory(choice)) as runner:
        runner.run(main)


def describe(loop: asyncio.AbstractEventLoop, choice: EventLoopChoice) -> str:
    """``uvloop 0.24.0`` or ``asyncio``: the running ``loop``, and why when ``choice``
    named another (a loop made by whoever embeds the gateway: ``Gateway.run`` is theirs)."""
    if type(loop).__module__.startswith("uvloop"):
        name: EventLoopName = "uvloop"
        text = f"uvloop {importlib.metadata.version('uvloop')}"
    else:
        name, text = "asyncio", "asyncio"
    if choice == "auto" and name == "asyncio" and not uvloop_available():
        return f"{text} (uvloop is not installed)"
    if resolve(choice) != name:
        return (
            f"{text} (the loop it was started on: event_loop = {choice!r} is applied by"
            " armada gateway and GatewayThread)"
        )
    return text
