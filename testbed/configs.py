"""The tests' one config writer: a config as nested dicts, written as a TOML file.

Tables nest (``{"rules": {"limits": {...}}}`` is ``[rules.limits]``), a list of dicts is an
array of tables (``[[arms]]``). What the file says is read back and compared, so a config a
test meant is the config the program gets.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import tomli_w


def toml_text(raw: Mapping[str, Any]) -> str:
    text = tomli_w.dumps(raw)
    if tomllib.loads(text) != raw:
        raise AssertionError(f"TOML does not carry this config as it is: {raw!r}")
    return text


def write_toml(path: Path, raw: Mapping[str, Any]) -> Path:
    """``raw`` as TOML at ``path``; ``path``."""
    path.write_text(toml_text(raw))
    return path
