"""The status page: a tiny HTTP server (stdlib) with a self-contained HTML page and a JSON API.

It is hosted inside the coordinator actor (runtime/ray_actors.py) and binds to 127.0.0.1
unless configured otherwise. No external assets: the page draws its charts as inline SVG from
`/api/status`, so it works on a machine with no network.
"""

from __future__ import annotations

import hmac
import importlib.resources
import ipaddress
import json
import math
import socket
import threading
import time
import urllib.parse
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from poaql_dist import metric_names as mn
from poaql_dist.errors import UserError
from poaql_dist.metric_names import METRICS

# (metrics key, chart title, unit of the y axis: the metric's, metric_names.py). x is the
# run's wall-clock time in minutes.
CHARTS: tuple[tuple[str, str, str], ...] = tuple(
    (key, title, METRICS[key].unit)
    for key, title in (
        (mn.ENV_STEPS_PER_S, "env steps / s"),
        (mn.AGENT_STEPS_PER_S, "agent steps / s"),
        (mn.UPDATES_PER_S, "updates / s"),
        (mn.REPLAY_RATIO, "replay ratio (drawn / inserted)"),
        (mn.POLICY_LAG, "policy lag (versions)"),
        (mn.LOSS, "loss"),
        (mn.EPSILON, "epsilon"),
        (mn.EVAL_SOC, "eval sum of costs"),
        (mn.EVAL_COMPLETE_RATE, "eval complete rate"),
        (mn.EVAL_SUCCESS_RATE, "eval success rate"),
        (mn.EVAL_THROUGHPUT, "eval throughput"),
        (mn.REPLAY_EGO, "replay size (egoistic)"),
    )
)

# The page, an asset of this package: its script fetches api/status and draws CHARTS.
PAGE = (
    importlib.resources.files("poaql_dist.status").joinpath("page.html").read_text(encoding="utf-8")
)


def _json_body(status: dict[str, Any]) -> bytes:
    """The status as JSON (NaN -> null), with <, > and & as \\u escapes: the same data, but
    no markup even where something ignores the content type."""
    text = json.dumps(_clean(status))
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026").encode()


def _clean(value: Any) -> Any:
    """JSON without NaN (browsers reject it): NaN and inf become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


class _Budget:
    """A request's reader that hands out at most `budget` bytes (request line and headers: a
    status page takes no bodies), then reads as end of input and sets `exhausted`."""

    def __init__(self, raw: Any, budget: int) -> None:
        self.raw, self.budget = raw, budget
        self.exhausted = False
        self.eof = False  # the client stopped before the blank line that ends the headers

    def readline(self, limit: int = -1) -> bytes:
        if self.budget <= 0:
            self.exhausted = True
            return b""
        line: bytes = self.raw.readline(self.budget if limit < 0 else min(limit, self.budget))
        self.budget -= len(line)
        self.eof = not line.endswith(b"\n")
        return line

    def read(self, n: int = -1) -> bytes:
        return b""  # no request bodies

    def close(self) -> None:
        self.raw.close()


def ensure_port_free(host: str, port: int) -> None:
    """Raise a one-line UserError when `host:port` cannot be bound (another run's status page
    holds it, most often). The page binds inside the coordinator actor, where a failed bind
    would reach the user as a Ray actor traceback; the coordinator is pinned to the driver's
    node, so the driver can try the same bind first. Port 0 (any free port) always binds."""
    if port == 0:
        return
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
        with socket.socket(family, kind, proto) as probe:
            # As the server will: an old socket in TIME_WAIT does not block it.
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind(address)
    except OSError as exc:
        raise UserError(
            f"runtime.dashboard_port: cannot bind the status page to {host}:{port} "
            f"({exc.strerror or exc}); set runtime.dashboard_port=0 to take a free port"
        ) from None


class _Server(ThreadingHTTPServer):
    """One thread per connection, at most `max_connections` at once (a connection over the cap
    is closed at once), each closed `deadline_s` after it opened whatever it still sends (a
    slowloris trickle); handler errors stay out of the run's terminal."""

    daemon_threads = True

    def __init__(
        self, address: tuple[str, int], handler: Any, max_connections: int, deadline_s: float
    ) -> None:
        super().__init__(address, handler)
        self.slots = threading.BoundedSemaphore(max_connections)
        self.deadline_s = deadline_s
        self.open: dict[socket.socket, float] = {}
        self.open_lock = threading.Lock()
        self.errors = 0

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self.slots.acquire(blocking=False):
            self.shutdown_request(request)
            return
        with self.open_lock:
            self.open[request] = time.monotonic() + self.deadline_s
        try:
            super().process_request(request, client_address)
        except BaseException:  # no thread started: give the slot back
            self._done(request)
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._done(request)

    def _done(self, request: Any) -> None:
        with self.open_lock:
            if self.open.pop(request, None) is None:
                return
        self.slots.release()

    def service_actions(self) -> None:
        """Called by serve_forever every poll (0.5 s): cut connections past their deadline."""
        now = time.monotonic()
        with self.open_lock:
            late = [r for r, deadline in self.open.items() if deadline < now]
        for request in late:
            try:
                request.shutdown(socket.SHUT_RDWR)  # the handler's blocked read returns
            except OSError:
                pass

    def handle_error(self, request: Any, client_address: Any) -> None:
        self.errors += 1  # a client that vanished mid-reply, garbage on the socket: not ours


LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})


def _host_port(value: str) -> tuple[str, int | None] | None:
    """`name`, `name:port`, `[v6]` or `[v6]:port` -> (lower-case name, port or None)."""
    value = value.strip()
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return None
        name, rest = value[1:end], value[end + 1 :]
        if rest and not rest.startswith(":"):
            return None
        port_text = rest[1:] if rest else ""
    elif value.count(":") == 1:
        name, port_text = value.split(":")
    elif ":" in value:
        return None  # a bare IPv6 address must be bracketed
    else:
        name, port_text = value, ""
    if port_text and not (port_text.isdigit() and len(port_text) <= 5):
        return None
    name = name.lower().rstrip(".")
    if not name:
        return None
    return name, int(port_text) if port_text else None


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


class HostCheck:
    """Which Host headers the status page answers (DNS rebinding: a page of evil.example whose
    name resolves to 127.0.0.1 reaches the server with `Host: evil.example`).

    Accepted: the bound address with the bound port; bound to a loopback address, also
    localhost / 127.0.0.1 / [::1] with any port (a loopback name cannot be rebound, and SSH
    tunnels, deploy/README.md, change the port); bound to a wildcard (0.0.0.0, ::), any IP
    literal and the machine's own name with the bound port; plus `extra` names with the bound
    port. Everything else is refused with 421.
    """

    def __init__(self, host: str, port: int, extra: tuple[str, ...] = ()) -> None:
        self.port = port
        bound = host.lower().strip("[]")
        try:
            ip = ipaddress.ip_address(bound)
            self.loopback, self.wildcard = ip.is_loopback, ip.is_unspecified
        except ValueError:  # bound by name (`localhost`)
            self.loopback, self.wildcard = bound == "localhost", False
        self.names = {bound, *(e.lower().rstrip(".") for e in extra)}
        if self.wildcard:
            self.names.update({socket.gethostname().lower(), socket.getfqdn().lower()})

    def allows(self, header: str | None) -> bool:
        parsed = _host_port(header) if header else None
        if parsed is None:
            return False
        name, port = parsed
        if self.loopback and name in LOOPBACK_NAMES:
            return True
        port_ok = (port or 80) == self.port
        if self.wildcard and (_is_ip(name) or name in LOOPBACK_NAMES):
            return port_ok
        return port_ok and name in self.names


class ClientCheck:
    """Which peers the status page answers: `allowed` networks ("10.0.0.0/8", "127.0.0.1"),
    or, when none are given, loopback peers only on a loopback bind (the socket already
    refuses others; this holds if a bind by name resolves wider) and any peer otherwise.
    Others get 403."""

    def __init__(self, host: str, allowed: tuple[str, ...] = ()) -> None:
        self.networks = [ipaddress.ip_network(a, strict=False) for a in allowed]
        if not self.networks and HostCheck(host, 0).loopback:
            self.networks = [ipaddress.ip_network("127.0.0.0/8"), ipaddress.ip_network("::1")]

    def allows(self, peer: str) -> bool:
        if not self.networks:
            return True
        try:
            ip = ipaddress.ip_address(peer.split("%")[0])
        except ValueError:
            return False
        if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
            ip = ip.ipv4_mapped
        return any(ip.version == n.version and ip in n for n in self.networks)


