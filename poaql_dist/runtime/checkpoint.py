"""Checkpoints: written atomically (temp file + rename), config inside, loaded weights-only.

A directory keeps the newest `keep` files `ckpt-<env_steps>.pt`; `load_latest` falls back to
the previous one (with a warning) when the newest is corrupt or truncated.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path
from typing import Any

import torch

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be read."""


def save_checkpoint(
    directory: str | Path, env_steps: int, payload: dict[str, Any], keep: int = 3
) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"ckpt-{env_steps:012d}.pt"
    tmp = directory / f".{path.name}.tmp"
    torch.save({"format_version": FORMAT_VERSION, **payload}, tmp)
    os.replace(tmp, path)
    for old in sorted(directory.glob("ckpt-*.pt"))[:-keep]:
        old.unlink()
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        return load_latest(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated ({first[:120]})"
        ) from None
    if not isinstance(data, dict) or data.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} is not a poaql-dist checkpoint (format {FORMAT_VERSION})"
        )
    return data


def load_latest(directory: str | Path) -> dict[str, Any]:
    """The newest readable checkpoint of a run's checkpoint directory (or of RUN_DIR)."""
    directory = Path(directory)
    if (directory / "checkpoints").is_dir():
        directory = directory / "checkpoints"
    candidates = sorted(directory.glob("ckpt-*.pt"), reverse=True)
    if not candidates:
        raise CheckpointError(f"no checkpoint in {directory}")
    errors = []
    for path in candidates:
        try:
            data = load_checkpoint(path)
        except CheckpointError as exc:
            errors.append(str(exc))
            print(f"warning: {exc}; trying the previous checkpoint", file=sys.stderr)
            continue
        data["path"] = str(path)
        return data
    raise CheckpointError(f"no readable checkpoint in {directory}: {errors[0]}")


def run_dir_of(path: str | Path) -> Path:
    """The run folder behind a checkpoint path: a run folder, its checkpoints/, or a .pt file
    in either (an exported checkpoint's folder is its own run folder)."""
    folder = Path(path) if Path(path).is_dir() else Path(path).parent
    return folder.parent if folder.name == "checkpoints" else folder


# Files of a run that travel with an exported policy (whichever exist).
EXPORTED_RUN_FILES = ("config.yaml", "metrics.parquet", "learning_curves.png")


def export_policy(source: str | Path, out_dir: str | Path) -> Path:
    """A small, evaluate-and-render-only copy of a checkpoint (file, checkpoints/ or run dir):
    the online networks, the resolved config and the counters; no target net, optimiser or
    replay, so it cannot `--resume`. The run's metrics and curves are copied beside it."""
    run_dir = run_dir_of(source)
    out = Path(out_dir)
    # Never write into the run itself (the slim copy would replace its newest checkpoint and
    # prune the others) nor over another export (whose files would mix with these).
    if out.resolve() in {run_dir.resolve(), (run_dir / "checkpoints").resolve()}:
        raise CheckpointError(f"export: --out {out} is the run's own folder; give another one")
    if any(out.glob("ckpt-*.pt")):
        raise CheckpointError(f"export: {out} already holds a checkpoint; give a new folder")
    data = load_checkpoint(source)
    out.mkdir(parents=True, exist_ok=True)
    slim = {
        "config": data["config"],
        "learner": {"online": data["learner"]["online"], "updates": data["learner"]["updates"]},
        "counters": data["counters"],
    }
    path = save_checkpoint(out, int(data["counters"]["env_steps"]), slim, keep=1)
    for name in EXPORTED_RUN_FILES:
        if (run_dir / name).is_file():
            shutil.copyfile(run_dir / name, out / name)
    return path
