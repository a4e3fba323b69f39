"""The status page: its JSON API and HTML over a plain Coordinator, what a real (headless)
browser renders from it while rows keep arriving, and the `poaql status` terminal view."""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import socket
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import pytest

from poaql_dist.config import Config, load_config
from poaql_dist.errors import UserError
from poaql_dist.runtime.services import Coordinator
from poaql_dist.status.client import api_url, fetch_status, format_status
from poaql_dist.status.server import CHARTS, StatusServer, ensure_port_free
from tests.browser import dump_dom, find_chromium
from tests.conftest import TINY

CHROMIUM = find_chromium()


@pytest.fixture
def cfg() -> Config:
    return load_config(None, [*TINY, "name=dash-test"])


@pytest.fixture
def coordinator(cfg: Config) -> Coordinator:
    return Coordinator(cfg)


@pytest.fixture
def server(coordinator: Coordinator) -> Iterator[StatusServer]:
    srv = StatusServer(coordinator.status, "127.0.0.1", 0)
    yield srv
    srv.close()


def _get(url: str) -> tuple[int, str, bytes]:
    with urllib.request.urlopen(url, timeout=5) as r:
        return r.status, r.headers["Content-Type"], r.read()


def _no_nan(text: str) -> Any:
    def refuse(token: str) -> Any:
        raise AssertionError(f"non-JSON constant {token} in the reply")

    return json.loads(text, parse_constant=refuse)


def _row(k: int, **extra: Any) -> dict[str, Any]:
    return {
        "env_steps": 1000 * (k + 1),
        "wall_s": 30.0 * k,
        "updates": 10 * k,
        "env_steps_per_s": 500.0 + 7.0 * k,
        "updates_per_s": 2.5,
        "loss": float("nan") if k == 0 else 0.125,
        "epsilon": 0.5,
        "replay_ego": 100 * k,
        "replay_alt": 150 * k,
        "replay_ratio": 0.98,
        "policy_lag": 1.5,
        **extra,
    }


# ---- the HTTP API -------------------------------------------------------------------------------
def test_api_status_is_strict_json(server: StatusServer, coordinator: Coordinator) -> None:
    coordinator.add_row(_row(0, eval_soc=float("inf"), nested={"x": float("nan")}))
    coordinator.add_row(_row(1))
    coordinator.report_worker(0, {"env_steps": 10, "policy_version": -1})
    coordinator.set_evaluation([{"case": "6x6", "soc": float("nan"), "complete_rate": 0.5}])
    status, kind, body = _get(server.url + "api/status")
    assert status == 200 and kind == "application/json"
    data = _no_nan(body.decode())
    assert {"name", "method", "workers", "rows", "evaluation"} <= set(data)
    assert data["name"] == "dash-test" and data["method"] == "poaql"
    assert data["rows"][0]["loss"] is None  # NaN -> null
    assert data["rows"][0]["eval_soc"] is None  # inf -> null
    assert data["rows"][0]["nested"] == {"x": None}
    assert data["rows"][1]["loss"] == 0.125
    assert data["evaluation"] == [{"case": "6x6", "soc": None, "complete_rate": 0.5}]
    assert data["workers"][0]["worker"] == 0 and data["workers"][0]["alive"] is True
    # The coordinator's own rows keep their NaN: only the wire copy is cleaned.
    assert math.isnan(coordinator.rows[0]["loss"])
    for path in ("api/status/", "api/status?t=1"):
        assert _no_nan(_get(server.url + path)[2].decode())["name"] == "dash-test"


def test_index_serves_the_page(server: StatusServer) -> None:
    for path in ("", "index.html", "?x=1"):
        status, kind, body = _get(server.url + path)
        assert status == 200 and kind.startswith("text/html")
        page = body.decode()
        assert page.startswith("<!doctype html>") and "<title>poaql-dist status</title>" in page
        assert 'id="env-steps"' in page and 'id="workers"' in page and 'id="evaluation"' in page
        assert "__CHARTS__" not in page and json.dumps(CHARTS[0][0]) in page
        assert "http://" not in page and "https://" not in page  # no external assets


def test_unknown_paths_are_404(server: StatusServer) -> None:
    for path in ("nope", "api", "api/statusx", "static/app.js"):
        with pytest.raises(urllib.error.HTTPError) as info:
            _get(server.url + path)
        assert info.value.code == 404


def test_binds_to_localhost(coordinator: Coordinator) -> None:
    srv = StatusServer(coordinator.status)  # the defaults
    try:
        host, port = srv.httpd.server_address[:2]
        assert host == "127.0.0.1" and port > 0
        assert srv.url == f"http://127.0.0.1:{port}/"
        assert srv.httpd.socket.getsockname()[0] == "127.0.0.1"
        assert _get(srv.url + "api/status")[0] == 200
    finally:
        srv.close()
    cfg_rt = coordinator.cfg.runtime
    assert cfg_rt.dashboard_host == "127.0.0.1" and cfg_rt.dashboard_port == 8266


def test_concurrent_requests(server: StatusServer, coordinator: Coordinator) -> None:
    for k in range(50):
        coordinator.add_row(_row(k))
    errors: list[BaseException] = []

    def hit() -> None:
        try:
            for _ in range(5):
                assert len(_no_nan(_get(server.url + "api/status")[2].decode())["rows"]) == 50
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=hit) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors


# ---- the HTTP surface: bound interface, Host header, no files, malformed requests ---------------
def _port(server: StatusServer) -> int:
    port: int = server.httpd.server_address[1]
    return port


