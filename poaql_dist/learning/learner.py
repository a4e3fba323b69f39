"""The learner: Adam on the method's loss, hard target-network copies, versioned weights."""

from __future__ import annotations

import copy
import sys
from typing import Any

import numpy as np
import torch

from poaql_dist.config import Config
from poaql_dist.learning.losses import LOSSES, Metrics
from poaql_dist.learning.samples import AltSamples, EgoSamples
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


class Learner:
    def __init__(self, cfg: Config, device: torch.device | None = None) -> None:
        self.cfg = cfg
        torch.manual_seed(cfg.train.seed)
        self.device = device or learner_device(cfg)
        self.online = QModel(cfg).to(self.device)
        self.target = copy.deepcopy(self.online)
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.train.lr)
        self.loss_fn = LOSSES[cfg.train.method]
        self.updates = 0

    def update(self, ego: EgoSamples, alt: AltSamples | None) -> Metrics:
        loss, metrics = self.loss_fn(self.online, self.target, ego, alt)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.train.grad_clip > 0:
            norm = torch.nn.utils.clip_grad_norm_(
                self.online.parameters(), self.cfg.train.grad_clip
            )
            metrics["grad_norm"] = float(norm)
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.cfg.train.target_update == 0:
            self.target.load_state_dict(self.online.state_dict())
        metrics["loss"] = loss.item()
        return metrics

    def weights(self) -> tuple[int, dict[str, np.ndarray]]:
        """(policy version = updates so far, online parameters as numpy arrays)."""
        return self.updates, {
            k: v.detach().cpu().numpy().copy() for k, v in self.online.state_dict().items()
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        # Adam's load keeps same-device tensors as they are: without the copy this learner
        # would share (and step on) the moments of the learner the state came from.
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self.updates = int(state["updates"])


def load_weights(model: QModel, arrays: dict[str, np.ndarray]) -> None:
    # torch.tensor copies: arrays read from Ray's object store are read-only.
    model.load_state_dict({k: torch.tensor(np.asarray(v)) for k, v in arrays.items()})
