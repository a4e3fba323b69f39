"""The run configuration: frozen dataclasses whose defaults live here only.

YAML files in `configs/` hold overrides as nested mappings (`env:`, `model:`, `train:`,
`runtime:`); `--set section.key=value` overrides one field more. Unknown keys, wrong types and
impossible values are `ConfigError`s with a one-line message; the CLI turns them into exit 2.
The resolved config is saved in every run directory and checkpoint.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from poaql_dist.env.config import (
    BANS_MODE,
    CASE_FIELDS,
    LIFELONG,
    ONE_SHOT,
    PENALTY_MODE,
    PIBT_MODE,
    STAY_RULE,
    EnvConfig,
)
from poaql_dist.env.instance import InstanceError
from poaql_dist.env.sources import resolve_env
from poaql_dist.methods import METHOD_NAMES, POAQL, Method, method_of_name
from poaql_dist.thresholds import at_least, at_most

PRECISIONS = ("fp32", "bf16", "auto")
"""`train.precision` values (poaql_dist/learning/precision.py)."""

# The `train.method` strings, in the one order of poaql_dist.methods.METHODS.
METHODS = METHOD_NAMES
PLACEMENTS = ("PACK", "SPREAD", "STRICT_PACK", "STRICT_SPREAD")
# model.heuristic: the paper's Manhattan distance, or the BFS distance on the obstacle map.
MANHATTAN, COST_TO_GO = "manhattan", "cost_to_go"
HEURISTICS = (MANHATTAN, COST_TO_GO)

# The paper's Table II row per method (training case: SoC, complete rate, success rate); the
# default time-to-quality target. evaluation/cases.py keeps the full table of the paper.
PAPER_TABLE_II = {
    "poaql": (137.2, 0.98, 0.84),
    "iql-team": (174.4, 0.95, 0.58),
    "vdn": (287.2, 0.95, 0.58),
    "iql-penalty": (243.8, 0.88, 0.32),
    "poaql-penalty": (190.5, 0.96, 0.71),
}


class ConfigError(ValueError):
    """A bad config key or value."""


@dataclass(frozen=True)
class ModelConfig:
    """Network sizes (the paper does not give them; these fit a CPU)."""

    conv_channels: int = 16
    """Channels of the residual conv block over the local view."""
    feature_dim: int = 64
    """Length of each preprocessed feature vector before concatenation."""
    gru_hidden: int = 64
    """Hidden size of the GRU over view differences."""
    head_hidden: int = 128
    """Hidden size of the dueling value and advantage heads."""
    heuristic: str = MANHATTAN
    """What the networks add to their output and read as the goal: `manhattan` (the paper:
    H_e(a) = -(1 + |pos + delta_a - goal|_1), H_a = -|pos_j - goal_j|_1) or `cost_to_go` (the
    same with the BFS distance on the static obstacle map, agents ignored, and the goal input
    extended by the direction of a shortest-path step and the BFS distance). Checkpoints
    trained before this key existed are `manhattan`."""

    def __post_init__(self) -> None:
        if self.heuristic not in HEURISTICS:
            raise ConfigError(
                f"model.heuristic must be one of {', '.join(HEURISTICS)}, got {self.heuristic!r}"
            )


@dataclass(frozen=True)
class TrainConfig:
    """Learning settings; defaults are the paper's Table I where it gives one."""

    method: str = POAQL.name
    """poaql | iql-team | vdn | iql-penalty | poaql-penalty (poaql_dist/methods.py)."""
    n_step: int = 3
    """T of the T-step targets."""
    gamma: float = 1.0
    """Discount of rewards within and after the T steps."""
    lr: float = 1e-4
    """Adam learning rate."""
    batch_size: int = 64
    """Samples per buffer per update."""
    epsilon_start: float = 0.8
    """Initial exploration rate."""
    epsilon_end: float = 0.0
    """Final exploration rate."""
    epsilon_decay: float = 1e-5
    """Linear decrease of epsilon per env step."""
    target_update: int = 1000
    """Updates between hard copies into the target networks."""
    bootstrap: str = "taken"
    """Bootstrap action at t+T: `taken` (the executed one) or `greedy` (subteam argmax)."""
    returns_end_on_goal: bool = False
    """One-shot `stay` only (env.goal_rule: stay, env.tasks: one_shot): an agent's returns end
    at the first step that ends on its goal, and POAQL learns no egoistic value of an agent
    standing on its goal (docs/learning.md, "One-shot stay"). Off: the returns run until the
    whole team stands on its goals."""
    replay_capacity: int = 200_000
    """Samples per replay buffer."""
    learning_starts: int = 2_000
    """Samples in the egoistic buffer before the first update."""
    num_envs: int = 8
    """Envs per rollout (B)."""
    expert_envs: int = 0
    """Envs of each rollout (of num_envs) whose episodes PIBT plays instead of the policy:
    expert episodes in the replay (issue 19), stored and learned like the others (their
    bootstrap action is PIBT's executed one under `bootstrap: taken`). 0 = off."""
    chunk_steps: int = 16
    """Env steps per rollout chunk."""
    replay_ratio: float = 1.0
    """Samples drawn per sample inserted (egoistic buffer); sets updates per chunk."""
    total_env_steps: int = 400_000
    """Stop after this many env steps (over all envs)."""
    max_minutes: float = 0.0
    """Also stop after this much training wall-clock time, summed over resumed pieces (a run
    trained in pieces with --resume gets the same budget as one trained at once); 0 = none."""
    precision: str = "fp32"
    """The learner's compute precision: `fp32`; `bf16` (mixed: convolutions, linear layers and,
    on the CPU, the GRU's products in bfloat16; the parameters, Adam, dueling heads and loss in
    fp32; learning/precision.py); `auto` = bf16 where the learner's device multiplies it in
    hardware (a CPU with AVX512-BF16 or AMX, an Ampere-or-later GPU), else fp32. Acting is
    always fp32."""
    grad_clip: float = 10.0
    """Gradient norm clip; 0 disables."""
    eval_every: int = 20_000
    """Env steps between greedy evaluations; 0 disables."""
    eval_episodes: int = 50
    """Fixed-seed episodes per periodic evaluation (training case)."""
    checkpoint_every: int = 20_000
    """Env steps between checkpoints."""
    log_every: int = 2_000
    """Env steps between metric rows and progress lines."""
    seed: int = 0
    """Seed of envs, exploration and network initialisation."""
    max_skipped_updates: int = 100
    """Updates in a row whose loss or gradient is not finite (skipped: they never reach the
    parameters or Adam's moments) before the run stops with an error."""
    quality_target: str = "paper"
    """When the periodic evaluation first counts as good enough (time to quality): `paper`
    (the paper's Table II row for the method), `none`, or `soc=137.2,complete=0.98,success=0.84`
    (any subset; SoC at most, rates at least)."""

    @property
    def conflict_mode(self) -> str:
        return self.descriptor.conflict_mode

    @property
    def descriptor(self) -> Method:
        """The `Method` behind `method` (poaql_dist.methods)."""
        return method_of_name(self.method)


