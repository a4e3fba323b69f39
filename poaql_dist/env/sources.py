"""Where the episodes' instances come from: random grids, a map file, or a weighted mix.

`env.map_file` and `env.instances` (poaql_dist/env/config.py) name the sources. The batched
env has one height x width and one number of agent slots for all its envs, so:

- the env's grid is a *canvas* as large as the largest source (height = the largest source
  height, width = the largest width); a smaller instance sits at the top-left and every canvas
  cell outside it is an obstacle, which the local views already show as they show the world
  beyond the edge;
- a source places `env.num_agents` agents, or, with `agents: [low, high]`, a count drawn
  uniformly each episode (no draw for a single count, so the streams of fixed-count configs
  are unchanged); the env leaves the slots above an episode's count empty (docs/env.md,
  "Agent slots").

`resolve_env(cfg)` reads the maps, checks them and returns the config with height/width set to
the canvas; `load_config` calls it, so `--set env.map_file=my.map` is all a user writes.
`source_for(cfg)` is the env's default instance source. Every draw of an episode (which
source, size, density, starts, goals) comes from that env's generator, so a seed still names an
episode. A request that cannot be met is a one-line `InstanceError`.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from poaql_dist.env.config import LIFELONG, EnvConfig, SourceSpec
from poaql_dist.env.distances import largest_component
from poaql_dist.env.instance import Instance, InstanceError
from poaql_dist.env.instances import cells_needed, random_instance
from poaql_dist.env.movingai import benchmark_maps_dir, instance_from_map, load_map

# Draws the instance of env `index` for its next episode from that env's generator.
InstanceSource = Callable[[int, np.random.Generator], Instance]

MOVINGAI_PREFIX = "movingai:"
"""`movingai:NAME` is NAME in `benchmark_maps_dir()`."""
REPOSITORY = Path(__file__).resolve().parents[2]
"""The folder that holds the `poaql_dist` package: the repository in a checkout. Saved
configs name a map file inside it relative to it (`portable`), and a relative path that names
no file from the current directory is looked up from here (`map_path`)."""


def map_path(text: str) -> Path:
    """The file a `map_file` (or `problem`) value names: `movingai:NAME` in the benchmark maps
    folder (which must exist); an absolute path as it is; a relative path from the current
    directory, else, when it names nothing there, from `REPOSITORY` (saved configs name the
    repository's files so, and so does a committed checkpoint's config)."""
    if text.startswith(MOVINGAI_PREFIX):
        root = benchmark_maps_dir()
        if not root.is_dir():
            raise InstanceError(
                f"{text}: the MovingAI maps folder {root} does not exist "
                f"(set $POAQL_MOVINGAI_DIR to the folder of the .map files)"
            )
        return root / text[len(MOVINGAI_PREFIX) :]
    path = Path(text)
    if path.is_absolute() or path.exists() or not (REPOSITORY / path).exists():
        return path
    return REPOSITORY / path


def portable(text: str) -> str:
    """How a resolved (and so a saved) config names the file `text` names, so that it reads
    the same from any directory, and a run's or checkpoint's config.yaml names no path of the
    machine it ran on where it need not: `movingai:NAME` as written (each machine resolves
    it); a file inside `REPOSITORY` relative to it, in `/` form; any other file by its
    absolute path (Ray workers and `--resume` may run in another directory). Idempotent."""
    if text.startswith(MOVINGAI_PREFIX):
        return text
    path = map_path(text)
    if path.resolve().is_relative_to(REPOSITORY):
        return path.resolve().relative_to(REPOSITORY).as_posix()
    return os.path.abspath(path)


@functools.lru_cache(maxsize=32)
def _cached_map(path: str, mtime_ns: int, size: int) -> np.ndarray:
    grid = load_map(path)
    grid.setflags(write=False)  # shared by every caller
    return grid


def read_map(text: str, where: str) -> np.ndarray:
    """Obstacles of the map `text` names; missing and malformed files are one-line errors
    that start with `where` (the config key)."""
    path = map_path(text)
    if not path.is_file():
        raise InstanceError(f"{where}: map file not found: {path}")
    stat = path.stat()
    try:
        return _cached_map(str(path.resolve()), stat.st_mtime_ns, stat.st_size)
    except InstanceError as exc:
        raise InstanceError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class Source:
    """One checked source: its weight, the largest grid it draws and how it draws."""

    weight: float
    height: int
    width: int
    label: str
    """The map's stem (map sources); instance names are `map-<label>-n<N>`."""
    obstacles: np.ndarray | None = None
    """Map sources: the map's obstacles."""
    sides: tuple[int, int] = (0, 0)
    """Random sources: inclusive range of the square side."""
    densities: tuple[float, float] = (0.0, 0.0)
    """Random sources: range of the obstacle density."""
    agents: tuple[int, int] = (0, 0)
    """Inclusive range of the agent count; (0, 0): env.num_agents."""
    instance: Instance | None = None
    """Problem sources (a LoRR problem): the one instance every episode plays."""

    def draw_count(self, num_agents: int, rng: np.random.Generator) -> int:
        """This episode's agent count (drawn only for a range)."""
        if self.instance is not None:
            return self.instance.num_agents
        lo, hi = self.agents
        if lo == 0:
            return num_agents
        return int(rng.integers(lo, hi + 1)) if lo < hi else lo

    def draw(self, num_agents: int, rng: np.random.Generator) -> Instance:
        """An instance of this source, at its own size (not yet on the canvas)."""
        if self.instance is not None:  # a problem: its starts and task list, nothing drawn
            return self.instance
        if self.obstacles is not None:
            return instance_from_map(
                self.obstacles, num_agents, rng, name=f"map-{self.label}-n{num_agents}"
            )
        lo, hi = self.sides
        side = int(rng.integers(lo, hi + 1)) if lo < hi else lo
        dlo, dhi = self.densities
        density = float(rng.uniform(dlo, dhi)) if dlo < dhi else dlo
        inst = random_instance(side, side, density, num_agents, rng)
        return dataclasses.replace(inst, name=f"random-{side}x{side}-d{density:.2g}-n{num_agents}")