def _raw(port: int, data: bytes, timeout: float = 5.0, host: str = "127.0.0.1") -> bytes:
    """Send raw bytes, read until the server closes (or resets) the connection."""
    out = []
    with socket.create_connection((host, port), timeout=timeout) as s:
        try:
            s.sendall(data)
            while chunk := s.recv(65536):
                out.append(chunk)
        except TimeoutError:
            raise
        except OSError:
            pass  # the server hung up on an oversized request: fine
    return b"".join(out)


def _code(reply: bytes) -> int | None:
    match = re.match(rb"HTTP/1\.[01] (\d{3}) ", reply)
    return int(match.group(1)) if match else None


def _get_raw(port: int, path: str = "/api/status", host: str | None = None) -> int | None:
    host_line = f"Host: {host}\r\n" if host is not None else ""
    return _code(_raw(port, f"GET {path} HTTP/1.1\r\n{host_line}\r\n".encode("latin-1")))


def test_the_host_header_must_name_the_server(server: StatusServer) -> None:
    port = _port(server)
    for good in (f"127.0.0.1:{port}", f"localhost:{port}", f"LOCALHOST:{port}", "localhost",
                 "localhost:9000", f"[::1]:{port}", f"localhost.:{port}"):  # fmt: skip
        assert _get_raw(port, host=good) == 200, good  # any port: SSH tunnels remap it
    for bad in (f"evil.example:{port}", "evil.example", f"127.0.0.1.nip.io:{port}",
                f"localhost.evil.example:{port}", "", f"127.0.0.1:{port}:1", "[::1",
                "127.0.0.1:http", f"127.0.0.2:{port}", f"0.0.0.0:{port}"):  # fmt: skip
        assert _get_raw(port, host=bad) == 421, bad  # DNS rebinding: refused
    assert _get_raw(port, host=None) == 400  # no Host at all
    two = f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nHost: evil.example\r\n\r\n"
    assert _code(_raw(port, two.encode())) == 400
    # urllib (and browsers) send the bound address: the ordinary path keeps working.
    assert _get(server.url + "api/status")[0] == 200


def test_host_rules_for_other_binds() -> None:
    from poaql_dist.status.server import HostCheck

    lan = HostCheck("10.0.0.5", 8266, extra=("node1.cluster",))
    assert lan.allows("10.0.0.5:8266") and lan.allows("node1.cluster:8266")
    for bad in ("10.0.0.5", "10.0.0.5:8267", "localhost:8266", "10.0.0.6:8266", "evil:8266"):
        assert not lan.allows(bad), bad
    anywhere = HostCheck("0.0.0.0", 8266)
    assert anywhere.allows("192.168.1.7:8266") and anywhere.allows("[fe80::1]:8266")
    assert anywhere.allows("localhost:8266")
    assert not anywhere.allows("192.168.1.7:9000") and not anywhere.allows("evil.example:8266")
    assert HostCheck("127.0.0.1", 80).allows("127.0.0.1")  # no port means 80
    assert not HostCheck("127.0.0.1", 8266).allows(None)


@pytest.mark.skipif(sys.platform != "linux", reason="127.0.0.2 is a loopback address on Linux")
def test_answers_only_on_its_bound_interface(server: StatusServer) -> None:
    port = _port(server)
    assert _get_raw(port, host=f"127.0.0.1:{port}") == 200
    with pytest.raises(OSError):  # the same port on another address of this machine: nobody
        _raw(port, b"GET / HTTP/1.1\r\n\r\n", timeout=2, host="127.0.0.2")


TRAVERSALS = [
    "/../../../../etc/passwd",
    "/%2e%2e/%2e%2e/%2e%2e/etc/passwd",
    "/..%2f..%2f..%2fetc%2fpasswd",
    "//etc/passwd",
    "/index.html/../../etc/passwd",
    "/api/status/../../../../etc/passwd",
    "/api/../../poaql_dist/status/server.py",
    "/poaql_dist/status/server.py",
    "/dashboard.py",
    "/\\..\\..\\etc\\passwd",
    "/index.html%00.txt",
    "/./index.htm",
    "http://127.0.0.1/etc/passwd",
    "file:///etc/passwd",
    "*",
]


