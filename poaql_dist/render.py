"""Pictures of episodes: an animated GIF of a rollout, or a PNG of its first and last frame.

Rendering is for looking at behaviour (deadlocks, who pushes whom), not for metrics, so it
runs a single env (batch 1) and takes any `act` callable: the reference policies here, and
learned policies later through `render_rollout`. Matplotlib runs on the `Agg` backend, so it
works on headless machines.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.axes import Axes
from matplotlib.collections import EllipseCollection, PatchCollection
from matplotlib.colors import ListedColormap
from matplotlib.patches import Rectangle

from poaql_dist.env.batched import AgentObs, WarehouseEnv
from poaql_dist.env.config import LIFELONG, ONE_SHOT, STAY_RULE, EnvConfig
from poaql_dist.env.rules import IDLE
from poaql_dist.policies.reference import make_policy

# Headless: no display on training and CI machines. Set before any figure exists.
matplotlib.use("Agg")

ActFn = Callable[[WarehouseEnv, AgentObs], tuple[np.ndarray, np.ndarray]]

# Agent fill by status (moving, loading, idle); per-agent colours mark the goal squares.
STATUS_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c")
_MAP_CMAP = ListedColormap(["white", "#4d4d4d"])
SMALL_MAP = 20  # maps up to this side get agent indices and grid lines
GIF_FPS = 4


class Frame(NamedTuple):
    """What one picture needs; positions and statuses change every step, the map does not,
    and the goals only under lifelong tasks (a new goal appears when a task is done)."""

    pos: np.ndarray
    status: np.ndarray
    step: int
    goals: np.ndarray
    tasks: int | None = None
    """Tasks completed so far (lifelong episodes; None: one-shot, the title counts idle)."""
    done_label: str = "complete"
    """The title's word for the idle agents it counts: `on goal` under one-shot `stay`, where
    the frame's status shows an agent standing on its goal as idle (nobody is idle there)."""


def _agent_colors(n: int) -> np.ndarray:
    """Distinct per-agent RGBA colours, lightened for the goal squares."""
    base = plt.get_cmap("tab20")(np.arange(n) % 20)
    return base * 0.6 + 0.4 * np.array([1.0, 1.0, 1.0, 1.0])


def draw_frame(
    ax: Axes,
    obstacles: np.ndarray,
    pos: np.ndarray,
    goals: np.ndarray,
    status: np.ndarray,
    step: int,
    title: str = "",
    tasks: int | None = None,
    done_label: str = "complete",
) -> None:
    """Draw one state on `ax` (cleared first): obstacles [H,W] bool, pos/goals [N,2] (row,
    col), status [N]. The title line adds the step and the number of completed tasks (one-shot:
    the idle agents, counted as `done_label`)."""
    ax.clear()
    h, w = obstacles.shape
    n = pos.shape[0]
    small = max(h, w) <= SMALL_MAP
    ax.imshow(obstacles, cmap=_MAP_CMAP, vmin=0, vmax=1, interpolation="nearest")
    if small:
        ax.set_xticks(np.arange(-0.5, w, 1.0), minor=True)
        ax.set_yticks(np.arange(-0.5, h, 1.0), minor=True)
        ax.grid(which="minor", color="#bbbbbb", linewidth=0.5)
    ax.tick_params(which="both", bottom=False, left=False, labelbottom=False, labelleft=False)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    colors = _agent_colors(n)
    squares = [Rectangle((g[1] - 0.4, g[0] - 0.4), 0.8, 0.8) for g in goals]
    ax.add_collection(
        PatchCollection(squares, facecolors="none", edgecolors=colors, linewidths=1.5)
    )
    fills = np.array(STATUS_COLORS)[np.asarray(status, dtype=np.int64)]
    ax.add_collection(
        EllipseCollection(
            np.full(n, 0.7),
            np.full(n, 0.7),
            np.zeros(n),
            units="xy",
            offsets=np.stack([pos[:, 1], pos[:, 0]], axis=1).astype(float),
            offset_transform=ax.transData,
            facecolors=fills,
            edgecolors=colors,
            linewidths=1.0,
        )
    )
    if small:
        for i in range(n):
            ax.text(pos[i, 1], pos[i, 0], str(i), ha="center", va="center", fontsize=7, color="w")
            dark = colors[i] * np.array([0.6, 0.6, 0.6, 1.0])
            ax.text(
                goals[i, 1], goals[i, 0], str(i), ha="center", va="center", fontsize=6,
                color=dark, clip_on=True,  # a window's goals may lie beyond its edges
            )  # fmt: skip
    done = int((np.asarray(status) == IDLE).sum())
    head = f"{title} | " if title else ""
    tail = f"tasks done {tasks}" if tasks is not None else f"{done_label} {done}/{n}"
    ax.set_title(f"{head}step {step} | {tail}", fontsize=9)


