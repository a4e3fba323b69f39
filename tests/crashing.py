"""Crash a save on purpose: run it in a forked child and SIGKILL it at one of its file-system
calls or after a delay (the torn-write tests of checkpoints and replay snapshots)."""

from __future__ import annotations

import itertools
import os
import signal
import time
from collections.abc import Callable
from typing import Any

FS_CALLS = ("replace", "unlink", "fsync")


def run_killed(fn: Callable[[], None], at_call: int | None = None, after_s: float = 0.0) -> bool:
    """Run `fn` in a forked child and SIGKILL it at its `at_call`-th file-system call (os.replace,
    os.unlink, os.fsync), or `after_s` seconds in. True if it died."""
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 0
        try:
            if at_call is not None:
                calls = itertools.count()

                def hook(real: Callable[..., Any]) -> Callable[..., Any]:
                    def hooked(*args: Any, **kw: Any) -> Any:
                        if next(calls) == at_call:
                            os.kill(os.getpid(), signal.SIGKILL)
                        return real(*args, **kw)

                    return hooked

                for name in FS_CALLS:
                    setattr(os, name, hook(getattr(os, name)))
            fn()
        except BaseException:
            code = 3
        os._exit(code)
    if at_call is None:
        time.sleep(after_s)
        os.kill(pid, signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        assert os.WTERMSIG(status) == signal.SIGKILL
        return True
    assert os.WEXITSTATUS(status) == 0, "the save raised in the child"
    return False
