"""Who may use the alignment app, and where it listens.

The app can overwrite alignment.json and model.ply, so only the person who started it may drive
it. As Jupyter does, `enroll align` makes a random session token and prints it in the link
(`http://127.0.0.1:8080/?token=...`). Every HTTP request and websocket handshake must carry the
token, in the query or in the cookie the page's first load sets (the browser's websocket cannot
send a query of its own: viser's client strips it), and a browser's websocket must come from the
page's own origin, so a web page open elsewhere in the browser cannot connect (cross-site
websocket hijacking). A client refused gets an HTTP 403 at the handshake: no state, no buttons.

viser (1.1) has no hook for this: its `infra.WebsockServer` passes its own `process_request` (the
static file server) to `websockets.asyncio.server.serve` inside the server thread. `viser_server`
wraps that one call while the server starts, and fails loudly if viser no longer makes it.
"""

from __future__ import annotations

import errno
import hmac
import http
import ipaddress
import secrets
import socket
import threading
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from http.cookies import CookieError, SimpleCookie
from typing import Any, Iterator
from urllib.parse import parse_qs, urlsplit

import viser
import websockets.asyncio.server as ws_server
from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from enroll.errors import EnrollError, InvalidInputError

LOOPBACK_NAMES = ("localhost",)

ProcessRequest = Callable[[ServerConnection, Request], Any]


# ---------------------------------------------------------------- where it listens


@dataclass(frozen=True)
class Address:
    """Where the app listens. loopback: every address `host` resolves to is this machine's own
    (127.0.0.0/8, ::1), so no other machine can connect."""

    host: str
    port: int
    loopback: bool


def check_address(host: str, port: int) -> Address:
    """Validate host and port and check that they can be bound (viser would silently take the
    next free port instead); EnrollError in one line otherwise."""
    if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port <= 65535:
        raise InvalidInputError(f"--port {port} is not a port: give 1-65535 (0: any free port)")
    if not host.strip():
        raise InvalidInputError(
            "--host is empty, which binds every network interface: give 127.0.0.1 (this machine "
            "only) or, to mean every interface, say so with --host 0.0.0.0"
        )
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        reason = getattr(e, "strerror", None) or str(e)
        raise InvalidInputError(
            f"--host {host!r} does not resolve ({reason}): give an address of this machine, "
            "e.g. 127.0.0.1"
        ) from e
    for family, type_, proto, _, sockaddr in infos:
        with socket.socket(family, type_, proto) as s:
            # as the server will: a port left in TIME_WAIT by a stopped server is free
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(sockaddr)
            except OSError as e:
                if e.errno == errno.EADDRINUSE:
                    raise EnrollError(
                        f"port {port} on {host} is in use ({e.strerror}): pass another --port"
                    ) from e
                raise EnrollError(f"cannot listen on {host}:{port}: {e.strerror}") from e
    loopback = all(ipaddress.ip_address(i[4][0].split("%")[0]).is_loopback for i in infos)
    return Address(host, port, loopback)


def exposure_warning(address: Address) -> str | None:
    """What binding beyond this machine risks (None on loopback), for the CLI to print."""
    if address.loopback:
        return None
    return (
        f"--host {address.host} makes the app reachable from other machines: anyone on the "
        "network who sees the link (its token) can move, save and overwrite this object's "
        "alignment.json and model.ply, over plain HTTP. Prefer the default 127.0.0.1 and an SSH "
        "tunnel (ssh -L 8080:127.0.0.1:8080 this-machine)"
    )


# ---------------------------------------------------------------- who may connect


def _forbidden(text: str) -> Response:
    body = (text + "\n").encode()
    headers = Headers(
        [
            ("Connection", "close"),
            ("Content-Length", str(len(body))),
            ("Content-Type", "text/plain; charset=utf-8"),
        ]
    )
    return Response(http.HTTPStatus.FORBIDDEN, "Forbidden", headers, body)


def _is_loopback_name(hostname: str) -> bool:
    if hostname.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(hostname.strip("[]")).is_loopback
    except ValueError:
        return False


