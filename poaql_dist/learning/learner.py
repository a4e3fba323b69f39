"""The learner: Adam on the method's loss, hard target-network copies, versioned weights."""

from __future__ import annotations

import copy
import sys
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np
import torch

from poaql_dist.config import Config
from poaql_dist.learning.learner_group import GradientBuckets, GradientSync
from poaql_dist.learning.losses import LOSSES, Metrics
from poaql_dist.learning.precision import compute_dtype, mixed_precision, name_of
from poaql_dist.learning.samples import AltSamples, EgoSamples
from poaql_dist.metric_names import LOSS
from poaql_dist.policies.qmodel import QModel


def learner_device(cfg: Config) -> torch.device:
    """CUDA when the learner was given a GPU (`runtime.learner_num_gpus > 0`) and torch sees
    one; else the CPU, with a note, so a GPU config still trains on a CPU-only machine."""
    if cfg.runtime.learner_num_gpus > 0:
        if torch.cuda.is_available():
            return torch.device("cuda")
        print("learner: runtime.learner_num_gpus > 0 but torch sees no GPU; using the CPU",
              file=sys.stderr)  # fmt: skip
    return torch.device("cpu")


def learner_precision(cfg: Config) -> str:
    """What the run log says of `train.precision`, e.g. `bf16 mixed precision
    (train.precision=auto, on this machine)`. `auto` is decided where each rank runs: a GPU
    rank, or a rank on another node, may decide otherwise."""
    p = cfg.train.precision
    if cfg.runtime.learner_num_gpus > 0 and p == "auto":
        return "train.precision=auto: bf16 mixed precision if the learner's GPU has native bf16"
    name = name_of(compute_dtype(p, torch.device("cpu")))
    what = "bf16 mixed precision" if name == "bf16" else "fp32"
    where = ", on this machine's CPU" if p == "auto" else ""
    return f"{what} (train.precision={p}{where})"


class Outcome(Enum):
    """What one `Learner.update` did."""

    STEPPED = "stepped"
    """Adam stepped the parameters on the (rank-averaged) gradients."""
    SKIPPED = "skipped"
    """The loss or a gradient was not finite (on some rank): nothing changed."""
    STOPPED = "stopped"
    """Another rank is leaving the group: nothing was stepped, the loop must end."""


@dataclass(frozen=True)
class UpdateResult:
    outcome: Outcome
    metrics: Metrics = field(default_factory=dict)
    """Losses, Q means and (with clipping) the gradient norm; empty unless stepped."""

    @property
    def stepped(self) -> bool:
        return self.outcome is Outcome.STEPPED


class LearnerDiverged(RuntimeError):
    """Too many non-finite updates in a row, or non-finite parameters: the run must stop."""


