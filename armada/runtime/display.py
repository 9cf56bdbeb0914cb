"""Text and times from the bus, made safe to show to an operator.

Anything on the bus can reach ``armada watch`` and ``armada alarms``: a controller's
``status`` string goes through the gateway unchanged, and any peer (on an open bus) can
answer ``fleet/alarms``. So what the tools print of it is passed through :func:`clean`
(terminal escapes and other control characters are shown as visible ``\\x1b``-style
escapes, never sent to the terminal; over-long text is cut) and times through
:func:`clock_text` / :func:`date_time_text` (a time that is not finite or is absurd is
shown ``?`` instead of raising). The rich view never parses markup from the bus: its
cells are :class:`rich.text.Text` of cleaned strings (``armada.tools.watch_board.render``).
"""

from __future__ import annotations

import math
import re
from datetime import datetime
from typing import Final

#: Characters a terminal acts on instead of showing: C0 and C1 controls (ESC starts every
#: escape sequence, CSI is U+009B), DEL, and the invisible format characters that reorder or
#: hide text (bidirectional overrides and isolates, zero-width characters, line and
#: paragraph separators, the BOM, interlinear annotations).
_UNSAFE: Final = re.compile(
    "[\x00-\x1f\x7f-\x9f\u00ad\u061c\u180e\u200b-\u200f\u2028-\u202e\u2060-\u206f\ufeff"
    "\ufff9-\ufffb]"
)
#: One text field (a status, an alarm's text, an id) is shown up to this many characters;
#: the rest is cut and marked, so one field cannot push the others off the screen.
MAX_FIELD_CHARS: Final = 200
#: The times shown lie between the Unix epoch and this (2100-01-01 UTC); outside it, or
#: not finite, a time is shown as ``UNKNOWN_TIME``. ``datetime`` raises on 1e300 or NaN.
LATEST_SHOWN_TS: Final = 4_102_444_800.0
UNKNOWN_TIME: Final = "?"
_CUT_MARK: Final = "…"


def _escape(match: re.Match[str]) -> str:
    code = ord(match[0])
    return f"\\x{code:02x}" if code <= 0xFF else f"\\u{code:04x}"


def clean(text: str, limit: int = MAX_FIELD_CHARS) -> str:
    """``text`` with every control or invisible format character shown as an escape
    (``\\x1b``, ``\\u202e``), cut to ``limit`` characters."""
    if len(text) > limit:
        text = text[: limit - 1] + _CUT_MARK
    return _UNSAFE.sub(_escape, text)


def _shown(ts: float | None) -> datetime | None:
    if ts is None or not math.isfinite(ts) or not 0.0 <= ts < LATEST_SHOWN_TS:
        return None
    return datetime.fromtimestamp(ts)


def clock_text(ts: float) -> str:
    """``HH:MM:SS`` local time, or ``?`` for a time that cannot be one."""
    moment = _shown(ts)
    return UNKNOWN_TIME if moment is None else moment.strftime("%H:%M:%S")


def date_time_text(ts: float | None) -> str:
    """``YYYY-MM-DD HH:MM:SS`` local time, ``-`` for none, ``?`` for one that cannot be."""
    if ts is None:
        return "-"
    moment = _shown(ts)
    return UNKNOWN_TIME if moment is None else moment.strftime("%Y-%m-%d %H:%M:%S")
