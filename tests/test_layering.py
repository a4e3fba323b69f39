"""The floors of the package (docs/architecture.md), read from the source with `ast`.

Every `import` and `from ... import` under poaql_dist counts, at module level, inside functions
and under `if TYPE_CHECKING:` alike. A module may import modules on its own floor or below;
no set of modules may import each other in a cycle; only runtime/ray_actors.py imports Ray,
and only it calls Ray: no other module uses a name `ray` or an attribute `remote` (an actor
method's `.remote(...)`), so a module cannot borrow Ray from ray_actors (`ray_actors.ray`).

The floors, bottom first:

0. bottom: `errors` (the user-error type), `metric_names` (the columns of metrics.parquet),
   `storage` (fsync, checkpoint files) and `thresholds` (the one "meets a threshold" rule):
   every floor may raise a user error, name a metric, read a checkpoint or check a goal.
1. env: `env/*` (rules, instances, the step kernel, the batched env).
2. config: `config` and `methods` (the `Method` descriptors). `config.Config` composes
   `env.config.EnvConfig`, so config sits just above env and below everything that reads a
   `Config`.
3. policies: `policies/*`, and beside them `pettingzoo_env` (an env adapter that takes its
   action masks from policies.selection) and the package's `__init__` (`make_env`,
   `make_pettingzoo_env`).
4. learning: `learning/*`.
5. chunks and status: `chunks/*` (the chunk contract: the wire format and the layout and value
   rules a replay shard checks) and `status/*` (the status page's server, page and terminal
   client, the standard library only). The runtime uses both; neither knows the runtime.
6. runtime and evaluation, one floor: `runtime/*`, `evaluation/*` (the protocol: cases, the
   episode player, runner, unfinished agents, plots, the crowd and lifelong jobs), and `render`
   (plays one episode of a policy, as the evaluation does). The driver's periodic evaluation
   reads evaluation's cases and plays them with its player; the no-cycle rule keeps the two
   folders apart module by module.
7. report: `report/*` (this repository's RESULTS.md, docs/crowds.md and docs/lifelong.md: the
   paper experiment's stages, tables, goals, carry-over, provenance, the story). It reads
   both folders of floor 5 (the evaluation's rows and the runtime's checkpoints and
   metrics), so it is above them; nothing below reads the report.
8. bench: `bench/*`.
9. cli: `cli` (the `poaql` command, a module or a package).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "poaql_dist"

FLOORS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("bottom", ("allocator", "errors", "metric_names", "numba_cache", "storage", "thresholds")),
    ("env", ("env",)),
    ("config", ("config", "methods")),
    ("policies", ("policies", "pettingzoo_env", "")),
    ("learning", ("learning",)),
    ("chunks, status", ("chunks", "status")),
    ("runtime, evaluation", ("runtime", "evaluation", "render")),
    ("report", ("report",)),
    ("bench", ("bench",)),
    ("cli", ("cli",)),
)
RAY_MODULE = "poaql_dist.runtime.ray_actors"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def all_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(name: str, path: Path, known: set[str]) -> tuple[set[str], set[str]]:
    """(poaql_dist modules `name` imports, top-level names of the other packages it imports)."""
    is_package = path.name == "__init__.py"
    inside: set[str] = set()
    outside: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            # `from pkg import mod` imports the module pkg.mod; `from mod import f` imports mod.
            subs = [f"{module}.{a.name}" for a in node.names if f"{module}.{a.name}" in known]
            targets = subs if subs and len(subs) == len(node.names) else [module, *subs]
        for target in targets:
            if target == "poaql_dist" or target.startswith("poaql_dist."):
                # `import poaql_dist.a.b` names the module itself (or its nearest known parent).
                while target not in known and "." in target:
                    target = target.rsplit(".", 1)[0]
                if target != name:
                    inside.add(target)
            else:
                outside.add(target.split(".")[0])
    return inside, outside


def floor_of(module: str) -> int:
    rest = module.removeprefix("poaql_dist").removeprefix(".")
    head = rest.split(".")[0]
    for k, (_, members) in enumerate(FLOORS):
        if head in members:
            return k
    raise AssertionError(f"{module}: on no floor; add it to FLOORS (and docs/architecture.md)")


def graph() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    modules = all_modules()
    known = set(modules)
    edges: dict[str, set[str]] = {}
    external: dict[str, set[str]] = {}
    for name, path in modules.items():
        edges[name], external[name] = imports_of(name, path, known)
    return edges, external


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_the_import_reader_sees_function_level_and_relative_imports(tmp_path: Path) -> None:
    pkg = tmp_path / "poaql_dist" / "sub"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text(
        "def f():\n    from poaql_dist.sub import b\n    import ray.util\n    from . import c\n"
    )
    known = {"poaql_dist", "poaql_dist.sub", "poaql_dist.sub.a", "poaql_dist.sub.b"}
    known.add("poaql_dist.sub.c")
    inside, outside = imports_of("poaql_dist.sub.a", pkg / "a.py", known)
    assert inside == {"poaql_dist.sub.b", "poaql_dist.sub.c"}
    assert outside == {"ray"}
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_every_module_is_on_a_floor() -> None:
    for name in all_modules():
        floor_of(name)


def test_no_import_cycles() -> None:
    edges, _ = graph()
    assert cycles(edges) == []


def test_no_module_imports_a_higher_floor() -> None:
    edges, _ = graph()
    upward = [
        f"{a} ({FLOORS[floor_of(a)][0]}) imports {b} ({FLOORS[floor_of(b)][0]})"
        for a, targets in sorted(edges.items())
        for b in sorted(targets)
        if floor_of(b) > floor_of(a)
    ]
    assert upward == []


def test_only_ray_actors_imports_ray() -> None:
    _, external = graph()
    assert [m for m, names in sorted(external.items()) if "ray" in names] == [RAY_MODULE]


def ray_uses(path: Path) -> list[str]:
    """Where a module touches Ray beyond importing it: a name `ray` (`ray.get(...)`,
    `except ray.exceptions...`, `ray = ray_actors.ray`), an attribute `ray` (`self.ray.get`,
    `ray_actors.ray`) or an attribute `remote` (`actor.method.remote(...)`), as `line: what`."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Name) and node.id == "ray":
            found.append(f"{node.lineno}: ray")
        elif isinstance(node, ast.Attribute) and node.attr in ("ray", "remote"):
            found.append(f"{node.lineno}: .{node.attr}")
    return found


def test_the_ray_call_reader_sees_borrowed_ray_and_remote_calls(tmp_path: Path) -> None:
    module = tmp_path / "parts.py"
    module.write_text(
        "from poaql_dist.runtime import ray_actors\n"
        "ray = ray_actors.ray\n"
        "def f(actor, parts):\n"
        "    ref = actor.run.remote()\n"
        "    parts.ray.kill(actor)\n"
        "    try:\n"
        "        return ray.get(ref)\n"
        "    except ray.exceptions.RayActorError:\n"
        "        return 'ray.get'  # a string or a comment is no call\n"
    )
    assert ray_uses(module) == [
        "2: ray", "2: .ray", "4: .remote", "5: .ray", "7: ray", "8: ray"
    ]  # fmt: skip


def test_only_ray_actors_calls_ray() -> None:
    calls = [
        f"{name}:{use}"
        for name, path in all_modules().items()
        if name != RAY_MODULE
        for use in ray_uses(path)
    ]
    assert calls == [], "Ray calls belong in runtime/ray_actors.py"
