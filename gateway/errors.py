"""Errors of the gateway: one base class and leaves that carry the facts."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from armada.errors import ArmadaError


class GatewayError(ArmadaError):
    """Base class of every error the gateway raises on purpose."""


@dataclass(frozen=True)
class ConfigProblem:
    """One thing wrong with a configuration.

    ``key`` is the dotted path of the offending setting (``arms[1].id``), or ``""`` when
    the problem concerns the whole file (unreadable, not TOML).
    """

    key: str
    problem: str

    def __str__(self) -> str:
        return f"{self.key}: {self.problem}" if self.key else self.problem


class ConfigError(GatewayError):
    """The configuration cannot be used; lists every problem found, one per line.

    ``str(err)`` is ``"<source>: <key>: <problem>"`` for each problem (the ``<key>: ``
    part is left out for whole-file problems). ``key`` and ``problem`` are those of the
    first problem; ``problems`` holds them all.
    """

    def __init__(self, source: str, problems: Sequence[ConfigProblem]) -> None:
        if not problems:
            raise ValueError("ConfigError needs at least one problem")
        self.source = source
        self.problems: tuple[ConfigProblem, ...] = tuple(problems)
        super().__init__("\n".join(f"{source}: {p}" for p in self.problems))

    @classmethod
    def single(cls, source: str, key: str, problem: str) -> ConfigError:
        """A ConfigError with exactly one problem."""
        return cls(source, [ConfigProblem(key, problem)])

    @property
    def key(self) -> str:
        """Dotted path of the first problem's setting, ``""`` for the whole file."""
        return self.problems[0].key

    @property
    def problem(self) -> str:
        """What is wrong with the first problem's setting."""
        return self.problems[0].problem


class MetricsListenError(GatewayError):
    """The Prometheus exporter cannot listen on ``[metrics] listen``."""

    def __init__(self, host: str, port: int, reason: str) -> None:
        super().__init__(f"cannot serve metrics on {host}:{port}: {reason} (see [metrics] listen)")
        self.host = host
        self.port = port
        self.reason = reason