def test_no_file_outside_its_own_assets(server: StatusServer) -> None:
    port = _port(server)
    for path in TRAVERSALS:
        reply = _raw(port, f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        assert _code(reply) == 404, path
        assert b"root:" not in reply and b"import" not in reply


def _malformed(k: int, port: int, rng: Any) -> bytes:
    host = f"Host: 127.0.0.1:{port}\r\n"
    kinds = [
        lambda: bytes(rng.integers(0, 256, int(rng.integers(1, 400)), dtype="uint8")) + b"\r\n\r\n",
        lambda: b"GET /" + b"a" * 70_000 + b" HTTP/1.1\r\n" + host.encode() + b"\r\n",
        lambda: b"GET / HTTP/1.1\r\n" + host.encode() + b"X-Big: " + b"b" * 20_000 + b"\r\n\r\n",
        lambda: (
            b"GET / HTTP/1.1\r\n"
            + host.encode()
            + b"".join(b"X-%d: y\r\n" % i for i in range(150))
            + b"\r\n"
        ),
        lambda: (
            rng.choice(
                [
                    b"DELETE",
                    b"POST",
                    b"PUT",
                    b"TRACE",
                    b"CONNECT",
                    b"OPTIONS",
                    b"PATCH",
                    b"G\x00ET",
                    b"get",
                    b"HEAD",
                    b"\xff\xfe",
                ]
            )
            + b" / HTTP/1.1\r\n"
            + host.encode()
            + b"\r\n"
        ),
        lambda: b"GET / HTTP/1.1\r\nHost: evil.example\r\n\r\n",
        lambda: f"GET {TRAVERSALS[k % len(TRAVERSALS)]} HTTP/1.1\r\n{host}\r\n".encode(),
        lambda: b"GET /\r\n\r\n",  # HTTP/0.9, no Host
        lambda: b"GET / HTTP/9.9\r\n" + host.encode() + b"\r\n",
        lambda: b"GET / HTTP/1.1\r\n" + host.encode() + b"no colon here\r\n\r\n",
        lambda: b"GET /\xc3\x28\xff HTTP/1.1\r\n" + host.encode() + b"\r\n",
        lambda: b"GET / HTTP/1.1\r\n" + host.encode() + b"Content-Length: 99999999\r\n\r\nxx",
        lambda: b"GET / HTTP/1.1\r\n" + host.encode(),  # never finished: cut at EOF
        lambda: b"\r\n" * 200,
        lambda: b"",
    ]
    data: bytes = kinds[k % len(kinds)]()
    return data


def test_survives_1000_malformed_requests(coordinator: Coordinator) -> None:
    import numpy as np

    srv = StatusServer(coordinator.status, request_timeout_s=0.5, max_connections=16)
    port = _port(srv)
    threads_before = threading.active_count()
    try:
        rng = np.random.default_rng(0)
        codes: dict[int | None, int] = {}
        t0 = time.perf_counter()
        for k in range(1000):
            data = _malformed(k, port, rng)
            with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
                reply = b""
                try:
                    s.sendall(data)
                    s.shutdown(socket.SHUT_WR)  # the client is done: EOF ends partial ones
                    while chunk := s.recv(65536):
                        reply += chunk
                except TimeoutError:
                    raise  # the server hung: a failure
                except OSError:
                    pass  # the server hung up first (an oversized request): fine
            code = _code(reply)
            codes[code] = codes.get(code, 0) + 1
            assert code is None or code >= 400, (k, code, data[:80])
        elapsed = time.perf_counter() - t0
        print(
            f"\n1000 malformed requests in {elapsed:.1f} s: replies {dict(sorted(codes.items(), key=str))}"
        )
        # Still serving, nothing leaked: good requests work, threads are back.
        assert _get(srv.url + "api/status")[0] == 200
        assert _get(srv.url)[0] == 200
        deadline = time.time() + 5
        while threading.active_count() > threads_before + 1 and time.time() < deadline:
            time.sleep(0.05)
        assert threading.active_count() <= threads_before + 1
        assert {400, 404, 421, 431, 501} <= set(codes)  # each defence answered
    finally:
        srv.close()


def test_slow_and_idle_connections_are_cut_and_capped(coordinator: Coordinator) -> None:
    srv = StatusServer(coordinator.status, request_timeout_s=0.5, max_connections=8)
    port = _port(srv)
    head = f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-Slow: ".encode()
    socks = []
    try:
        for _ in range(20):  # slowloris: headers that never end, a byte every 0.2 s
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
            s.sendall(head)
            socks.append(s)
        open_ = set(range(len(socks)))
        t0 = time.perf_counter()
        while open_ and time.perf_counter() - t0 < 6:
            time.sleep(0.2)
            for i in list(open_):
                try:
                    socks[i].sendall(b"z")
                    socks[i].setblocking(False)
                    try:
                        if socks[i].recv(65536) == b"":
                            open_.discard(i)
                    except BlockingIOError:
                        pass
                    finally:
                        socks[i].setblocking(True)
                except OSError:  # reset or broken pipe: the server cut it
                    open_.discard(i)
        cut_after = time.perf_counter() - t0
        assert not open_, f"{len(open_)} trickling connections still open after {cut_after:.1f} s"
        assert cut_after < 4  # per-connection deadline: 2 x request_timeout_s, reaped each 0.5 s
        assert _get(srv.url + "api/status")[0] == 200  # the slots are free again
    finally:
        for s in socks:
            s.close()
        srv.close()


def test_the_page_has_a_rejected_chunks_table(coordinator: Coordinator) -> None:
    status = {**coordinator.status(), "rejected": {"ret": 5, "msgpack": 2}}
    srv = StatusServer(lambda: status)
    try:
        page = _get(srv.url)[2].decode()
        assert 'id="rejected"' in page and "s.rejected" in page
        data = _no_nan(_get(srv.url + "api/status")[2].decode())
        assert data["rejected"] == {"ret": 5, "msgpack": 2}
    finally:
        srv.close()


@pytest.mark.slow
@pytest.mark.requires(CHROMIUM is not None, "no chromium/chromium-browser/google-chrome on PATH")
def test_browser_shows_rejected_chunks_by_reason(coordinator: Coordinator) -> None:
    status = {**coordinator.status(), "rejected": {"ret": 5, "msgpack": 2, "view": 9}}
    srv = StatusServer(lambda: status)
    try:
        dom, _ = _dom(srv.url)
        assert dom.tables["rejected"] == [
            ["reason", "count"],
            ["view", "9"],
            ["ret", "5"],
            ["msgpack", "2"],
        ]
        status.pop("rejected")  # none reported: no table
        dom, _ = _dom(srv.url)
        assert dom.tables["rejected"] == []
    finally:
        srv.close()


# A node-loss run's status (the shape RayParts reports: tests/test_cluster.py's node-loss test):
# node2 (b7c2...) lost 75 s in, a rank there rebuilt on the head, node2 back as c9d4... at 131 s.
NODE_LOST = Path(__file__).parent / "data" / "status" / "node_lost.json"


@pytest.mark.slow
@pytest.mark.requires(CHROMIUM is not None, "no chromium/chromium-browser/google-chrome on PATH")
def test_browser_shows_a_dead_node_and_the_restarts() -> None:
    status = json.loads(NODE_LOST.read_text())
    srv = StatusServer(lambda: status)
    try:
        dom, html = _dom(srv.url)
    finally:
        srv.close()
    assert dom.tables["nodes"] == [
        ["node", "address", "state", "cpus", "workers", "learner_ranks"],
        ["a3f100000000", "10.77.0.1", "alive", "2", "0", "0, 1"],
        ["b7c211111111", "10.77.0.2", "dead since 1m15s", "2", "1", ""],
        ["c9d422222222", "10.77.0.2", "alive, joined at 2m11s", "2", "", ""],
    ]
    rows = re.findall(r'<tr class="([^"]*)"><td>(\w{12})</td>', html.split('id="nodes"')[1])
    assert rows == [("", "a3f100000000"), ("dead", "b7c211111111"), ("", "c9d422222222")]
    assert dom.text["restarts"] == (
        "rollout workers 1 \u00b7 replay shards 0 \u00b7 learner group rebuilds 1 \u00b7 "
        "nodes lost 1, joined 1"
    )
    assert '<h2 style="font-size: 1em;" id="nodes-title">' in html  # shown
    # A run without Ray nodes (serial, or a local Ray before its first poll): no nodes table.
    status.pop("cluster")
    srv = StatusServer(lambda: status)
    try:
        dom, html = _dom(srv.url)
    finally:
        srv.close()
    assert dom.tables["nodes"] == []
    assert '<h2 style="font-size:1em;display:none" id="nodes-title">' in html
    assert dom.text["restarts"] == "rollout workers 1 \u00b7 learner group rebuilds 1"


# ---- a real browser -----------------------------------------------------------------------------
class _Dom(HTMLParser):
    """Text of every element with an id, and the cell texts of every table with an id."""

    def __init__(self, html: str) -> None:
        super().__init__(convert_charrefs=True)
        self.text: dict[str, str] = {}
        self.tables: dict[str, list[list[str]]] = {}
        self.tags: list[str] = []
        self._open: list[tuple[str, str | None]] = []
        self._table: str | None = None
        self._cell: list[str] | None = None
        self.feed(html)
        self.close()

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append(tag)
        ident = dict(attrs).get("id")
        if ident:
            self.text.setdefault(ident, "")
        self._open.append((tag, ident))
        if tag == "table" and ident:
            self._table = ident
            self.tables[ident] = []
        elif tag == "tr" and self._table:
            self.tables[self._table].append([])
        elif tag in ("td", "th") and self._table:
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._table and self._cell is not None:
            self.tables[self._table][-1].append("".join(self._cell).strip())
            self._cell = None
        if tag == "table":
            self._table = None
        while self._open:
            t, _ = self._open.pop()
            if t == tag:
                break

    def handle_data(self, data: str) -> None:
        for _, ident in self._open:
            if ident:
                self.text[ident] += data
        if self._cell is not None:
            self._cell.append(data)


def _dom(url: str) -> tuple[_Dom, str]:
    html = dump_dom(url, budget_ms=4000)
    assert "</html>" in html
    return _Dom(html), html


def _fmt(v: float) -> str:
    """The page's `fmt` for the values used here (integers as they are, >= 100 rounded)."""
    return str(int(v)) if float(v).is_integer() or abs(v) >= 100 else f"{v:.3g}"


@pytest.mark.slow
@pytest.mark.requires(
    CHROMIUM is not None,
    "no chromium/chromium-browser/google-chrome on PATH (Debian: apt-get install -y chromium)",
)
def test_browser_renders_live_figures(server: StatusServer, coordinator: Coordinator) -> None:
    coordinator.publish(4, ["w"])
    coordinator.report_worker(0, {"env_steps": 300, "policy_version": 2, "pid": 1})
    coordinator.report_worker(1, {"env_steps": 150, "policy_version": 4, "pid": 7})
    coordinator.report_worker(1, {"env_steps": 200, "policy_version": 4, "pid": 8})  # restarted
    coordinator.worker_restarted(1)  # its loop failed again: shown as dead, not counted twice
    coordinator.set_evaluation(
        [
            {
                "case": "6x6 d0.1 n3 <tiny>",  # markup in a value must show as text
                "episodes": 50,
                "env_steps": 1000,
                "soc": 12.5,
                "complete_rate": 0.8,
                "success_rate": float("nan"),
            }
        ]
    )
    added: list[dict[str, Any]] = []
    stop = threading.Event()

    def feed() -> None:
        k = 0
        while not stop.is_set():
            row = _row(k, eval_complete_rate=0.5 + 0.01 * k)
            coordinator.add_row(row)
            added.append(row)
            k += 1
            stop.wait(0.1)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        time.sleep(0.3)
        first, _ = _dom(server.url)
        time.sleep(3.0)
    finally:
        stop.set()
        feeder.join(5)
    coordinator.report_worker(0, {"env_steps": 900, "policy_version": 4, "pid": 1})
    second, html = _dom(server.url)
    latest = coordinator.status()["rows"][-1]

    for dom in (first, second):
        assert not dom.text["refreshes"].startswith("error"), dom.text["refreshes"]
        assert int(dom.text["refreshes"]) >= 1
        assert dom.text["name"] == "dash-test" and dom.text["method"] == "poaql"
        assert dom.text["version"] == "4" and dom.text["epsilon"] == "0.800"
        assert set(dom.text) >= {f"v-{key}" for key, _, _ in CHARTS}
        assert "tiny" not in dom.tags  # escaped, not parsed as an element
    # The first dump shows one of the rows fed so far, consistently across figures.
    steps1 = int(first.text["env-steps"])
    row1 = next(r for r in added if r["env_steps"] == steps1)
    assert first.text["v-env_steps_per_s"] == _fmt(row1["env_steps_per_s"])
    assert first.text["updates"] == str(row1["updates"])
    # The figures moved on, and the second dump shows the coordinator's latest row.
    assert second.text["env-steps"] != first.text["env-steps"]
    assert second.text["v-env_steps_per_s"] != first.text["v-env_steps_per_s"]
    assert second.text["env-steps"] == str(latest["env_steps"])
    assert second.text["v-env_steps_per_s"] == _fmt(latest["env_steps_per_s"])
    assert second.text["updates"] == str(latest["updates"])
    assert second.text["v-loss"] == "0.125" and second.text["v-replay_ratio"] == "0.980"
    assert second.text["v-agent_steps_per_s"] == "-"  # never reported: no value, no line
    assert int(second.text["uptime"]) >= 3

    # Tables: workers (dead ones marked) and the evaluation, numbers formatted, NaN as '-'.
    for dom, worker0 in (
        (first, ["0", "true", "0", "2", "300", "2"]),
        (second, ["0", "true", "0", "0", "900", "4"]),
    ):
        workers = dom.tables["workers"]
        assert workers[0] == [
            "worker",
            "alive",
            "restarts",
            "policy_lag",
            "env_steps",
            "policy_version",
        ]
        assert workers[1] == worker0
        assert workers[2] == ["1", "false", "1", "0", "200", "4"]
        evaluation = dom.tables["evaluation"]
        assert evaluation[0] == [
            "case",
            "episodes",
            "env_steps",
            "soc",
            "complete_rate",
            "success_rate",
        ]
        assert evaluation[1] == ["6x6 d0.1 n3 <tiny>", "50", "1000", "12.5", "0.800", "-"]
    # The charts draw one point per row, with axes: minutes on x, the unit on y.
    match = re.search(r'id="v-env_steps_per_s">[^<]*</div>(<svg.*?</svg>)', html, flags=re.DOTALL)
    assert match is not None
    svg = match.group(1)
    points = re.search(r'class="series"[^>]*points="([^"]*)"', svg)
    assert points is not None
    assert len(points.group(1).split()) == len(coordinator.status()["rows"])
    assert svg.count('class="axis"') == 2
    labels = dict(re.findall(r'class="(xlabel|ylabel)"[^>]*>([^<]*)<', svg))
    assert labels == {"xlabel": "minutes", "ylabel": "env steps / s"}
    # The quality target (the paper's Table II row for POAQL) on the eval chart.
    assert coordinator.status()["targets"] == {
        "eval_soc": 137.2,
        "eval_complete_rate": 0.98,
        "eval_success_rate": 0.84,
    }
    rate = re.search(r'id="v-eval_complete_rate">[^<]*</div>(<svg.*?</svg>)', html, re.DOTALL)
    assert rate is not None and 'class="target"' in rate.group(1)
    assert re.search(r'class="target-label"[^>]*>target 0.98<', rate.group(1))
    assert 'class="target"' not in svg  # no target for env steps / s
    ticks = re.findall(r'class="xtick"[^>]*>([^<]*)<', svg)
    rows = coordinator.status()["rows"]
    assert ticks == ["0", f"{rows[-1]['wall_s'] / 60:.3g}".rstrip(".")]


def test_dump_dom_without_a_browser(tmp_path: Any) -> None:
    missing = str(tmp_path / "no-such-browser")
    with pytest.raises((RuntimeError, OSError)):
        dump_dom("http://127.0.0.1:1/", binary=missing)
    false = tmp_path / "fails"
    false.write_text("#!/bin/sh\necho broken >&2\nexit 3\n")
    false.chmod(0o755)
    with pytest.raises(RuntimeError, match="exit 3"):
        dump_dom("http://127.0.0.1:1/", binary=str(false))


def test_find_chromium(monkeypatch: pytest.MonkeyPatch, tmp_path: Any) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))
    assert find_chromium() is None
    exe = tmp_path / "chromium-browser"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    assert find_chromium() == str(exe)


