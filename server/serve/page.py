"""The browser viewer's page, served on the stream's own port.

``serve(..., process_request=PageServer())``: websockets calls this for
every request before its opening handshake.  A WebSocket upgrade goes on to
the stream as before; a plain ``GET`` gets a file of the built page
(``client/web/dist``, package data of ``flatcloud.client``), so
``http://HOST:PORT/`` (or ``https://`` when the stream has TLS) is the
viewer and the page opens ``ws(s)://HOST:PORT/`` back.  Only the files of the
bundle are served, by exact name: no directory listings, no path outside it,
nothing fetched from anywhere else (the page's policy says so to the browser).
"""

from __future__ import annotations

import posixpath
import re
from importlib import resources
from importlib.resources.abc import Traversable
from urllib.parse import unquote

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

#: Where the built page lives (``make web`` builds it: npm ci, then the bundler).
PAGE_PACKAGE, PAGE_DIR = "flatcloud.client", "web/dist"
INDEX = "index.html"
CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".map": "application/json",
    ".json": "application/json",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    ".ico": "image/x-icon",
}
#: The page runs only its own script (protobufjs compiles its codecs with Function, hash-wasm its WebAssembly)
#: and talks only to this server: its WebSocket is named by the Host the page was fetched from.
POLICY = ("default-src 'none'; script-src 'self' 'unsafe-eval' 'wasm-unsafe-eval'; style-src 'self'; img-src 'self' data:; "
          "connect-src {connect}; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
MAX_PATH_CHARS = 256
#: A Host header the policy may name: a DNS name or IPv4 address, or a bracketed IPv6 one, and a port.
_HOST = re.compile(r"(?:[A-Za-z0-9](?:[A-Za-z0-9.-]{0,251}[A-Za-z0-9])?|\[[0-9A-Fa-f:.]{2,45}\])(?::[0-9]{1,5})?")


def policy(host: str | None) -> str:
    """The page's Content-Security-Policy: WebSockets to ``host`` (the request's Host) only; with no Host a
    policy can trust, 'self' alone (which CSP 3 browsers extend to ws:/wss: of the same host)."""
    connect = "'self'"
    if host is not None and _HOST.fullmatch(host):
        connect = f"'self' ws://{host} wss://{host}"
    return POLICY.format(connect=connect)


def page_root() -> Traversable:
    return resources.files(PAGE_PACKAGE).joinpath(PAGE_DIR)


def resolve(path: str, root: Traversable | None = None) -> Traversable | None:
    """The bundle's file for a request path (``/`` is the index), or None: unknown, or not a plain name inside it."""
    root = page_root() if root is None else root
    path = path.split("?", 1)[0].split("#", 1)[0]
    if len(path) > MAX_PATH_CHARS or not path.startswith("/"):
        return None
    name = unquote(path)
    if name == "/":
        name = "/" + INDEX
    parts = name[1:].split("/")
    # refuse traversal and anything odd before touching the file system: "..", ".", empty
    # segments, backslashes, NUL, hidden files; and a path that normalises to something else
    if any(p in ("", ".", "..") or p.startswith(".") or "\\" in p or "\0" in p for p in parts):
        return None
    if posixpath.normpath(name) != name:
        return None
    node = root
    for p in parts:
        node = node.joinpath(p)
    return node if node.is_file() else None


def _response(status: int, reason: str, body: bytes, content_type: str, host: str | None = None) -> Response:
    headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(body))),
                       ("Cache-Control", "no-cache"), ("X-Content-Type-Options", "nosniff"),
                       ("Content-Security-Policy", policy(host)), ("Referrer-Policy", "no-referrer"),
                       ("Connection", "close")])
    return Response(status, reason, headers, body)


def respond(path: str, root: Traversable | None = None, host: str | None = None) -> Response:
    """The HTTP response for a plain GET of ``path`` (``host``: the request's Host header)."""
    root = page_root() if root is None else root
    if not root.joinpath(INDEX).is_file():
        return _response(503, "Service Unavailable",
                         b"the browser viewer is not built into this installation (run: make web)\n", "text/plain; charset=utf-8")
    node = resolve(path, root)
    if node is None:
        return _response(404, "Not Found", b"not part of the viewer page; the page is at /\n", "text/plain; charset=utf-8")
    suffix = posixpath.splitext(node.name)[1].lower()
    return _response(200, "OK", node.read_bytes(), CONTENT_TYPES.get(suffix, "application/octet-stream"), host)


def is_websocket(request: Request) -> bool:
    return "websocket" in request.headers.get("Upgrade", "").lower()


class PageServer:
    """websockets' ``process_request`` hook: None lets a WebSocket handshake go on; any other request gets the page,
    within a per-address budget (``PAGE_GETS_PER_S``, burst ``PAGE_GET_BURST``; past it 429 and Retry-After)."""

    def __init__(self, root: Traversable | None = None, stats=None, clock=None) -> None:
        import time

        from flatcloud.proto.limits import PAGE_BUDGET_ADDRESSES, PAGE_GET_BURST, PAGE_GETS_PER_S
        from flatcloud.server.serve.budget import KeyedBuckets

        self.root, self.stats = root, stats
        self.budget = KeyedBuckets(PAGE_GETS_PER_S, PAGE_GET_BURST, PAGE_BUDGET_ADDRESSES, clock or time.monotonic)

    def __call__(self, connection: ServerConnection, request: Request) -> Response | None:
        if is_websocket(request):
            return None
        peer = connection.remote_address[0] if connection.remote_address else "?"
        if not self.budget.take(peer):
            if self.stats is not None:
                self.stats.reject("page_rate")
            response = _response(429, "Too Many Requests", b"too many requests for the viewer page from this address; "
                                 b"try again in a second\n", "text/plain; charset=utf-8")
            response.headers["Retry-After"] = "1"
            return response
        return respond(request.path, self.root, host=request.headers.get("Host"))