def token_of(path: str, authorization: str | None) -> str | None:
    """The token a request carries: `Authorization: Bearer T`, else `?token=T`."""
    if authorization and authorization.lower().startswith("bearer "):
        return authorization[7:].strip()
    query = urllib.parse.urlsplit(path).query
    values = urllib.parse.parse_qs(query, keep_blank_values=True).get("token")
    return values[0] if values else None


MAX_REQUEST_BYTES = 16 * 1024
"""Request line plus headers; a browser's GET needs well under 2 KiB."""


ROUTES = ("/", "/index.html", "/api/status", "/api/status/")
"""Every path the status page answers (a query string is ignored); anything else is 404."""


class StatusServer:
    """Serves `/` (the page) and `/api/status` (JSON from `get_status()`) in a thread.

    Nothing else: no files, no other methods than GET (501), no peer outside
    `allowed_clients` (403, see `ClientCheck`), no Host but the bound one (421, see
    `HostCheck`), with a `token` no request without it (403: `Authorization: Bearer T` or
    `?token=T`, which the page passes on), no request over 16 KiB (431); these hold on every
    route, unknown paths included. A connection gets `request_timeout_s` per read and twice
    that in all, and at most `max_connections` are served at once.
    """

    def __init__(
        self,
        get_status: Callable[[], dict[str, Any]],
        host: str = "127.0.0.1",
        port: int = 0,
        allowed_hosts: tuple[str, ...] = (),
        request_timeout_s: float = 5.0,
        max_connections: int = 32,
        token: str | None = None,
        allowed_clients: tuple[str, ...] = (),
    ) -> None:
        clients = ClientCheck(host, allowed_clients)
        self.token = token
        expected = token.encode() if token else None
        page = PAGE.replace("__CHARTS__", json.dumps([list(c) for c in CHARTS])).encode()
        checks: list[HostCheck] = []  # set once the socket is bound (port 0 picks one)

        class Handler(BaseHTTPRequestHandler):
            timeout = request_timeout_s  # per read of the socket

            def setup(self) -> None:
                super().setup()
                self.rfile = _Budget(self.rfile, MAX_REQUEST_BYTES)  # type: ignore[assignment]

            def do_GET(self) -> None:  # the name http.server calls
                if self.rfile.exhausted:  # type: ignore[attr-defined]
                    self.send_error(431)
                    return
                if self.rfile.eof or self.headers.defects:  # type: ignore[attr-defined]
                    self.send_error(400, "incomplete or malformed headers")
                    return
                length = self.headers.get("Content-Length", "0").strip()
                if length != "0" or "Transfer-Encoding" in self.headers:
                    self.send_error(400, "a GET takes no body")
                    return
                hosts = self.headers.get_all("Host") or []
                if len(hosts) != 1:
                    self.send_error(400, "exactly one Host header, please")
                    return
                if not clients.allows(str(self.client_address[0])):
                    self.send_error(403, "not from this address")
                    return
                if not checks[0].allows(hosts[0]):
                    self.send_error(421, "this server answers only to its own address")
                    return
                if expected is not None:
                    given = token_of(self.path, self.headers.get("Authorization"))
                    if given is None or not hmac.compare_digest(given.encode(), expected):
                        self.send_error(403, "a token is required")
                        return
                path = self.path.split("?")[0]
                if path in ("/", "/index.html"):
                    body, kind = page, "text/html; charset=utf-8"
                elif path in ("/api/status", "/api/status/"):
                    try:
                        body = _json_body(get_status())
                    except Exception:  # the coordinator's bug, not the client's
                        self.send_error(500)
                        return
                    kind = "application/json"
                else:
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.send_header("X-Content-Type-Options", "nosniff")
                self.send_header("X-Frame-Options", "DENY")
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: Any) -> None:  # keep the run's terminal quiet
                pass

        self.httpd = _Server((host, port), Handler, max_connections, 2 * request_timeout_s)
        checks.append(HostCheck(host, self.httpd.server_address[1], allowed_hosts))
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        if isinstance(host, bytes):  # typeshed allows bytes for AF_UNIX addresses
            host = host.decode()
        query = f"?token={urllib.parse.quote(self.token)}" if self.token else ""
        return f"http://{host}:{port}/{query}"

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