# ---- poaql status -------------------------------------------------------------------------------
def _status_cli(argv: list[str]) -> int:
    """`poaql status ARGV` through the real CLI, `main` with its error handling (exit 2 on a
    user error). Fails when `poaql` does not register `status`."""
    from poaql_dist import cli

    parser = cli.build_parser()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert subs and "status" in subs[0].choices, "`poaql status` is not wired into the CLI"
    return cli.main(["status", *argv])


def _fill(coordinator: Coordinator) -> None:
    coordinator.publish(12, ["w"])
    coordinator.set_epsilon(0.25)
    for k in range(3):
        coordinator.add_row(_row(k))
    coordinator.report_worker(0, {"env_steps": 12_345, "policy_version": 11})
    coordinator.report_worker(1, {"env_steps": 50, "policy_version": 12, "pid": 7})
    coordinator.report_worker(1, {"env_steps": 99, "policy_version": 12, "pid": 8})  # restarted
    coordinator.worker_restarted(1)
    coordinator.set_evaluation([{"case": "6x6 d0.1 n3", "soc": 12.5, "success_rate": None}])
    coordinator.report_learner(
        {
            "ranks": [
                {"rank": 0, "alive": True, "restarts": 0, "updates": 40, "updates_per_s": 20.5},
                {"rank": 1, "alive": False, "restarts": 1, "updates": 38, "updates_per_s": 0.0},
            ],
            "group_rebuilds": 1,
            "quality": {
                "quality_minute": 12.25,
                "quality_env_steps": 150_000.0,
                "target": "SoC <= 137.2, complete >= 0.98, success >= 0.84",
            },
        }
    )