class Gate:
    """The check in front of viser's server: the token, the Origin, the Host."""

    def __init__(self, token: str, loopback: bool) -> None:
        self.token = token
        # on loopback, a Host header naming another machine is a DNS-rebinding page
        self.loopback = loopback

    @staticmethod
    def cookie_name(port: int) -> str:
        # cookies are per host, not per port: two apps on one machine must not share one
        return f"enroll-align-{port}"

    def _token_of(self, request: Request, port: int) -> str | None:
        query = parse_qs(urlsplit(request.path).query)
        if query.get("token"):
            return query["token"][0]
        try:
            jar = SimpleCookie(request.headers.get("Cookie", ""))
        except CookieError:
            return None
        morsel = jar.get(self.cookie_name(port))
        return morsel.value if morsel is not None else None

    def refusal(self, request: Request, port: int) -> str | None:
        """Why `request` (an HTTP request or websocket handshake to our `port`) is refused, or
        None to let it through."""
        host = request.headers.get("Host", "")
        try:
            named = urlsplit("//" + host)
            named_port = named.port or 80  # a browser leaves out port 80
        except ValueError:
            return f"Host {host!r} is not this app's address"
        if named_port != port or (self.loopback and not _is_loopback_name(named.hostname or "")):
            return f"Host {host!r} is not this app's address"
        origin = request.headers.get("Origin")
        # browsers always send Origin on a websocket; it must be the page's own host:port
        if origin is not None and origin.lower() != f"http://{host}".lower():
            return f"Origin {origin!r} is not this app's page: other sites may not connect"
        given = self._token_of(request, port)
        if given is None or not hmac.compare_digest(given.encode(), self.token.encode()):
            return "open the link enroll align printed (with its ?token=...)"
        return None

    def wrap(self, inner: ProcessRequest | None) -> ProcessRequest:
        """A `process_request` that refuses what `refusal` refuses, then runs `inner` (viser's
        file server), and hands the browser the token as a cookie for its websocket."""

        def process_request(connection: ServerConnection, request: Request) -> Any:
            port = int(connection.local_address[1])
            why = self.refusal(request, port)
            if why is not None:
                return _forbidden(why)
            response = inner(connection, request) if inner is not None else None
            if response is not None and "token" in parse_qs(urlsplit(request.path).query):
                # HttpOnly: no script reads it; SameSite=Strict: no other site's page sends it
                response.headers["Set-Cookie"] = (
                    f"{self.cookie_name(port)}={self.token}; Path=/; HttpOnly; SameSite=Strict"
                )
            return response

        return process_request


_PATCH_LOCK = threading.Lock()


@contextmanager
def _gated_serve(gate: Gate) -> Iterator[list[int]]:
    """While the block runs, `websockets.asyncio.server.serve` (the one call viser's server thread
    makes to accept connections) gets `gate` in front of its `process_request`. Yields a list that
    counts the calls, so the caller can tell that the gate is really in place."""
    calls: list[int] = []
    original = ws_server.serve

    def serve(*args: Any, process_request: ProcessRequest | None = None, **kwargs: Any) -> Any:
        calls.append(1)
        return original(*args, process_request=gate.wrap(process_request), **kwargs)

    with _PATCH_LOCK:
        ws_server.serve = serve  # type: ignore[misc, assignment]
        try:
            yield calls
        finally:
            ws_server.serve = original  # type: ignore[misc]


def viser_server(gate: Gate, host: str, port: int) -> viser.ViserServer:
    """A started `viser.ViserServer` on host:port that only lets through what `gate` allows.

    ViserServer starts its server thread and waits until it listens, so the patch of `serve` is
    needed only while it is constructed."""
    with _gated_serve(gate) as calls:
        server = viser.ViserServer(host=host, port=port, verbose=False)
    if not calls:
        server.stop()
        raise RuntimeError(
            f"viser {viser.__version__} no longer calls websockets.asyncio.server.serve: "
            "enroll.align.access cannot guard its connections"
        )
    return server


def new_token() -> str:
    return secrets.token_urlsafe(32)


__all__ = [
    "Address",
    "Gate",
    "check_address",
    "exposure_warning",
    "new_token",
    "viser_server",
]