def _rollout(env: WarehouseEnv, act_fn: ActFn, seed: int) -> list[Frame]:
    """Run env 0 from a reset to the end of its first episode, one frame per state."""
    if env.batch != 1:
        raise ValueError(f"rendering runs one env; got a batch of {env.batch}")
    obs = env.reset(seed=seed)
    k = int(env.count[0])  # the episode's agents (the env's slots above it are empty)
    lifelong = env.config.tasks == LIFELONG
    tasks = 0 if lifelong else None
    # One-shot `stay`: every agent stays moving; one standing on its goal is drawn as idle.
    stay = env.config.goal_rule == STAY_RULE and env.config.tasks == ONE_SHOT
    label = "on goal" if stay else "complete"

    def frame(pos: np.ndarray, status: np.ndarray, goals: np.ndarray) -> Frame:
        if stay:
            status = np.where((pos == goals).all(-1), IDLE, status).astype(status.dtype)
        return Frame(pos, status, len(frames), goals, tasks, label)

    frames: list[Frame] = []
    frames.append(frame(env.pos[0, :k].copy(), env.status[0, :k].copy(), env.goals[0, :k].copy()))
    while True:
        proposed, ranking = act_fn(env, obs)
        res = env.step(proposed, ranking)
        # final_obs holds the end state even when the env auto-resets inside the step.
        last = res.final_obs if res.final_obs is not None else res.obs
        # The goal of the state shown: goal = position + goal offset (lifelong goals change).
        pos = last.position[0, :k].astype(np.int64)
        goals = pos + last.goal_offset[0, :k].astype(np.int64)
        if tasks is not None and res.task_done is not None:
            tasks += int(res.task_done[0].sum())
        frames.append(frame(pos, last.status[0, :k].copy(), goals))
        if res.episodes:
            return frames
        obs = res.obs


def _subsample(frames: list[Frame], max_frames: int | None) -> list[Frame]:
    """At most max_frames frames, evenly spaced, always keeping the first and the last."""
    if max_frames is None or len(frames) <= max_frames:
        return frames
    if max_frames < 2:
        raise ValueError(f"max_frames must be >= 2, got {max_frames}")
    keep = np.unique(np.linspace(0, len(frames) - 1, max_frames).round().astype(np.int64))
    return [frames[k] for k in keep]


Window = tuple[int, int, int, int]
"""(first row, first column, height, width) of the part of the map drawn."""


def _crop(
    obstacles: np.ndarray, frames: list[Frame], window: Window
) -> tuple[np.ndarray, list[Frame]]:
    """The window of the map, and each frame's agents that stand in it, in its coordinates
    (their goals too, which may lie outside and are clipped by the axes)."""
    r0, c0, h, w = window
    big_h, big_w = obstacles.shape
    if h < 1 or w < 1 or r0 < 0 or c0 < 0 or r0 + h > big_h or c0 + w > big_w:
        raise ValueError(
            f"render: window {r0},{c0},{h},{w} (row, col, height, width) is not inside the "
            f"{big_h}x{big_w} map"
        )
    off = np.array([r0, c0], dtype=np.int64)
    out = []
    for fr in frames:
        r, c = fr.pos[:, 0], fr.pos[:, 1]
        inside = (r >= r0) & (r < r0 + h) & (c >= c0) & (c < c0 + w)
        out.append(
            fr._replace(pos=fr.pos[inside] - off, status=fr.status[inside],
                        goals=fr.goals[inside] - off)
        )  # fmt: skip
    return obstacles[r0 : r0 + h, c0 : c0 + w], out


def render_rollout(
    env: WarehouseEnv,
    act_fn: ActFn,
    out_path: str | Path,
    title: str = "",
    seed: int = 0,
    max_frames: int | None = None,
    window: Window | None = None,
) -> Path:
    """Reset `env` (batch 1) with `seed`, play one episode with `act_fn(env, obs) ->
    (proposed, ranking)` and write it: `.gif` animates every frame (or `max_frames` of them,
    evenly spaced), `.png` shows the first and the last frame side by side. `window` draws
    that part of the map only, with the agents standing in it."""
    out = Path(out_path)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".png"):
        raise ValueError(f"render: output must end in .gif or .png, got {out.name!r}")
    frames = _subsample(_rollout(env, act_fn, seed), max_frames)
    obstacles = env.obstacles[0].copy()
    if window is not None:
        obstacles, frames = _crop(obstacles, frames, window)
    out.parent.mkdir(parents=True, exist_ok=True)
    side = 5.0 * max(1.0, obstacles.shape[1] / max(obstacles.shape[0], 1))
    if suffix == ".png":
        fig, axes = plt.subplots(1, 2, figsize=(2 * side, side))
        for ax, fr in zip(axes, (frames[0], frames[-1]), strict=True):
            draw_frame(
                ax, obstacles, fr.pos, fr.goals, fr.status, fr.step, title, fr.tasks,
                fr.done_label,
            )  # fmt: skip
        fig.tight_layout()
        fig.savefig(out, dpi=100)
        plt.close(fig)
        return out
    fig, ax = plt.subplots(figsize=(side, side))

    def update(k: int) -> list:
        fr = frames[k]
        draw_frame(
            ax, obstacles, fr.pos, fr.goals, fr.status, fr.step, title, fr.tasks, fr.done_label
        )
        return []

    anim = FuncAnimation(fig, update, frames=len(frames), blit=False)
    anim.save(str(out), writer=PillowWriter(fps=GIF_FPS), dpi=80)
    plt.close(fig)
    return out


def render_episode(
    env_config: EnvConfig,
    policy_name: str,
    seed: int,
    out_path: str | Path,
    max_frames: int | None = None,
) -> Path:
    """One random-instance episode (the instance drawn from `seed`) with a reference policy
    (`random`, `greedy` or `pibt`), written as by `render_rollout`."""
    policy = make_policy(policy_name, seed=seed)
    env = WarehouseEnv(env_config, batch=1, autoreset=False)
    return render_rollout(env, policy.act, out_path, policy_name, seed, max_frames)
