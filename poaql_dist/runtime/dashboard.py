"""The status page: a tiny HTTP server (stdlib) with a self-contained HTML page and a JSON API.

It is hosted inside the coordinator actor (runtime/ray_actors.py) and binds to 127.0.0.1
unless configured otherwise. No external assets: the page draws its charts as inline SVG from
`/api/status`, so it works on a machine with no network.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

CHARTS = (
    ("env_steps_per_s", "env steps / s"),
    ("agent_steps_per_s", "agent steps / s"),
    ("updates_per_s", "updates / s"),
    ("replay_ratio", "replay ratio (drawn / inserted)"),
    ("policy_lag", "policy lag (versions)"),
    ("loss", "loss"),
    ("epsilon", "epsilon"),
    ("eval_complete_rate", "eval complete rate"),
    ("eval_success_rate", "eval success rate"),
    ("replay_ego", "replay size (egoistic)"),
)

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>poaql-dist status</title>
<style>
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}
h1{font-size:1.3em} .grid{display:flex;flex-wrap:wrap;gap:12px}
.card{border:1px solid #ddd;border-radius:6px;padding:8px;width:300px}
.card h3{font-size:.85em;margin:0 0 4px 0;font-weight:600}
.value{font-size:1.1em;font-variant-numeric:tabular-nums}
table{border-collapse:collapse;margin-top:1em} td,th{border:1px solid #ddd;padding:3px 8px;font-size:.85em}
.dead{color:#b00}
</style></head><body>
<h1>poaql-dist <span id="name"></span></h1>
<div>method <b id="method"></b> &middot; env steps <b id="env-steps">0</b> &middot; updates
<b id="updates">0</b> &middot; policy version <b id="version"></b> &middot; epsilon <b id="epsilon"></b>
&middot; uptime <b id="uptime"></b> s &middot; refreshed <b id="refreshes">0</b> times</div>
<div class="grid" id="charts"></div>
<h2 style="font-size:1em">Workers</h2><table id="workers"></table>
<h2 style="font-size:1em">Latest evaluation</h2><table id="evaluation"></table>
<script>
const CHARTS = __CHARTS__;
let refreshes = 0;
function fmt(v){ if(v===null||v===undefined||Number.isNaN(v)) return "-";
  if(typeof v==='object') return JSON.stringify(v);
  if(typeof v!=='number') return String(v);
  if(Number.isInteger(v)) return String(v);
  return Math.abs(v)>=100? v.toFixed(0) : v.toPrecision(3); }
function esc(v){ return String(v).replace(/[&<>"']/g, c=>({'&':'&amp;','<':'&lt;','>':'&gt;','"':'&quot;',"'":'&#39;'})[c]); }
function chart(rows, key, title){
  const pts = rows.map(r=>[r.env_steps, r[key]]).filter(p=>p[1]!==null && p[1]!==undefined && !Number.isNaN(p[1]));
  let svg = '<svg width="280" height="90" style="background:#fafafa">';
  if(pts.length>1){
    const xs=pts.map(p=>p[0]), ys=pts.map(p=>p[1]);
    const x0=Math.min(...xs), x1=Math.max(...xs), y0=Math.min(...ys), y1=Math.max(...ys);
    const sx=v=>5+270*(v-x0)/Math.max(x1-x0,1e-9), sy=v=>85-80*(v-y0)/Math.max(y1-y0,1e-9);
    svg += '<polyline fill="none" stroke="#1f77b4" stroke-width="1.5" points="'+
      pts.map(p=>sx(p[0]).toFixed(1)+','+sy(p[1]).toFixed(1)).join(' ')+'"/>';
  }
  svg += '</svg>';
  const last = pts.length? pts[pts.length-1][1] : null;
  return '<div class="card"><h3>'+title+'</h3><div class="value" id="v-'+key+'">'+fmt(last)+'</div>'+svg+'</div>';
}
function table(el, rows){
  if(!rows.length){ el.innerHTML='<tr><td>none yet</td></tr>'; return; }
  const cols = Object.keys(rows[0]);
  el.innerHTML = '<tr>'+cols.map(c=>'<th>'+esc(c)+'</th>').join('')+'</tr>' + rows.map(r=>
    '<tr class="'+(r.alive===false?'dead':'')+'">'+cols.map(c=>'<td>'+esc(fmt(r[c]))+'</td>').join('')+'</tr>').join('');
}
async function refresh(){
  try{
    const s = await (await fetch('api/status')).json();
    refreshes += 1;
    const last = s.rows.length? s.rows[s.rows.length-1] : {};
    document.getElementById('name').textContent = s.name;
    document.getElementById('method').textContent = s.method;
    document.getElementById('env-steps').textContent = last.env_steps ?? 0;
    document.getElementById('updates').textContent = last.updates ?? 0;
    document.getElementById('version').textContent = s.policy_version;
    document.getElementById('epsilon').textContent = fmt(s.epsilon);
    document.getElementById('uptime').textContent = s.uptime_s.toFixed(0);
    document.getElementById('refreshes').textContent = refreshes;
    document.getElementById('charts').innerHTML = CHARTS.map(c=>chart(s.rows, c[0], c[1])).join('');
    table(document.getElementById('workers'), s.workers.map(w=>({worker:w.worker, alive:w.alive,
      restarts:w.restarts, policy_lag:w.policy_lag ?? null, env_steps:w.env_steps ?? 0,
      policy_version:w.policy_version ?? -1})));
    table(document.getElementById('evaluation'), s.evaluation);
  }catch(e){ document.getElementById('refreshes').textContent = 'error: '+e; }
}
refresh(); setInterval(refresh, 2000);
</script></body></html>
"""


def _clean(value: Any) -> Any:
    """JSON without NaN (browsers reject it): NaN and inf become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


class StatusServer:
    """Serves `/` (the page) and `/api/status` (JSON from `get_status()`) in a thread."""

    def __init__(
        self, get_status: Callable[[], dict[str, Any]], host: str = "127.0.0.1", port: int = 0
    ) -> None:
        page = PAGE.replace("__CHARTS__", json.dumps([list(c) for c in CHARTS])).encode()

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # the name http.server calls
                path = self.path.split("?")[0]
                if path in ("/", "/index.html"):
                    body, kind = page, "text/html; charset=utf-8"
                elif path in ("/api/status", "/api/status/"):
                    body, kind = json.dumps(_clean(get_status())).encode(), "application/json"
                else:
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: Any) -> None:  # keep the run's terminal quiet
                pass

        self.httpd = ThreadingHTTPServer((host, port), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        if isinstance(host, bytes):  # typeshed allows bytes for AF_UNIX addresses
            host = host.decode()
        return f"http://{host}:{port}/"

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