def test_status_cli_summary(server: StatusServer, coordinator: Coordinator, capsys) -> None:
    _fill(coordinator)
    assert _status_cli(["--url", server.url]) == 0
    out = capsys.readouterr().out
    print(out)
    assert "run dash-test" in out and "method poaql" in out
    assert "policy version 12" in out and "epsilon 0.25" in out and "uptime " in out
    assert "latest row at 3,000 env steps" in out
    assert "env steps/s 514" in out and "updates/s 2.5" in out and "loss 0.125" in out
    assert "replay ego 200 / alt 300" in out and "replay ratio 0.98" in out
    assert "policy lag 1.5" in out
    assert "case 6x6 d0.1 n3" in out and "soc 12.5" in out and "success_rate -" in out
    table = out[out.index("workers (2):") :].splitlines()[1:]
    assert table[0].split() == ["worker", "alive", "restarts", "policy", "lag", "env", "steps"]
    assert table[1].split() == ["0", "yes", "0", "1", "12,345"]
    assert table[2].split() == ["1", "no", "1", "0", "99"]
    ranks = out[out.index("learner ranks (2, group rebuilds 1):") :].splitlines()[1:4]
    assert ranks[0].split() == ["rank", "alive", "restarts", "updates", "updates/s", "skipped"]
    assert ranks[1].split() == ["0", "yes", "0", "40", "20.5", "0"]
    assert ranks[2].split() == ["1", "no", "1", "38", "0", "0"]
    assert (
        "time to quality: 12.2 min, 150,000 env steps "
        "(SoC <= 137.2, complete >= 0.98, success >= 0.84)" in out
    )