@dataclass(frozen=True)
class RuntimeConfig:
    """Where the parts run (serial or Ray)."""

    workers: int = 0
    """Rollout worker actors; 0 runs everything serially in this process."""
    replay_shards: int = 1
    """Replay actors (Ape-X style sharding)."""
    sync_every: int = 50
    """Learner updates between weight publications."""
    learners: int = 1
    """Learner ranks: data-parallel learner actors in one torch.distributed group (gloo on
    CPUs, NCCL when every rank has a GPU); gradients are averaged by all_reduce, so N ranks at
    train.batch_size each take one step on N x batch_size samples per buffer. > 1 needs Ray
    (runtime.workers >= 1)."""
    learner_placement: str = "PACK"
    """Ray placement-group strategy of the learner ranks: PACK (one machine), SPREAD (a
    cluster), STRICT_PACK or STRICT_SPREAD."""
    learner_timeout_s: float = 120.0
    """A collective that waits longer than this fails (a rank died); the driver then rebuilds
    the group from the latest checkpoint."""
    learner_num_gpus: float = 0.0
    """GPUs for each learner rank (CPU when 0)."""
    worker_cpus: float = 1.0
    """Logical CPUs each rollout worker actor asks Ray for."""
    worker_nice: int = 0
    """Niceness added to each rollout worker process (0-19). Where workers and learner ranks
    share cores, ranks that wait on each other in every collective lose a whole update each
    time a worker preempts one of them; a positive value lets the ranks run first and the
    workers fill the gaps (the replay-ratio gate keeps the balance)."""
    learner_cpus: float = 1.0
    """Logical CPUs each learner rank asks for."""
    replay_cpus: float = 0.5
    """Logical CPUs each replay shard asks for."""
    max_rejected_chunks: int = 20
    """A rollout worker whose last this-many chunks were all rejected by the replay (values
    the env cannot produce: a bug or corruption on that worker) is restarted and reported."""
    max_replay_lag: int = 8
    """Batches the learner may fall behind the replay ratio before workers pause."""
    dashboard_port: int = 8266
    """Port of the status page (bound to dashboard_host); 0 picks a free port. Ray's own
    dashboard keeps its default 8265."""
    dashboard_host: str = "127.0.0.1"
    """Interface the status page binds to."""
    dashboard_token: str = ""
    """A token every request to the status page must carry (`?token=T` or `Authorization:
    Bearer T`; the printed URL carries it, `poaql status --url URL` passes it on): `auto` draws
    a random one at start, any other value is the token, "" asks for none (the page binds to
    loopback by default). Set it when dashboard_host is not loopback (docs/distributed.md)."""


