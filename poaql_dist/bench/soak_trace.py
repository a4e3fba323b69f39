"""A 12-minute soak (2 workers, 1 learner) with tracemalloc in the driver: the driver's Python
allocations at minute 3 (the replay is full) and minute 11 against its private memory (RssAnon),
and the allocation sites that grew most (docs/soak.md).

Run: `.venv/bin/python -m poaql_dist.bench.soak_trace` (writes runs/soak-trace).
"""

from __future__ import annotations

import os
import threading
import time
import tracemalloc

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")
"""What `poaql` sets first (cli.apply_thread_defaults): bench sits below the CLI, so this module
sets the same one-thread defaults itself, before soak_bench imports numpy and torch."""


def main() -> None:
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    from poaql_dist.bench.soak_bench import rss_parts, run_soak

    tracemalloc.start(12)
    snaps: dict[str, tuple[tracemalloc.Snapshot, float]] = {}

    def sampler() -> None:
        for name, wait in (("replay full", 180), ("minute 11", 480)):
            time.sleep(wait)
            snaps[name] = (tracemalloc.take_snapshot(), rss_parts(os.getpid())["anon_mb"])

    threading.Thread(target=sampler, daemon=True).start()
    run_soak(11.5, 2, 1, "runs/soak-trace", sample_s=30)
    (a, anon_a), (b, anon_b) = snaps["replay full"], snaps["minute 11"]
    traced = [sum(s.size for s in snap.statistics("filename")) / 2**20 for snap in (a, b)]
    print(f"driver private memory {anon_a:.0f} -> {anon_b:.0f} MiB; "
          f"Python allocations {traced[0]:.1f} -> {traced[1]:.1f} MiB")  # fmt: skip
    for stat in b.compare_to(a, "traceback")[:8]:
        print(stat)
        print("\n".join(stat.traceback.format()[-10:]))


if __name__ == "__main__":
    main()