class Learner:
    """Adam on the method's loss. With a `GradientSync` of N ranks every update averages the
    gradients (and the loss) of all ranks before the step, so identical ranks stay identical.

    The guard: an update whose loss or gradient is not finite (on any rank) is skipped before
    it reaches the parameters or Adam's moments; `train.max_skipped_updates` in a row raise
    `LearnerDiverged`.
    """

    def __init__(
        self, cfg: Config, device: torch.device | None = None, sync: GradientSync | None = None
    ) -> None:
        self.cfg = cfg
        torch.manual_seed(cfg.train.seed)
        self.device = device or learner_device(cfg)
        self.online = QModel(cfg).to(self.device)
        self.target = copy.deepcopy(self.online)
        self.target.requires_grad_(False)
        self.params = list(self.online.parameters())
        # fused: one kernel over all parameters. torch's default (foreach) is CUDA-only, so on
        # the CPU Adam looped over the 40 tensors one op at a time (issue 23, docs/scaling.md).
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.train.lr, fused=True)
        self.loss_fn = LOSSES[cfg.train.descriptor.loss]
        self.compute_dtype = compute_dtype(cfg.train.precision, self.device)
        """bfloat16 under bf16 mixed precision (`train.precision`), else float32."""
        self.sync: GradientSync | None = None
        self.buckets: GradientBuckets | None = None
        if sync is not None:
            self.attach(sync)
        self.updates = 0
        self.skipped = 0
        self.skipped_in_row = 0

    def attach(self, sync: GradientSync) -> None:
        """Join a group of ranks (a group of one changes nothing)."""
        if sync.world_size > 1:
            self.sync = sync
            self.buckets = GradientBuckets(self.params, sync)

    @property
    def rank(self) -> int:
        return self.sync.rank if self.sync is not None else 0

    def update(self, ego: EgoSamples, alt: AltSamples | None) -> UpdateResult:
        """One update on this rank's batch: stepped, skipped (non-finite) or stopped (another
        rank is leaving)."""
        # The forward under autocast; backward then runs each op in its forward's dtype.
        with mixed_precision(self.device, self.compute_dtype):
            loss, metrics = self.loss_fn(self.online, self.target, ego, alt)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        return self._step(loss.detach(), metrics, stop=False)

    def leave(self) -> None:
        """Join the other ranks' collective with the stop flag set (this rank saw the stop
        signal first): every rank then returns `stop` from the same update. No-op alone."""
        if self.sync is not None:
            self.optimizer.zero_grad(set_to_none=True)
            self._step(torch.zeros((), device=self.device), {}, stop=True)

    def _step(self, loss: torch.Tensor, metrics: Metrics, stop: bool) -> UpdateResult:
        if self.sync is not None:
            loss, stop = self._average(loss, stop)
            if stop:
                self.optimizer.zero_grad(set_to_none=True)
                return UpdateResult(Outcome.STOPPED)
        # The gradient norm doubles as the finiteness check (inf or NaN in any gradient
        # makes it non-finite); with clipping off, max_norm=inf scales by exactly 1.0.
        clip = self.cfg.train.grad_clip
        norm = torch.nn.utils.clip_grad_norm_(self.params, clip if clip > 0 else float("inf"))
        if not (torch.isfinite(norm) and torch.isfinite(loss)):
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped += 1
            self.skipped_in_row += 1
            if self.skipped_in_row >= self.cfg.train.max_skipped_updates:
                raise LearnerDiverged(
                    f"learner: {self.skipped_in_row} updates in a row had a non-finite loss or "
                    "gradient; stopping (the parameters and the checkpoints stay those of the "
                    "last good update)"
                )
            return UpdateResult(Outcome.SKIPPED)
        self.skipped_in_row = 0
        if clip > 0:
            metrics["grad_norm"] = float(norm)
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.cfg.train.target_update == 0:
            self.target.load_state_dict(self.online.state_dict())
        metrics[LOSS] = loss.item()
        return UpdateResult(Outcome.STEPPED, metrics)

    def _average(self, loss: torch.Tensor, stop: bool) -> tuple[torch.Tensor, bool]:
        """The mean over ranks of the gradients (already in flight, see `GradientBuckets`),
        the loss and the stop flag."""
        assert self.buckets is not None
        control = torch.stack(
            [loss.reshape(()).float(), torch.tensor(1.0 if stop else 0.0, device=self.device)]
        )
        mean = self.buckets.finish(control)
        return mean[0], bool(mean[1] > 0)

    def weights(self) -> tuple[int, dict[str, np.ndarray]]:
        """(policy version = updates so far, online parameters as numpy arrays). Refuses to
        hand out non-finite parameters: rollout workers would adopt them."""
        arrays = {k: v.detach().cpu().numpy().copy() for k, v in self.online.state_dict().items()}
        bad = [k for k, a in arrays.items() if a.dtype.kind == "f" and not np.isfinite(a).all()]
        if bad:
            raise LearnerDiverged(f"learner: non-finite parameters ({bad[0]}); not publishing")
        return self.updates, arrays

    def state_dict(self) -> dict[str, Any]:
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "skipped": self.skipped,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        # Adam's load keeps same-device tensors as they are: without the copy this learner
        # would share (and step on) the moments of the learner the state came from.
        # A state without one (`poaql train --init`: weights only) keeps the fresh optimiser.
        if "optimizer" in state:
            self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self.updates = int(state["updates"])
        self.skipped = int(state.get("skipped", 0))


def load_weights(model: QModel, arrays: dict[str, np.ndarray]) -> None:
    # torch.tensor copies: arrays read from Ray's object store are read-only.
    model.load_state_dict({k: torch.tensor(np.asarray(v)) for k, v in arrays.items()})