def _map_source(spec: SourceSpec, where: str, num_agents: int) -> Source:
    assert spec.map_file is not None
    grid = read_map(spec.map_file, where)
    cells = np.flatnonzero(largest_component(grid))
    num_agents = spec.agents[1] if spec.agents else num_agents
    need = cells_needed(num_agents)
    name = map_path(spec.map_file).name
    if cells.size < need:
        agents = "1 agent needs" if num_agents == 1 else f"{num_agents} agents need"
        raise InstanceError(
            f"{where}: {name}: its largest connected component has {cells.size} free cells, "
            f"fewer than the {need} that {agents}"
        )
    h, w = grid.shape
    return Source(spec.weight, h, w, Path(name).stem, obstacles=grid, agents=spec.agents or (0, 0))


def _problem_source(spec: SourceSpec, where: str, cfg: EnvConfig) -> Source:
    """A LoRR problem (env/lorr.py): every episode plays its starts and task streams."""
    from poaql_dist.env.lorr import read_problem  # here: only problem sources need it

    assert spec.problem is not None
    if cfg.tasks != LIFELONG:
        raise InstanceError(f"{where}: a LoRR problem plays lifelong tasks: set env.tasks=lifelong")
    try:
        inst = read_problem(map_path(spec.problem)).instance()
    except InstanceError as exc:
        raise InstanceError(f"{where}: {exc}") from None
    if inst.num_agents > cfg.num_agents:
        raise InstanceError(
            f"{where}: the problem's teamSize {inst.num_agents} exceeds env.num_agents "
            f"{cfg.num_agents} (the env's agent slots): set env.num_agents={inst.num_agents}"
        )
    label = Path(spec.problem).stem
    return Source(spec.weight, inst.height, inst.width, label, instance=inst)


def load_sources(cfg: EnvConfig) -> list[Source] | None:
    """The checked sources of `env.map_file` / `env.instances`; None for plain random grids."""
    if cfg.map_file:
        return [_map_source(SourceSpec(map_file=cfg.map_file), "env.map_file", cfg.num_agents)]
    if cfg.instances is None:
        return None
    out = []
    for i, spec in enumerate(cfg.instances):
        if spec.problem is not None:
            out.append(_problem_source(spec, f"env.instances[{i}].problem", cfg))
        elif spec.map_file is not None:
            out.append(_map_source(spec, f"env.instances[{i}].map_file", cfg.num_agents))
        else:
            assert spec.size is not None  # parse_source guarantees a map file or a size
            densities = spec.density or (cfg.density, cfg.density)
            most = spec.agents[1] if spec.agents else cfg.num_agents
            _check_worst_grid(spec.size[0], densities[1], most, f"env.instances[{i}]")
            side = spec.size[1]
            out.append(
                Source(
                    spec.weight, side, side, "random", sides=spec.size, densities=densities,
                    agents=spec.agents or (0, 0),
                )
            )  # fmt: skip
    return out


def _check_worst_grid(side: int, density: float, num_agents: int, where: str) -> None:
    """Refuse a random source whose smallest, densest grid cannot hold the agents: one trial
    of `random_instance` (its 100 map draws) at that corner, with a fixed generator, so the
    error comes at load time instead of from a rollout worker hours into training."""
    try:
        random_instance(side, side, density, num_agents, np.random.default_rng(0))
    except InstanceError as e:
        raise InstanceError(
            f"{where}: its smallest, densest grid ({side}x{side}, density {density:g}) cannot "
            f"hold {num_agents} agents: {e}"
        ) from None


