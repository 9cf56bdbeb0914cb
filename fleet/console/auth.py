"""Who is asking, and whether they may act.

The identity is what the HTTP layer authenticated, through the same exporter-toolkit web
config file as the metrics endpoints (armada/runtime/webconfig.py): the basic-auth user when the
file has ``basic_auth_users`` (then required: no valid password, 401), else the common
name of a verified TLS client certificate, else nobody (anonymous, read-only). Operators
are the identities named in ``[console] operators``; everyone else reads.

A state-changing request is a POST carrying a CSRF token, the HMAC of the identity under a
secret made at each start (a token is good for one identity and one run of the service),
and, when the browser sends one, an ``Origin`` equal to the console's own. Anything else is
403 and changes nothing.

Failed logins are limited per client (its address, as the listener sees it): after
``MAX_FAILED_LOGINS`` basic-auth failures within ``LOGIN_WINDOW_S``, every request of that
client is refused (``LoginsRefusedError``: 429 and ``Retry-After``) for ``LOGIN_LOCKOUT_S``,
before any password is checked (a bcrypt check costs milliseconds of CPU on the alarm
path's machine). A
correct login clears the client's failures. At most ``MAX_LOGIN_CLIENTS`` clients are
remembered (the longest quiet one goes first); a refusal counts in
``armada_fleet_console_logins_refused_total``; each client's refusal and its end are
logged once.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import logging
import math
import secrets
import ssl
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from aiohttp import web

from armada.runtime.webconfig import WebSecurity
from fleet.errors import LoginsRefusedError

_logger = logging.getLogger(__name__)

#: The realm browsers show in their password prompt.
REALM: Final = "armada console"
#: Failed logins of one client within LOGIN_WINDOW_S (from its first) before it is refused.
MAX_FAILED_LOGINS: Final = 5
LOGIN_WINDOW_S: Final = 60.0
#: How long a client is refused (429) once it failed MAX_FAILED_LOGINS times.
LOGIN_LOCKOUT_S: Final = 60.0
#: Clients whose failures are remembered at once (about 100 bytes each).
MAX_LOGIN_CLIENTS: Final = 1024


@dataclass(slots=True)
class _Failures:
    first: float
    count: int = 0
    refused_until: float | None = None


class LoginLimiter:
    """Failed logins per client; refuses a client that failed too often (event loop only)."""

    def __init__(
        self,
        *,
        max_failures: int = MAX_FAILED_LOGINS,
        window_s: float = LOGIN_WINDOW_S,
        lockout_s: float = LOGIN_LOCKOUT_S,
        max_clients: int = MAX_LOGIN_CLIENTS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._max_failures = max_failures
        self._window_s = window_s
        self._lockout_s = lockout_s
        self._max_clients = max_clients
        self._clock = clock
        #: client -> its failures, the longest quiet first
        self._clients: OrderedDict[str, _Failures] = OrderedDict()
        #: requests refused since the start
        self.refused = 0

    def check(self, client: str) -> None:
        """LoginsRefusedError when the client is refused now."""
        now = self._clock()
        self._expire(now)
        found = self._clients.get(client)
        if found is None or found.refused_until is None:
            return
        if now < found.refused_until:
            self.refused += 1
            raise LoginsRefusedError(max(1, math.ceil(found.refused_until - now)))
        del self._clients[client]  # its refusal is over: it starts anew
        _logger.info("console: %s may log in again", client)

    def failed(self, client: str) -> None:
        now = self._clock()
        found = self._clients.get(client)
        if found is None or (now - found.first > self._window_s and found.refused_until is None):
            found = self._clients[client] = _Failures(first=now)
        self._clients.move_to_end(client)
        found.count += 1
        if found.count >= self._max_failures and found.refused_until is None:
            found.refused_until = now + self._lockout_s
            _logger.warning(
                "console: %d failed logins from %s within %g s: refusing it for %g s (429)",
                found.count,
                client,
                self._window_s,
                self._lockout_s,
            )
        while len(self._clients) > self._max_clients:
            self._clients.popitem(last=False)

    def succeeded(self, client: str) -> None:
        self._clients.pop(client, None)

    @property
    def clients(self) -> int:
        return len(self._clients)

    def _expire(self, now: float) -> None:
        """Forget the clients whose window and refusal are over (the longest quiet first)."""
        while self._clients:
            client, oldest = next(iter(self._clients.items()))
            if now - oldest.first <= self._window_s or (
                oldest.refused_until is not None and now < oldest.refused_until
            ):
                return
            del self._clients[client]
            if oldest.refused_until is not None:
                _logger.info("console: %s may log in again", client)


@dataclass(frozen=True)
class Identity:
    """Who a request comes from (``name`` None: anonymous) and whether they may act."""

    name: str | None
    method: str  # "basic", "certificate" or "anonymous"
    operator: bool

    @property
    def shown(self) -> str:
        return self.name or "anonymous"


class Guard:
    """Authenticates requests and makes and checks CSRF tokens."""

    def __init__(
        self,
        security: WebSecurity | None,
        operators: tuple[str, ...],
        *,
        logins: LoginLimiter | None = None,
    ) -> None:
        self._security = security
        self._operators = frozenset(operators)
        self._secret = secrets.token_bytes(32)
        self.logins = logins or LoginLimiter()

    @property
    def tls(self) -> ssl.SSLContext | None:
        return None if self._security is None else self._security.config.tls

    def reloading_tls(self) -> ssl.SSLContext | None:
        """The TLS context to listen with: each handshake takes the web config in force
        (a renewed certificate needs no restart, as on the metrics endpoint)."""
        base = self.tls
        if base is None or self._security is None:
            return base
        security = self._security

        def current(sslobj: ssl.SSLObject, _name: str | None, _ctx: ssl.SSLContext) -> None:
            tls = security.current().tls
            if tls is not None and tls is not sslobj.context:
                sslobj.context = tls

        base.sni_callback = current
        return base

    async def identify(self, request: web.Request) -> Identity | None:
        """The request's identity; None when it must authenticate first (401);
        LoginsRefusedError when its client failed too often (429)."""
        if self._security is None:
            return self._identity(None, "anonymous")
        config = self._security.current()
        if config.auth_required:
            client = request.remote or "unknown"
            self.logins.check(client)  # before any password is checked
            header = request.headers.get("Authorization")
            ok = await asyncio.to_thread(self._security.authorized, config, header)
            if not ok:
                if header:  # a browser's first request, without credentials, is no failure
                    self.logins.failed(client)
                return None
            self.logins.succeeded(client)
            user = _basic_user(header)
            return self._identity(user, "basic")
        common_name = _certificate_name(request)
        if common_name is not None:
            return self._identity(common_name, "certificate")
        return self._identity(None, "anonymous")

    def token(self, identity: Identity) -> str:
        """The CSRF token of this identity in this run."""
        name = (identity.name or "").encode()
        return hmac.new(self._secret, b"csrf\0" + name, hashlib.sha256).hexdigest()

    def allowed(self, request: web.Request, identity: Identity, token: str) -> bool:
        """An operator, with their token, from the console's own origin (if said)."""
        if not identity.operator:
            return False
        if not hmac.compare_digest(token.encode(), self.token(identity).encode()):
            return False
        origin = request.headers.get("Origin")
        if origin is None or origin == "null":
            return origin is None  # "null": a sandboxed or file:// page
        return origin == f"{request.scheme}://{request.host}"

    def _identity(self, name: str | None, method: str) -> Identity:
        return Identity(name, method, name is not None and name in self._operators)


def _basic_user(header: str | None) -> str | None:
    from armada.runtime.webconfig import basic_credentials  # noqa: PLC0415 - its one parser

    credentials = basic_credentials(header)
    return credentials[0] if credentials else None


def _certificate_name(request: web.Request) -> str | None:
    """The CN of the verified client certificate, if the client gave one."""
    transport = request.transport
    if transport is None:
        return None
    ssl_object = transport.get_extra_info("ssl_object")
    if ssl_object is None:
        return None
    certificate = ssl_object.getpeercert()
    if not certificate:  # none given, or not verified (getpeercert is {} then)
        return None
    for rdn in certificate.get("subject", ()):
        for key, value in rdn:
            if key == "commonName" and isinstance(value, str) and value.isprintable():
                return value[:64]
    return None
