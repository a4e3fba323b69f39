"""Data-parallel learner ranks: one torch.distributed process group, gradients averaged by
`all_reduce`.

Nothing here imports Ray. `runtime/ray_actors.py` places the ranks (a placement group) and
tells each its rank and rank 0's address; `bench/learning_bench.py` starts ranks as plain
processes. Why `all_reduce` on one flat buffer rather than DistributedDataParallel: DDP hooks
a module's `forward`, while our losses call several sub-networks (`inputs`, `ego`, `alt`) of
online and target models, some only on some batches; one explicit collective per update is
simpler to reason about and also carries the loss and a stop flag, so every rank takes the
same decision (step, skip a non-finite update, stop) from the same reduced numbers.
"""

from __future__ import annotations

import datetime
import os
import socket
from typing import Any, Protocol

import torch
import torch.distributed as dist


class GradientSync(Protocol):
    """How a `Learner` combines its flat buffer with the other ranks' (in place)."""

    world_size: int
    rank: int

    def sum_async(self, flat: torch.Tensor) -> Any:
        """Start an in-place SUM over ranks; returns a handle whose `wait()` ends it."""
        ...

    def broadcast(self, obj: Any) -> Any: ...


def free_port(host: str = "") -> int:
    """A TCP port free on this machine now (rank 0 offers it as the rendezvous port)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def interface_for(ip: str) -> str | None:
    """The network interface that holds `ip` (gloo must send from the address the other
    ranks know, not from whatever the host name resolves to: on a machine with several
    interfaces, or network namespaces, those differ)."""
    import psutil

    for name, addresses in psutil.net_if_addrs().items():
        if any(a.family == socket.AF_INET and a.address == ip for a in addresses):
            return str(name)
    return None


def backend_for(device: torch.device) -> str:
    """NCCL when the rank's tensors live on a GPU, gloo on CPUs."""
    return "nccl" if device.type == "cuda" else "gloo"


class ProcessGroupSync:
    """The default torch.distributed group of this process (a `GradientSync`)."""

    def __init__(
        self,
        rank: int,
        world_size: int,
        address: str,
        port: int,
        backend: str = "gloo",
        timeout_s: float = 120.0,
        local_ip: str | None = None,
    ) -> None:
        self.rank = rank
        self.world_size = world_size
        self.backend = backend
        if local_ip and "GLOO_SOCKET_IFNAME" not in os.environ:  # a user's setting wins
            if (iface := interface_for(local_ip)) is not None:
                os.environ["GLOO_SOCKET_IFNAME"] = iface
        if dist.is_initialized():  # a rebuilt group in a reused process
            dist.destroy_process_group()
        dist.init_process_group(
            backend=backend,
            init_method=f"tcp://{address}:{port}",
            rank=rank,
            world_size=world_size,
            timeout=datetime.timedelta(seconds=timeout_s),
        )

    def sum_async(self, flat: torch.Tensor) -> Any:
        return dist.all_reduce(flat, op=dist.ReduceOp.SUM, async_op=True)

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's `obj` on every rank (a state dict at start or after a rebuild)."""
        box = [obj if self.rank == 0 else None]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def close(self) -> None:
        if dist.is_initialized():
            dist.destroy_process_group()