@dataclass(frozen=True)
class Config:
    """A whole run."""

    name: str = "run"
    """Run name: the run directory is runs/<name>/."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """The warehouse environment (`env.*` keys)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """The network sizes (`model.*` keys)."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """The method and its learning settings (`train.*` keys)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """Where the parts run (`runtime.*` keys)."""

    def __post_init__(self) -> None:
        t = self.train
        if t.method not in METHODS:
            raise ConfigError(f"train.method must be one of {', '.join(METHODS)}, got {t.method!r}")
        if t.bootstrap not in ("taken", "greedy"):
            raise ConfigError(f"train.bootstrap must be taken or greedy, got {t.bootstrap!r}")
        if t.precision not in PRECISIONS:
            raise ConfigError(
                f"train.precision must be one of {', '.join(PRECISIONS)}, got {t.precision!r}"
            )
        # A bans method also trains under the PIBT shield (both learn the executed action,
        # docs/env.md); a penalty method's loss needs the penalty.
        allowed = (BANS_MODE, PIBT_MODE) if t.conflict_mode == BANS_MODE else (t.conflict_mode,)
        if self.env.conflict_mode not in allowed:
            raise ConfigError(
                f"train.method {t.method} needs env.conflict_mode="
                f"{' or '.join(allowed)}, got {self.env.conflict_mode}"
            )
        if method_of_name(t.method).joint and self.env.varies_agents:
            # A joint sample is one row of N agents; empty slots would need a mask in VDN's
            # sum and on the wire, which this project does not have.
            raise ConfigError(
                f"train.method {t.method} learns joint samples of env.num_agents agents: "
                f"env.instances cannot vary the agent count (an agents range)"
            )
        if method_of_name(t.method).team_reward and self.env.tasks == LIFELONG:
            # Each agent's returns end with its task; a team's never do (docs/learning.md).
            raise ConfigError(
                f"train.method {t.method} learns the team reward, which has no end under "
                f"env.tasks=lifelong: use poaql, iql-penalty or poaql-penalty"
            )
        if t.returns_end_on_goal:
            if (self.env.goal_rule, self.env.tasks) != (STAY_RULE, ONE_SHOT):
                raise ConfigError(
                    "train.returns_end_on_goal needs env.goal_rule=stay and env.tasks=one_shot, "
                    f"got {self.env.goal_rule} and {self.env.tasks}"
                )
            if method_of_name(t.method).team_reward:
                raise ConfigError(
                    f"train.returns_end_on_goal cuts each agent's own returns: train.method "
                    f"{t.method} learns the team reward"
                )
        for name in ("n_step", "batch_size", "num_envs", "chunk_steps", "target_update"):
            if getattr(t, name) < 1:
                raise ConfigError(f"train.{name} must be >= 1, got {getattr(t, name)}")
        if not 0 <= t.expert_envs <= t.num_envs:
            raise ConfigError(
                f"train.expert_envs must be in [0, train.num_envs={t.num_envs}], "
                f"got {t.expert_envs}"
            )
        if not 0.0 <= t.epsilon_end <= t.epsilon_start <= 1.0:
            raise ConfigError("train.epsilon_* must satisfy 0 <= epsilon_end <= epsilon_start <= 1")
        finite = 0 < t.lr < float("inf") and 0 < t.replay_ratio < float("inf")  # NaN fails too
        if not finite or t.replay_capacity < t.batch_size:
            raise ConfigError("train.lr and train.replay_ratio must be > 0, capacity >= batch")
        rt = self.runtime
        if rt.workers < 0 or rt.replay_shards < 1:
            raise ConfigError("runtime.workers must be >= 0 and runtime.replay_shards >= 1")
        if rt.learners < 1:
            raise ConfigError(f"runtime.learners must be >= 1, got {rt.learners}")
        if rt.learners > 1 and rt.workers == 0:
            raise ConfigError(
                f"runtime.learners={rt.learners} needs Ray: set runtime.workers >= 1 "
                "(the serial mode runs one learner in this process)"
            )
        if rt.learner_placement not in PLACEMENTS:
            raise ConfigError(
                f"runtime.learner_placement must be one of {', '.join(PLACEMENTS)}, "
                f"got {rt.learner_placement!r}"
            )
        if rt.max_rejected_chunks < 1:
            raise ConfigError("runtime.max_rejected_chunks must be >= 1")
        if not 0 <= rt.worker_nice <= 19:
            raise ConfigError(f"runtime.worker_nice must be in 0..19, got {rt.worker_nice}")
        if not rt.learner_timeout_s > 0:
            raise ConfigError("runtime.learner_timeout_s must be > 0")
        if t.max_skipped_updates < 1:
            raise ConfigError("train.max_skipped_updates must be >= 1")
        parse_quality_target(t.quality_target, t.method)  # raises ConfigError when malformed

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class QualityTarget:
    """Thresholds one periodic evaluation must meet together (None: not checked)."""

    soc: float | None = None
    complete: float | None = None
    success: float | None = None

    def met(self, soc: float, complete: float, success: float) -> bool:
        # The same rule as every goal check (thresholds.py): 3,960/4,000 meets 0.99.
        return (
            (self.soc is None or at_most(soc, self.soc))
            and (self.complete is None or at_least(complete, self.complete))
            and (self.success is None or at_least(success, self.success))
        )

    def describe(self) -> str:
        parts = []
        if self.soc is not None:
            parts.append(f"SoC <= {self.soc:g}")
        if self.complete is not None:
            parts.append(f"complete >= {self.complete:g}")
        if self.success is not None:
            parts.append(f"success >= {self.success:g}")
        return ", ".join(parts)


