"""The status page: its JSON API and HTML over a plain Coordinator, what a real (headless)
browser renders from it while rows keep arriving, and the `poaql status` terminal view."""

from __future__ import annotations

import argparse
import json
import math
import re
import socket
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from html.parser import HTMLParser
from typing import Any

import pytest

from poaql_dist.config import Config, load_config
from poaql_dist.runtime.browser import dump_dom, find_chromium
from poaql_dist.runtime.dashboard import CHARTS, StatusServer
from poaql_dist.runtime.services import Coordinator
from poaql_dist.runtime.status_cli import add_status_parser, api_url, format_status

TINY = ["env.height=6", "env.width=6", "env.num_agents=3", "env.density=0.1", "train.num_envs=2"]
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
@pytest.mark.skipif(
    CHROMIUM is None,
    reason="no chromium/chromium-browser/google-chrome on PATH (Debian: apt-get install -y chromium)",
)
def test_browser_renders_live_figures(server: StatusServer, coordinator: Coordinator) -> None:
    coordinator.publish(4, ["w"])
    coordinator.report_worker(0, {"env_steps": 300, "policy_version": 2, "pid": 1})
    coordinator.report_worker(1, {"env_steps": 200, "policy_version": 4})
    coordinator.worker_restarted(1)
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
            row = _row(k)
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
        assert set(dom.text) >= {f"v-{key}" for key, _ in CHARTS}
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
    # The charts draw one point per row.
    match = re.search(
        r'id="v-env_steps_per_s">[^<]*</div><svg[^>]*><polyline[^>]*points="([^"]*)"', html
    )
    assert match is not None
    assert len(match.group(1).split()) == len(coordinator.status()["rows"])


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
    """`poaql status ARGV` through the real CLI when it registers `status`, else a parser of its
    own with the same error handling (exit 2 on UserError)."""
    from poaql_dist import cli

    parser = cli.build_parser()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if subs and "status" in subs[0].choices:
        return cli.main(["status", *argv])
    parser = argparse.ArgumentParser(prog="poaql")
    add_status_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["status", *argv])
    try:
        rc: int = args.func(args)
    except cli.UserError as exc:
        print(f"poaql status: error: {exc}", file=sys.stderr)
        return 2
    return rc


def _fill(coordinator: Coordinator) -> None:
    coordinator.publish(12, ["w"])
    coordinator.set_epsilon(0.25)
    for k in range(3):
        coordinator.add_row(_row(k))
    coordinator.report_worker(0, {"env_steps": 12_345, "policy_version": 11})
    coordinator.report_worker(1, {"env_steps": 99, "policy_version": 12})
    coordinator.worker_restarted(1)
    coordinator.set_evaluation([{"case": "6x6 d0.1 n3", "soc": 12.5, "success_rate": None}])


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
