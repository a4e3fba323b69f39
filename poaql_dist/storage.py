"""Files that survive a kill: fsync of a file and a directory, parquet tables and
checkpoints written atomically (fsynced temp file + rename), checkpoints with their config
inside, loaded weights-only.

The bottom floor (with `errors`): policies load checkpoints from here, learning
fsyncs its replay snapshots, the runtime saves checkpoints and `poaql export` copies them (`report/export.py`), and
every parquet file of the package (metrics, episodes, RSS samples) goes through
`write_parquet`.

A directory keeps the newest `keep` files `ckpt-<env_steps>.pt` (3 for a run); `load_latest`
falls back to the previous one (one warning line) when the newest is corrupt or truncated.
"""

from __future__ import annotations

import io
import os
import sys
from pathlib import Path
from typing import Any


def fsync_file(path: str | Path) -> None:
    """Flush a written file's contents to disk before it is renamed into place."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str | Path) -> None:
    """Flush a directory's entries (so a rename survives a power cut); platforms that cannot
    open a directory skip it."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_parquet(table: Any, path: str | Path, **options: Any) -> Path:
    """Write a pyarrow table to `path` torn-write safe: into `.<name>.tmp` in the same
    directory, fsynced, renamed over `path` (atomic), the directory fsynced so the rename
    survives a power cut. A failure or a kill at any moment leaves the previous file at `path`
    as it was (or none), and a failure removes the temporary file. `options` go to
    `pyarrow.parquet.write_table` (`compression="zstd"`, ...)."""
    import pyarrow.parquet as pq  # here, not at import: checkpoint readers need no pyarrow

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        pq.write_table(table, tmp, **options)
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` as `write_parquet` writes a table: a temporary file beside it,
    fsynced, renamed over `path`, so a kill leaves the old file or the new one, never half."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_bytes(data)
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be read."""


def save_checkpoint(
    directory: str | Path, env_steps: int, payload: dict[str, Any], keep: int = 3
) -> Path:
    """Write `ckpt-<env_steps>.pt` torn-write safe: into a temporary file, fsynced, renamed
    over (atomic), the directory fsynced so the rename survives a power cut; a kill at any
    moment leaves the previous checkpoints loadable, and a failed write (a full disk) removes
    the temporary file and raises. Then keep the newest `keep`."""
    import torch  # here, not at import: the replay's fsync users need no torch

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for stale in directory.glob(".ckpt-*.pt.tmp"):  # what a killed save left behind
        stale.unlink(missing_ok=True)
    path = directory / f"ckpt-{env_steps:012d}.pt"
    tmp = directory / f".{path.name}.tmp"
    # Serialised in memory first: torch's zip writer turns a failed write (ENOSPC) into a
    # RuntimeError about file positions; a plain write raises the OSError itself.
    buffer = io.BytesIO()
    torch.save({"format_version": FORMAT_VERSION, **payload}, buffer)
    try:
        with open(tmp, "wb") as f:
            f.write(buffer.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # a full disk (ENOSPC), a failed fsync: no half file left behind
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(directory)
    for old in sorted(directory.glob("ckpt-*.pt"))[:-keep]:
        old.unlink()
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        return load_latest(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    import torch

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
    """The newest readable checkpoint of a run's checkpoint directory (or of RUN_DIR): one
    warning line for each newer one that is corrupt or truncated, or, when none is readable,
    a CheckpointError naming them all (no warning lines: the error says it)."""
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
            continue
        for error in errors:
            print(f"warning: {error}; using the previous checkpoint {path.name}", file=sys.stderr)
        data["path"] = str(path)
        return data
    raise CheckpointError(
        f"no readable checkpoint in {directory}: all {len(candidates)} are unreadable "
        f"(the newest: {errors[0]})"
    )


def run_dir_of(path: str | Path) -> Path:
    """The run folder behind a checkpoint path: a run folder, its checkpoints/, or a .pt file
    in either (an exported checkpoint's folder is its own run folder)."""
    folder = Path(path) if Path(path).is_dir() else Path(path).parent
    return folder.parent if folder.name == "checkpoints" else folder