def parse_quality_target(text: str, method: str) -> QualityTarget | None:
    """`train.quality_target` -> thresholds, or None for `none`."""
    if text == "none":
        return None
    if text == "paper":
        soc, complete, success = PAPER_TABLE_II[method]
        return QualityTarget(soc, complete, success)
    values: dict[str, float] = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        key = key.strip()
        if key not in ("soc", "complete", "success") or key in values:
            raise ConfigError(
                f"train.quality_target: expected paper, none or soc=..,complete=..,success=.., "
                f"got {text!r}"
            )
        try:
            values[key] = float(value)
        except ValueError:
            raise ConfigError(f"train.quality_target: {key}={value!r} is not a number") from None
    return QualityTarget(**values)


# --------------------------------------------------------------------------------------------
def _coerce(value: Any, annotation: Any, where: str) -> Any:
    kind = annotation if isinstance(annotation, type) else typing.get_origin(annotation)
    if kind is typing.Literal:  # a rule name (env/config.py): its type here, its value there
        kind = type(typing.get_args(annotation)[0])
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if annotation is float and isinstance(value, str):
        # YAML 1.1 reads `1e-4` (no dot) as a string; users mean the number.
        try:
            return float(value)
        except ValueError:
            raise ConfigError(f"{where}: expected float, got {value!r}") from None
    if kind in (int, float, str, bool):
        if isinstance(value, bool) and kind is not bool:
            raise ConfigError(f"{where}: expected {kind.__name__}, got {value!r}")
        if not isinstance(value, kind):
            raise ConfigError(f"{where}: expected {kind.__name__}, got {value!r}")
        return value
    if isinstance(kind, types.UnionType) or kind is typing.Union:
        return value
    return value


def _build(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        path = f"{where}.{key}" if where else str(key)
        if key not in known:
            raise ConfigError(f"unknown config key {path!r} (valid: {', '.join(known)})")
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = _build(typing.cast(type, hint), value, path)
        else:
            kwargs[key] = _coerce(value, hint, path)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(str(exc)) from None


def _yaml_problem(exc: yaml.YAMLError, text: str) -> str:
    """What is wrong with a YAML text, in one line, and where (line and column)."""
    problem = " ".join(str(getattr(exc, "problem", None) or str(exc).splitlines()[0]).split())
    mark = getattr(exc, "problem_mark", None)
    if mark is not None:
        return f"{problem}, line {mark.line + 1} column {mark.column + 1}"
    position = getattr(exc, "position", None)  # a ReaderError (a control character)
    if isinstance(position, int):
        before = text[:position]
        line, column = before.count("\n") + 1, position - before.rfind("\n")
        return f"{problem}, line {line} column {column}"
    return problem


def _parse_value(text: str, key: str = "") -> Any:
    """A `--set KEY=VALUE` value as YAML reads it; YAML that cannot be read (a control
    character, an unclosed bracket) is one ConfigError line naming the key."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        hint = ""
        if isinstance(exc, yaml.reader.ReaderError):
            hint = '; a control character can be written as an escape in double quotes ("\\x1b")'
        raise ConfigError(
            f"--set {key or 'value'!r}: not valid YAML ({_yaml_problem(exc, text)}){hint}"
        ) from None


def _read_yaml(path: Path) -> Any:
    """A config file's YAML; a file that is not UTF-8 text or not YAML (a control character,
    an unclosed bracket) is one ConfigError line naming the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte offset {exc.start})") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({_yaml_problem(exc, text)})") from None


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in override.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _with_base(data: dict[str, Any], path: Path, depth: int = 0) -> dict[str, Any]:
    """`base: other.yaml` (relative to this file) supplies overrides this file refines."""
    base = data.pop("base", None)
    if base is None:
        return data
    if depth > 8:
        raise ConfigError(f"{path}: `base:` chain too deep (a cycle?)")
    base_path = path.parent / str(base)
    if not base_path.is_file():
        raise ConfigError(f"{path}: base config not found: {base_path}")
    loaded = _read_yaml(base_path) or {}
    if not isinstance(loaded, dict):
        raise ConfigError(f"{base_path}: the top level must be a mapping")
    loaded.pop("name", None)
    return _merge(_with_base(loaded, base_path, depth + 1), data)