def test_status_cli_json_and_watch(server: StatusServer, coordinator: Coordinator, capsys) -> None:
    _fill(coordinator)
    url = server.url.rstrip("/")  # without the trailing slash too
    assert _status_cli(["--url", url, "--json"]) == 0
    data = _no_nan(capsys.readouterr().out)
    assert data["name"] == "dash-test" and len(data["rows"]) == 3
    assert data["rows"][0]["loss"] is None
    assert _status_cli(["--url", server.url, "--watch", "0.05", "--count", "3"]) == 0
    assert capsys.readouterr().out.count("run dash-test") == 3
    argv = ["--url", server.url + "api/status", "--json", "--watch", "0.05", "--count", "2"]
    assert _status_cli(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and all(_no_nan(line)["name"] == "dash-test" for line in lines)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port


def test_status_cli_unreachable_is_exit_2(server: StatusServer, capsys) -> None:
    for url in (f"http://127.0.0.1:{_free_port()}/", server.url + "nope/", "not a url"):
        t0 = time.perf_counter()
        assert _status_cli(["--url", url]) == 2
        captured = capsys.readouterr()
        assert captured.out == ""
        err = captured.err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("poaql status: error:"), err
        assert "Traceback" not in err
        assert time.perf_counter() - t0 < 10
    assert _status_cli(["--url", server.url, "--watch", "0"]) == 2
    assert "--watch" in capsys.readouterr().err


def test_format_status_handles_an_empty_run() -> None:
    text = format_status({"name": "x", "method": "vdn", "uptime_s": 3725.0, "rows": []})
    assert "run x  method vdn  uptime 1h02m05s" in text
    assert "no metric rows yet" in text and "no evaluation yet" in text
    assert "no workers reported" in text
    assert api_url("http://h:1") == "http://h:1/api/status"
    assert api_url("http://h:1/") == "http://h:1/api/status"
    assert api_url("http://h:1/api/status") == "http://h:1/api/status"


def test_format_status_shows_a_lost_node_and_one_that_joined() -> None:
    """`poaql status` lists the Ray nodes as the driver saw them (RayParts._watch_nodes)."""
    cluster = {
        "alive": 2, "lost": 1, "joined": 1,
        "nodes": [
            {"node": "a" * 56, "address": "10.77.0.1", "alive": True, "cpus": 2.0,
             "lost_at_s": None, "joined_at_s": None},
            {"node": "b" * 56, "address": "10.77.0.2", "alive": False, "cpus": 2.0,
             "lost_at_s": 75.2, "joined_at_s": None},
            {"node": "c" * 56, "address": "10.77.0.2", "alive": True, "cpus": 2.0,
             "lost_at_s": None, "joined_at_s": 131.0},
        ],
    }  # fmt: skip
    text = format_status({"name": "x", "method": "poaql", "rows": [], "cluster": cluster})
    lines = text.splitlines()
    at = lines.index("nodes (2 alive, 1 lost, 1 joined during the run):")
    assert [line.split() for line in lines[at + 1 : at + 5]] == [
        ["node", "address", "alive", "CPUs", "lost", "at", "joined", "at"],
        ["a" * 12, "10.77.0.1", "yes", "2", "-", "-"],
        ["b" * 12, "10.77.0.2", "no", "2", "1m15s", "-"],
        ["c" * 12, "10.77.0.2", "yes", "2", "-", "2m11s"],
    ]
    assert "nodes (" not in format_status({"name": "x", "method": "poaql", "rows": []})


# ---- hostile input and refused requests, on every route ---------------------------------------
HOSTILE = '<script>alert(1)</script><img src=x onerror=alert(2)>&amp;"\x1b]0;pwned\x07\x1b[2J\r\n'


def _hostile_status(cfg: Config) -> dict[str, Any]:
    """A status whose run name, map-derived case, config values (quality target), error
    texts, table keys and worker fields all carry markup and terminal control sequences."""
    import dataclasses

    # (--set takes a control character as a quoted escape, name="\x1b", not raw: one line)
    coordinator = Coordinator(dataclasses.replace(cfg, name=HOSTILE.strip()))
    coordinator.add_row(
        _row(
            0,
            last_checkpoint=96,
            failed_checkpoints=2,
            last_checkpoint_error=HOSTILE,
            metrics_error=HOSTILE,
        )
    )
    coordinator.report_worker(0, {"env_steps": 10, "policy_version": -1, "node": HOSTILE})
    coordinator.set_evaluation([{"case": f"map {HOSTILE}", HOSTILE: 1.5, "soc": 3.0}])
    coordinator.set_rejected({HOSTILE: 3})
    coordinator.report_learner(
        {"ranks": [{"rank": 0, "alive": True, "node": HOSTILE}],
         "quality": {"quality_minute": 1.0, "quality_env_steps": 5.0, "target": HOSTILE}}
    )  # fmt: skip
    status = coordinator.status()
    # The Ray nodes (the coordinator actor adds them): a node id and an address of the same.
    status["cluster"] = {
        "nodes": [{"node": HOSTILE, "address": HOSTILE, "alive": False, "cpus": 2.0,
                   "lost_at_s": 75.2, "joined_at_s": None}],
        "alive": 0, "lost": 1, "joined": 0, "shard_restarts": 0,
    }  # fmt: skip
    return status


def test_hostile_values_stay_data_in_the_json(cfg: Config) -> None:
    status = _hostile_status(cfg)
    srv = StatusServer(lambda: status)
    try:
        body = _get(srv.url + "api/status")[2]
    finally:
        srv.close()
    assert b"<" not in body and b">" not in body and b"&" not in body and b"\x1b" not in body
    data = _no_nan(body.decode())
    assert data["name"] == HOSTILE.strip() and data["rejected"] == {HOSTILE: 3}
    assert data["rows"][0]["last_checkpoint_error"] == HOSTILE


NODE = shutil.which("node")
# Runs the page's own script against a stand-in DOM: every element is {textContent,
# innerHTML, className, style}; fetch answers with the status given on stdin.
PAGE_HARNESS = r"""
const fs = require('fs');
const [script, status, search] = JSON.parse(fs.readFileSync(0, 'utf8'));
const els = {}, fetched = [];
globalThis.document = {getElementById: id => els[id] ||
  (els[id] = {textContent: '', innerHTML: '', className: '', style: {}})};
globalThis.location = {search};
globalThis.fetch = async url => { fetched.push(url); return {json: async () => status}; };
globalThis.setInterval = () => 0;
(0, eval)(script);
setTimeout(() => process.stdout.write(JSON.stringify({els, fetched})), 100);
"""


def _run_page(status: dict[str, Any], search: str = "") -> dict[str, Any]:
    import subprocess

    from poaql_dist.status.server import PAGE

    script = PAGE.split("<script>")[1].split("</script>")[0].replace("__CHARTS__", json.dumps(
        [list(c) for c in CHARTS]))  # fmt: skip
    done = subprocess.run(
        [str(NODE), "-e", PAGE_HARNESS],
        input=json.dumps([script, json.loads(json.dumps(status, default=str)), search]),
        capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    out: dict[str, Any] = json.loads(done.stdout)
    return out


@pytest.mark.skipif(NODE is None, reason="needs node to run the page's script")
def test_the_page_escapes_hostile_values(cfg: Config) -> None:
    status = json.loads(json.dumps(_clean_status(_hostile_status(cfg))))
    page = _run_page(status)
    els = page["els"]
    assert page["fetched"] == ["api/status"]
    assert els["refreshes"]["textContent"] == 1, els["refreshes"]  # no error
    # Text nodes get the raw string (the browser shows it as text) ...
    assert els["name"]["textContent"] == HOSTILE.strip()
    assert els["checkpoint"]["textContent"].startswith(f"2 failed in a row: {HOSTILE}")
    assert els["checkpoint"]["className"] == "failing"
    assert els["quality"]["textContent"].endswith(f"({HOSTILE})")
    # ... and every innerHTML holds it only escaped: no element, attribute or entity of it.
    escaped = HOSTILE.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    escaped = escaped.replace('"', "&quot;")
    for ident in ("workers", "learners", "evaluation", "rejected", "charts", "nodes"):
        html = els[ident]["innerHTML"]
        assert "<script" not in html and "<img" not in html, (ident, html)
    for ident in ("evaluation", "rejected", "learners", "nodes"):
        assert escaped in els[ident]["innerHTML"], ident
    # The node's id is cut to 12 characters before it is escaped; its workers are listed.
    assert els["nodes"]["innerHTML"].startswith(
        "<tr><th>node</th><th>address</th><th>state</th><th>cpus</th><th>workers</th>"
        '<th>learner_ranks</th></tr><tr class="dead"><td>&lt;script&gt;aler</td>'
        f"<td>{escaped}</td><td>dead since 1m15s</td><td>2</td><td>0</td><td>0</td></tr>"
    ), els["nodes"]["innerHTML"]
    assert els["restarts"]["textContent"].endswith("nodes lost 1, joined 0")
    assert f"map {escaped}" in els["evaluation"]["innerHTML"]
    assert f"<th>{escaped}</th>" in els["evaluation"]["innerHTML"]  # a hostile column name
    # A page opened with a token asks for the data with it.
    assert _run_page(status, "?token=a%20b&x=1")["fetched"] == ["api/status?token=a%20b"]


def _clean_status(status: dict[str, Any]) -> dict[str, Any]:
    from poaql_dist.status.server import _clean

    cleaned: dict[str, Any] = _clean(status)
    return cleaned


def test_poaql_status_escapes_control_characters(cfg: Config, capsys) -> None:
    status = _clean_status(_hostile_status(cfg))
    srv = StatusServer(lambda: status)
    try:
        assert _status_cli(["--url", srv.url]) == 0
    finally:
        srv.close()
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\x07" not in out and "\r" not in out
    lines = out.rstrip("\n").split("\n")
    assert all(ch.isprintable() for line in lines for ch in line)
    shown = '<script>alert(1)</script><img src=x onerror=alert(2)>&amp;"\\x1b]0;pwned\\x07\\x1b[2J'
    assert lines[0].startswith(f"run {shown}  method poaql")  # stripped by the config: no \r\n
    assert f"checkpoints: 2 failed in a row, the last: {shown}\\x0d\\x0a (last written at 96" in out
    assert f"case map {shown}\\x0d\\x0a" in out
    # As many lines as the same status with "x" for every hostile value: none starts a line.
    text = json.dumps(status)
    for value in (HOSTILE, HOSTILE.strip()):
        text = text.replace(json.dumps(value)[1:-1], "x")
    benign = format_status(json.loads(text))
    assert "run x  method poaql" in benign and "\\x" not in benign
    assert len(lines) == len(benign.split("\n")) == 18
    # The nodes table: the node id cut to 12 characters, the address whole, both escaped.
    node_row = next(line for line in lines if "1m15s" in line)
    assert node_row.split()[0] == "<script>aler" and f"{shown}\\x0d\\x0a" in node_row
    assert node_row.split()[-4:] == ["no", "2", "1m15s", "-"]
    from poaql_dist.status.client import printable

    assert printable("ok \u202eevil\u2066 \x9b31m") == "ok \\u202eevil\\u2066 \\x9b31m"


ROUTE_PATHS = ["/", "/index.html", "/api/status", "/api/status/", "/?x=1", "/api/status?x=1"]


def _request(port: int, path: str, host: str, extra: str = "", source: str | None = None) -> int:
    data = f"GET {path} HTTP/1.1\r\nHost: {host}\r\n{extra}\r\n".encode()
    out = []
    with socket.create_connection(("127.0.0.1", port), timeout=5,
                                  source_address=(source, 0) if source else None) as s:  # fmt: skip
        s.sendall(data)
        while chunk := s.recv(65536):
            out.append(chunk)
    code = _code(b"".join(out))
    assert code is not None
    return code


def test_every_route_refuses_a_missing_token_a_wrong_host_and_another_address(
    coordinator: Coordinator,
) -> None:
    from poaql_dist.status.server import ROUTES

    assert {p.split("?")[0] for p in ROUTE_PATHS} == set(ROUTES)
    srv = StatusServer(coordinator.status, token="s3cret-t0ken")
    port = _port(srv)
    good = f"127.0.0.1:{port}"
    try:
        for path in [*ROUTE_PATHS, "/nope"]:
            ok = 404 if path == "/nope" else 200
            sep = "&" if "?" in path else "?"
            assert _request(port, path, good, "Authorization: Bearer s3cret-t0ken\r\n") == ok
            assert _request(port, f"{path}{sep}token=s3cret-t0ken", good) == ok, path
            assert _request(port, path, good) == 403, path  # no token
            assert _request(port, f"{path}{sep}token=wrong", good) == 403, path
            assert _request(port, f"{path}{sep}token=", good) == 403, path
            assert _request(port, path, good, "Authorization: Bearer s3cret-t0keN\r\n") == 403
            assert _request(port, path, good, "Authorization: Basic s3cret-t0ken\r\n") == 403
            bearer = "Authorization: Bearer s3cret-t0ken\r\n"
            assert _request(port, path, f"evil.example:{port}", bearer) == 421, path
            assert _request(port, path, f"127.0.0.2:{port}", bearer) == 421, path
        # The URL the run prints carries the token, and poaql status passes it on from --url.
        assert srv.url == f"http://127.0.0.1:{port}/?token=s3cret-t0ken"
        assert format_status(fetch_status(srv.url)).startswith("run ")
        with pytest.raises(UserError, match="HTTP 403"):
            fetch_status(srv.url.partition("?")[0])
    finally:
        srv.close()
    # Another address: only the listed clients are served, on every route, token or not.
    srv = StatusServer(coordinator.status, "0.0.0.0", 0, allowed_clients=("127.0.0.1",))
    port = _port(srv)
    try:
        for path in [*ROUTE_PATHS, "/nope"]:
            ok = 404 if path == "/nope" else 200
            assert _request(port, path, f"127.0.0.1:{port}") == ok, path
            if sys.platform == "linux":  # 127.0.0.2 is a loopback address of this machine
                assert _request(port, path, f"127.0.0.1:{port}", source="127.0.0.2") == 403
    finally:
        srv.close()


def test_client_rules() -> None:
    from poaql_dist.status.server import ClientCheck

    loop = ClientCheck("127.0.0.1")
    assert loop.allows("127.0.0.1") and loop.allows("127.9.9.9") and loop.allows("::1")
    assert loop.allows("::ffff:127.0.0.1")
    assert not loop.allows("10.0.0.7") and not loop.allows("::ffff:10.0.0.7")
    assert not loop.allows("fe80::1") and not loop.allows("garbage")
    assert ClientCheck("localhost").networks == loop.networks
    assert ClientCheck("0.0.0.0").allows("203.0.113.9")  # a wide bind, no list: anyone
    lan = ClientCheck("0.0.0.0", ("10.0.0.0/8", "2001:db8::/32"))
    assert lan.allows("10.1.2.3") and lan.allows("2001:db8::5")
    assert not lan.allows("127.0.0.1") and not lan.allows("192.168.0.1")


def test_a_status_port_in_use_is_one_line_before_any_actor_starts() -> None:
    """A port another process listens on (another run's status page, typically) is refused by
    the driver with one line naming the key and the way out, instead of the coordinator
    actor's bind traceback; port 0 and a free port pass."""
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        with pytest.raises(UserError) as err:
            ensure_port_free("127.0.0.1", port)
        assert str(err.value) == (
            f"runtime.dashboard_port: cannot bind the status page to 127.0.0.1:{port} "
            "(Address already in use); set runtime.dashboard_port=0 to take a free port"
        )
    ensure_port_free("127.0.0.1", 0)
    ensure_port_free("127.0.0.1", port)  # free again once the listener is closed
