"""Armada: telemetry gateway and fleet monitor for RealMan robot arms."""

__version__ = "0.1.0"