def config_from_dict(data: dict[str, Any]) -> Config:
    cfg: Config = _build(Config, data, "")
    return cfg


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Defaults, then the YAML file's overrides, then `key.sub=value` overrides."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        loaded = _read_yaml(p) or {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"{p}: the top level must be a mapping")
        data = _with_base(loaded, p)
        data.setdefault("name", p.stem)
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        node: dict[str, Any] = {}
        cursor = node
        parts = key.strip().split(".")
        for part in parts[:-1]:
            cursor = cursor.setdefault(part, {})
        cursor[parts[-1]] = _parse_value(text, key.strip())
        data = _merge(data, node)
    # Penalty methods imply the penalty conflict mode unless the file says otherwise.
    method = data.get("train", {}).get("method", TrainConfig.method)
    if method in METHODS and method_of_name(method).conflict_mode == PENALTY_MODE:
        data = _merge({"env": {"conflict_mode": PENALTY_MODE}}, data)
    cfg = config_from_dict(data)
    # env.map_file / env.instances: read the maps here, where the user's config is built, and
    # set height x width to their canvas (a saved config is already resolved, so loading a
    # checkpoint with config_from_dict needs no map file).
    try:
        env = resolve_env(cfg.env)
    except InstanceError as exc:
        raise ConfigError(str(exc)) from None
    return cfg if env is cfg.env else dataclasses.replace(cfg, env=env)


def save_config(cfg: Config, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))


def parse_env_overrides(settings: Sequence[str]) -> dict[str, Any]:
    """`--set env.KEY=VALUE` settings of a play (`poaql eval`, `poaql render`) as EnvConfig
    fields with checked types: `["env.max_neighbors=4"]` -> `{"max_neighbors": 4}`. The case
    gives the size, density, agents, map and instances (`env.config.CASE_FIELDS`, the horizon
    excepted: `env.max_steps` may be set), so those keys are refused, as are non-env keys."""
    hints = typing.get_type_hints(EnvConfig)
    settable = [
        f.name for f in fields(EnvConfig) if f.name not in CASE_FIELDS or f.name == "max_steps"
    ]
    out: dict[str, Any] = {}
    for item in settings:
        key, sep, text = item.partition("=")
        if not sep or not key.startswith("env."):
            raise ConfigError(f"--set {item!r}: expected env.KEY=VALUE (e.g. env.max_neighbors=4)")
        name = key[len("env.") :]
        if name not in settable:
            raise ConfigError(
                f"--set {item!r}: env.{name} cannot be set for a play "
                f"(settable: {', '.join(settable)}; the case gives the map, size and agents)"
            )
        out[name] = _coerce(_parse_value(text, key), hints[name], key)
    try:
        EnvConfig(**out)  # the values' own checks (ranges, choices), on the defaults
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return out


def resources_needed(cfg: Config) -> dict[str, float]:
    """The Ray resources a distributed run's actors ask for in all: the one rule that sizes a
    local Ray instance (runtime/distributed.py), refuses a cluster too small at start
    (`check_resources`) and gates `deploy/train.py`. An actor Ray cannot place waits forever,
    so a run that needs more than the cluster has must not start."""
    rt = cfg.runtime
    return {
        "CPU": rt.workers * rt.worker_cpus
        + rt.learners * rt.learner_cpus
        + rt.replay_shards * rt.replay_cpus,
        "GPU": rt.learners * rt.learner_num_gpus,
    }
