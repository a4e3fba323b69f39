"""Where a report comes from: the git revision, whether the tree has uncommitted changes, and
the hardware. The only module of the report that runs git (a subprocess) or probes the
machine; everything here reads the git checkout of the current directory."""

from __future__ import annotations

import os
import platform
import subprocess
from collections.abc import Sequence
from pathlib import Path


def _git(*args: str) -> str | None:
    """git's stdout, None when git is missing or fails (e.g. not a git checkout)."""
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout


def short_revision() -> str | None:
    """The abbreviated HEAD commit; None outside a git checkout."""
    out = _git("rev-parse", "--short", "HEAD")
    return out.strip() if out is not None else None


def dirty_paths(exclude: Sequence[str | Path] = ()) -> list[str] | None:
    """The paths with uncommitted changes (modified, staged, deleted or untracked, each file
    of an untracked folder), relative to the checkout's top, except those at or under an
    `exclude` path (the report's own outputs); None outside a git checkout."""
    top = _git("rev-parse", "--show-toplevel")
    out = _git("status", "--porcelain=v1", "-z", "--untracked-files=all")
    if top is None or out is None:
        return None
    root = Path(top.strip())
    skip = [Path(p).resolve() for p in exclude]
    entries = out.split("\0")
    paths = []
    k = 0
    while k < len(entries):
        entry = entries[k]
        k += 1
        if not entry:
            continue
        if entry[0] in "RC":  # a rename or copy: "XY new\0old"
            k += 1
        path = entry[3:]
        where = (root / path).resolve()
        if not any(where == s or where.is_relative_to(s) for s in skip):
            paths.append(path)
    return paths


def revision(exclude: Sequence[str | Path] = ()) -> str:
    """The revision a report names: `abc1234`, `abc1234 (with uncommitted changes)` (outside
    the `exclude` paths), or `unknown` outside a git checkout."""
    rev = short_revision()
    if rev is None:
        return "unknown"
    dirty = dirty_paths(exclude)
    return rev + (" (with uncommitted changes)" if dirty else "")


def file_revision(path: str | Path) -> str:
    """The revision a file's contents are at: "abc1234" when it is committed unchanged,
    "abc1234 (with uncommitted changes)" when it is changed or untracked, "unknown" outside a
    git checkout."""
    rev = short_revision()
    if rev is None:
        return "unknown"
    tracked = _git("ls-files", "--error-unmatch", "--", str(path)) is not None
    out = _git("status", "--porcelain=v1", "--", str(path))
    clean = tracked and out is not None and not out.strip()
    return rev + ("" if clean else " (with uncommitted changes)")


def hardware() -> str:
    """CPU model and cores, GPU, Python and torch versions."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{cpu}, {os.cpu_count()} cores, {gpu}, Python {platform.python_version()}, torch {torch.__version__}"
