"""The small Zenoh client of a running fleet service: a session of the client options, one
query to its queryables with every answer bounded, and the ``fleet/alarms`` answer decoded.

``armada alarms``, ``ack``, ``forget`` and ``incident`` (``fleet.cli``) ask through it;
importing it imports no Zenoh (a query does).
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Final

from pydantic import TypeAdapter, ValidationError

from armada.contract import payloads
from armada.runtime import zclient
from armada.runtime.display import clean
from fleet.errors import RefusedError, UnreachableError

if TYPE_CHECKING:
    import zenoh

#: How often the querier's matching status is polled while the service is not seen yet.
MATCH_POLL_S = 0.02
#: Replies to one query that are read at most (one per fleet service; a site has one or a
#: few), and the bytes of one: the service's longest, ``fleet/alarms`` with its most rows
#: (``fleet.service.MAX_HISTORY_ROWS``, 1000), is about 0.5 MB. Anyone who may answer the
#: queryable can send more: the rest is refused, said on stderr, never read.
MAX_REPLIES: Final = 16
MAX_REPLY_BYTES: Final = 4 * 1024 * 1024
#: Characters of one error reply that are shown.
MAX_ERROR_CHARS: Final = 500


@contextmanager
def client_session(
    connect: Sequence[str], deadline: float, config_file: Path | None = None
) -> Iterator[zenoh.Session]:
    """A Zenoh client of ``connect``, retried until ``deadline`` (monotonic) while it is down;
    :class:`zclient.ClientConfigError` at once when the options cannot make a config."""
    options = zclient.ClientOptions(tuple(connect), config_file)
    try:
        session = zclient.open_session(options, timeout_s=deadline - time.monotonic())
    except zclient.RouterUnreachableError as exc:
        raise UnreachableError(str(exc)) from exc
    try:
        yield session
    finally:
        session.close()


def ask(
    session: zenoh.Session,
    key: str,
    parameters: dict[str, str],
    deadline: float,
    refused: list[str] | None = None,
    *,
    max_bytes: int = MAX_REPLY_BYTES,
) -> list[bytes]:
    """Every fleet service's answer to one query, at most ``MAX_REPLIES`` of at most
    ``max_bytes`` each (why the others were not read goes to ``refused``);
    UnreachableError when none answers."""
    import zenoh  # noqa: PLC0415

    querier = session.declare_querier(
        key,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=max(0.1, deadline - time.monotonic()),
    )
    try:
        # declarations reach a new client after a moment; the stub says matching_status is a
        # bool, but it is a MatchingStatus object (always truthy): read its .matching
        while not querier.matching_status.matching:  # type: ignore[attr-defined]
            if time.monotonic() >= deadline:
                raise UnreachableError(f"no fleet service answered on {key}")
            time.sleep(MATCH_POLL_S)
        answers: list[bytes] = []
        errors: list[str] = []
        too_many = too_large = 0
        for reply in querier.get(parameters=parameters):
            if reply.ok is not None:
                size = len(reply.ok.payload)  # known before a byte is copied out
                if size > max_bytes:
                    too_large += 1
                elif len(answers) >= MAX_REPLIES:
                    too_many += 1
                else:
                    answers.append(reply.ok.payload.to_bytes())
            elif reply.err is not None and len(errors) < MAX_REPLIES:
                text = bytes(reply.err.payload.to_bytes()[:MAX_ERROR_CHARS])
                errors.append(clean(text.decode(errors="replace")))
    finally:
        querier.undeclare()
    if refused is not None:
        if too_large:
            refused.append(f"{too_large} reply(ies) over {max_bytes} bytes not read")
        if too_many:
            refused.append(f"{too_many} reply(ies) beyond the first {MAX_REPLIES} not read")
    if not answers and errors:
        raise RefusedError("; ".join(errors))
    if not answers and refused:
        raise RefusedError("; ".join(refused))
    if not answers:
        raise UnreachableError(f"no fleet service answered on {key} in time")
    return answers


def first_line(exc: ValueError | RecursionError) -> str:
    """What is wrong with an answer, in one line (pydantic's messages run to many)."""
    if isinstance(exc, ValidationError):
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "the reply"
        return f"{exc.error_count()} error(s), the first at {where}: {first['msg']}"
    return clean(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)


def decode_alarm_list(answer: bytes) -> list[payloads.AlarmEvent]:
    """One ``fleet/alarms`` reply: a JSON list of alarm events, or ValueError saying why not."""
    items = json.loads(answer)
    if not isinstance(items, list):
        raise ValueError(f"not a list of alarms but a JSON {type(items).__name__}")
    return _alarm_list_adapter().validate_python(items)


@functools.cache
def _alarm_list_adapter() -> TypeAdapter[list[payloads.AlarmEvent]]:
    return TypeAdapter(list[payloads.AlarmEvent])
