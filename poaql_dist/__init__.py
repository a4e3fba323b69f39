"""POAQL distributed actor-learner for warehouse MAPF."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from poaql_dist import numba_cache

numba_cache.configure()  # before any module defines a kernel (numba_cache.py says why)

if TYPE_CHECKING:
    from poaql_dist.env.batched import WarehouseEnv
    from poaql_dist.env.config import EnvConfig
    from poaql_dist.pettingzoo_env import WarehouseParallelEnv

__all__ = ["make_env", "make_pettingzoo_env"]


def make_env(
    size: int = 10,
    density: float = 0.2,
    agents: int = 10,
    batch: int = 1,
    autoreset: bool = True,
    **overrides: Any,
) -> WarehouseEnv:
    """The native batched env: `batch` envs on random `size` x `size` instances with obstacle
    `density` and `agents` agents each. `overrides` are further `EnvConfig` fields (`height` /
    `width` take precedence over `size`). Seeds go to `env.reset(seed)` (env b gets seed + b)."""
    from poaql_dist.env.batched import WarehouseEnv
    from poaql_dist.env.config import EnvConfig

    if "num_agents" in overrides:
        raise TypeError("make_env: pass the agent count as agents=, not num_agents=")
    if "seed" in overrides:
        raise TypeError("make_env: the native env is seeded by env.reset(seed), not make_env")
    fields: dict[str, Any] = {"height": size, "width": size}
    fields.update(overrides)
    config = EnvConfig(density=density, num_agents=agents, **fields)
    return WarehouseEnv(config, batch=batch, autoreset=autoreset)


def make_pettingzoo_env(
    size: int = 10,
    density: float = 0.2,
    agents: int = 10,
    seed: int | None = None,
    trained: EnvConfig | None = None,
    **env_overrides: Any,
) -> WarehouseParallelEnv:
    """A PettingZoo parallel env (see `poaql_dist.pettingzoo_env.make_pettingzoo_env`)."""
    from poaql_dist import pettingzoo_env

    return pettingzoo_env.make_pettingzoo_env(size, density, agents, seed, trained, **env_overrides)
