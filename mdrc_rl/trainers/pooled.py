"""``PooledTrainer``: the baseline Reptile must beat, plain training on the source cities' pooled windows.

Same sources, shared scaling, architecture, initial weights, batch size, learning rate and
**number of gradient steps** as :class:`~mdrc_rl.trainers.reptile.ReptileTrainer`: each
epoch takes as many Adam steps as a Reptile meta-epoch takes inner steps over all its
cities, on batches drawn uniformly from the pooled windows, with one optimiser kept
across epochs. The weight average moves after every step (``ema_decay``, as the single-city
trainer's). Checkpoints, resume, validation, early stopping and logging are Reptile's.
"""

from __future__ import annotations

import time

import torch

from mdrc_rl.trainers.convergence import ema_update
from mdrc_rl.trainers.fit import fit_steps, random_batches
from mdrc_rl.trainers.reptile import ReptileTrainer


class PooledTrainer(ReptileTrainer):
    """Trains on the pooled windows of ``config.data`` with Reptile's gradient-step budget."""

    method = "pooled"

    def __init__(self, config) -> None:
        super().__init__(config)
        self.pooled = torch.cat(self._scaled)  # one TensorDict of every source's windows
        self.optimizer = torch.optim.Adam(self.model.denoiser.parameters(), lr=config.lr)

    @property
    def steps_per_epoch(self) -> int:
        """What one Reptile meta-epoch spends: the inner steps of every adapted city."""
        cfg = self.config
        per_city = [self.inner_steps(city) for city in range(len(self._scaled))]
        if cfg.cities_per_step is not None:  # the expected budget of a random subset
            return round(sum(per_city) * cfg.cities_per_step / len(per_city))
        return sum(per_city)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.optimizer.load_state_dict(state["optimizer"])

    def meta_step(self) -> dict:
        cfg = self.config
        start = time.perf_counter()
        g = self._generator(self.meta_epoch, 2 * 10**6)
        steps = self.steps_per_epoch
        batches = random_batches(self.pooled, cfg.batch_size, steps, g)
        weight = 1.0 - float(cfg.ema_decay)
        total = sum(fit_steps(self.model, self.optimizer, batches, self.schedule, cfg.history, g, self._clip,
                              after_step=lambda: ema_update(self.ema, self.model.state_dict(), weight)))  # fmt: skip
        self.model.eval()
        row = {"meta_epoch": self.meta_epoch + 1, "pooled_loss": total / steps, "meta_step_norm": 0.0, "steps": steps}
        row["train_loss"] = row["pooled_loss"]
        self.meta_epoch += 1
        self.train_seconds += time.perf_counter() - start
        row["seconds"] = self.train_seconds
        return row