class GradientBuckets:
    """Gradients all-reduced in buckets while backward still runs (what DDP does for a
    module's forward, here for parameters a loss reaches through any sub-network).

    Parameters are grouped in reverse order (backward produces the last layers first) into
    buckets of about `bucket_bytes`; a post-accumulate-grad hook marks a parameter ready and
    every bucket whose parameters are all ready is launched as an async SUM, strictly in
    bucket order, so all ranks issue the same collectives in the same order even when one
    rank's batch leaves some parameters without a gradient (those buckets are launched, with
    zeros, by `finish`).

    The default is one bucket, launched when backward ends: on the 2-core development machine
    (two CPU ranks, one torch thread each) 256 KiB buckets made an update 3x slower (93 vs
    32 ms), gloo's communication thread competing with both ranks' compute threads. Smaller
    buckets are for machines with cores to spare or GPUs (not measured here).
    """

    def __init__(
        self, params: list[torch.nn.Parameter], sync: GradientSync, bucket_bytes: int = 1 << 30
    ) -> None:
        self.params = params
        self.sync = sync
        self.buckets: list[list[int]] = [[]]
        size = 0
        for i in reversed(range(len(params))):
            if size and size + params[i].numel() * 4 > bucket_bytes:
                self.buckets.append([])
                size = 0
            self.buckets[-1].append(i)
            size += params[i].numel() * 4
        self.bucket_of = {i: b for b, ids in enumerate(self.buckets) for i in ids}
        self.flats = [
            torch.zeros(sum(params[i].numel() for i in ids), device=params[ids[0]].device)
            for ids in self.buckets
        ]
        self._reset()
        self.handles = [
            p.register_post_accumulate_grad_hook(lambda _p, i=i: self._ready(i))
            for i, p in enumerate(params)
        ]

    def _reset(self) -> None:
        self.ready = [0] * len(self.buckets)
        self.works: list[Any] = [None] * len(self.buckets)
        self.launched = 0

    def _ready(self, i: int) -> None:
        b = self.bucket_of[i]
        self.ready[b] += 1
        while self.launched < len(self.buckets) and self.ready[self.launched] == len(
            self.buckets[self.launched]
        ):
            self._launch(self.launched)

    def _launch(self, b: int) -> None:
        flat, offset = self.flats[b], 0
        for i in self.buckets[b]:
            p, k = self.params[i], self.params[i].numel()
            if p.grad is None:
                flat[offset : offset + k].zero_()
            else:
                flat[offset : offset + k].copy_(p.grad.reshape(-1))
            offset += k
        self.works[b] = self.sync.sum_async(flat)
        self.launched = b + 1

    def finish(self, control: torch.Tensor) -> torch.Tensor:
        """Launch what backward left, SUM `control` (flags, loss, stop) last, wait, and put
        the mean gradients back. A parameter with no gradient on any rank keeps none."""
        has = torch.tensor(
            [p.grad is not None for p in self.params], dtype=torch.float32, device=control.device
        )
        while self.launched < len(self.buckets):
            self._launch(self.launched)
        control = torch.cat([has, control])
        self.sync.sum_async(control).wait()
        for work in self.works:
            work.wait()
        n, world = len(self.params), self.sync.world_size
        any_grad = (control[:n] > 0).tolist()
        for b, ids in enumerate(self.buckets):
            flat, offset = self.flats[b].div_(world), 0
            for i in ids:
                p, k = self.params[i], self.params[i].numel()
                p.grad = flat[offset : offset + k].view_as(p).clone() if any_grad[i] else None
                offset += k
        self._reset()
        return control[n:] / world


def _rank_main(
    rank: int, world: int, port: int, backend: str, target: Any, args: tuple, queue: Any
) -> None:
    from poaql_dist.allocator import keep_freed_memory

    torch.set_num_threads(1)
    keep_freed_memory()
    sync = ProcessGroupSync(rank, world, "127.0.0.1", port, backend=backend)
    try:
        queue.put((rank, target(sync, *args)))
    finally:
        sync.close()


def run_ranks(
    world: int, target: Any, *args: Any, timeout_s: float = 300.0, backend: str = "gloo"
) -> list[Any]:
    """Run `target(sync, *args)` in `world` fresh processes that form one gloo group on this
    machine; returns their results by rank. For tests and benchmarks: training places its
    ranks with Ray instead (`runtime/ray_actors.py`). `target` must be importable (spawn)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    port = free_port("127.0.0.1")
    procs = [
        ctx.Process(
            target=_rank_main, args=(r, world, port, backend, target, args, queue), daemon=True
        )
        for r in range(world)
    ]
    for p in procs:
        p.start()
    import queue as queue_lib
    import time

    results: dict[int, Any] = {}
    deadline = time.monotonic() + timeout_s
    try:
        while len(results) < world:
            try:
                rank, value = queue.get(timeout=1.0)
                results[rank] = value
            except queue_lib.Empty:
                crashed = [r for r, p in enumerate(procs) if p.exitcode not in (None, 0)]
                if crashed or time.monotonic() > deadline:
                    raise RuntimeError(
                        f"learner ranks {crashed} exited with an error"
                        if crashed
                        else f"learner ranks did not finish within {timeout_s:.0f} s"
                    ) from None
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
    return [results[r] for r in range(world)]