def canvas_of(sources: Sequence[Source]) -> tuple[int, int]:
    """(height, width) of the env's grid: the largest source height and width."""
    return max(s.height for s in sources), max(s.width for s in sources)


def _describe(cfg: EnvConfig) -> str:
    return "env.map_file" if cfg.map_file else "env.instances"


def resolve_env(cfg: EnvConfig) -> EnvConfig:
    """`cfg` with height/width set to the canvas of its map file or mix (unchanged without one).

    Reads and checks every map. A height or width left at its default gives way to the
    canvas; any other value that differs from it is an error (a value that equals the default
    cannot be told from an unset one, so it gives way too). Map paths become `portable`
    (`movingai:` names and files of the repository as written from its root, other files
    absolute). Idempotent: a resolved config resolves to itself.
    """
    sources = load_sources(cfg)
    if sources is None:
        return cfg
    h, w = canvas_of(sources)
    defaults = {f.name: f.default for f in dataclasses.fields(EnvConfig)}
    for key, value, need in (("height", cfg.height, h), ("width", cfg.width, w)):
        if value not in (need, defaults[key]):
            raise InstanceError(
                f"env.{key}={value} disagrees with the {h}x{w} canvas of {_describe(cfg)} "
                f"(its largest source): leave env.height and env.width unset or set them to "
                f"{h} and {w}"
            )
    instances = cfg.instances
    if instances is not None:
        instances = tuple(
            dataclasses.replace(s, map_file=portable(s.map_file))
            if s.map_file
            else dataclasses.replace(s, problem=portable(s.problem))
            if s.problem
            else s
            for s in instances
        )
    map_file = portable(cfg.map_file) if cfg.map_file else ""
    return dataclasses.replace(cfg, height=h, width=w, map_file=map_file, instances=instances)


def map_digests(cfg: EnvConfig) -> dict[str, str]:
    """sha256 of every map file the env trains on (`env.map_file`, the map entries of
    `env.instances`), keyed by the config's value: a checkpoint records them, so that a resumed
    run refuses a map that changed under the same name (runtime/driver.py)."""
    import hashlib

    names = [cfg.map_file] if cfg.map_file else []
    names += [s.map_file for s in cfg.instances or () if s.map_file]
    out = {}
    for name in names:
        path = map_path(name)
        out[name] = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""
    for s in cfg.instances or ():
        if s.problem:  # a LoRR problem: its JSON and the map, agents and tasks it names
            out[s.problem] = _problem_digest(map_path(s.problem))
    return out


def _problem_digest(path: Path) -> str:
    """sha256 over a problem JSON and the files it names ("" if it cannot be read)."""
    import hashlib
    import json

    try:
        data = json.loads(path.read_text())
        files = [path] + [path.parent / data[k] for k in ("mapFile", "agentFile", "taskFile")]
        digest = hashlib.sha256()
        for f in files:
            digest.update(f.read_bytes())
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    return digest.hexdigest()


def random_source(config: EnvConfig) -> InstanceSource:
    """A new random instance each episode (the training case)."""

    def draw(index: int, rng: np.random.Generator) -> Instance:
        return random_instance(config.height, config.width, config.density, config.num_agents, rng)

    return draw


def _on_canvas(inst: Instance, height: int, width: int) -> Instance:
    """`inst` at the top-left of a height x width grid whose other cells are obstacles."""
    if inst.obstacles.shape == (height, width):
        return inst
    grid = np.ones((height, width), dtype=np.bool_)
    grid[: inst.height, : inst.width] = inst.obstacles
    return dataclasses.replace(inst, obstacles=grid)


def source_for(cfg: EnvConfig) -> InstanceSource:
    """The env's default source: random grids of height x width, or the map file / weighted
    mix, each episode's source drawn with `Generator.choice(len, p=weights / sum)` (no draw
    for a single source), its instance placed on the canvas. `cfg` must be resolved
    (`resolve_env`): its height x width must be the canvas."""
    sources = load_sources(cfg)
    if sources is None:
        return random_source(cfg)
    h, w = canvas_of(sources)
    if (cfg.height, cfg.width) != (h, w):
        raise InstanceError(
            f"the env is {cfg.height}x{cfg.width} but {_describe(cfg)} needs a {h}x{w} canvas: "
            f"build the config with poaql_dist.env.sources.resolve_env"
        )
    weights = np.array([s.weight for s in sources], dtype=np.float64)
    p = weights / weights.sum()
    n = cfg.num_agents

    def draw(index: int, rng: np.random.Generator) -> Instance:
        k = int(rng.choice(len(sources), p=p)) if len(sources) > 1 else 0
        return _on_canvas(sources[k].draw(sources[k].draw_count(n, rng), rng), h, w)

    return draw
