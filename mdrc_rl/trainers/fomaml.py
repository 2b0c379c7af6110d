"""``FOMAMLTrainer``: first-order MAML beside Reptile, on the same sources, loss and budget.

Each meta-epoch, for each source city i (as Reptile: every source, or ``cities_per_step``):

1. From theta, ``inner_steps`` Adam steps (a fresh optimiser) on support batches of city i's
   windows give phi_i: Reptile's inner loop, the same draws.
2. One query batch of city i's windows, drawn from its own generator, and the loss's gradient
   g_i at phi_i (first order: the inner steps' Jacobian is taken as the identity).
3. theta takes one step of an outer Adam (``lr``, kept across meta-epochs and checkpointed)
   along the mean of the g_i. ``meta_step`` (Reptile's mu) is not used.

A city thus costs ``inner_steps + 1`` gradient steps (``grad_steps`` counts them). What an
offline setting asks of a meta-learner holds: the query batch is more of the city's recorded
windows, no environment is touched. Validation, the weight average, early stopping,
checkpoints and exact resume are Reptile's (:mod:`mdrc_rl.trainers.reptile`).
"""

from __future__ import annotations

import torch

from mdrc_rl import keys
from mdrc_rl.diffusion import non_markovian_loss
from mdrc_rl.trainers.fit import random_batches
from mdrc_rl.trainers.reptile import ReptileTrainer

#: Offset of the query batches' generators from the inner loops' (same seed, meta-epoch and city).
QUERY_STREAM = 3 * 10**6


class FOMAMLTrainer(ReptileTrainer):
    """First-order MAML across the cities of ``config.data`` (Reptile's structure, another outer update)."""

    method = "fomaml"

    def __init__(self, config) -> None:
        super().__init__(config)
        self.outer = torch.optim.Adam(self.model.denoiser.parameters(), lr=config.lr)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "outer_optimizer": self.outer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.outer.load_state_dict(state["outer_optimizer"])

    def city_steps(self, city: int) -> int:
        return self.inner_steps(city) + 1  # the query gradient

    def inner_loop(self, city: int, theta: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], float]:
        """The query gradient at the adapted weights (per denoiser parameter) and the mean inner loss."""
        cfg = self.config
        _, loss = super().inner_loop(city, theta)  # the model now holds phi_i
        g = self._generator(self.meta_epoch, city, QUERY_STREAM)
        (batch,) = random_batches(self._scaled[city], cfg.batch_size, 1, g)
        self.model.train()
        self.model.denoiser.zero_grad(set_to_none=True)
        query = non_markovian_loss(self.model.denoiser, batch[keys.WINDOW_STATES], batch[keys.WINDOW_PHASES],
                                   batch[keys.WINDOW_VALID], self.schedule, cfg.history, g, self._clips[city])  # fmt: skip
        query.backward()
        grads = {n: torch.zeros_like(p) if p.grad is None else p.grad.detach().clone() for n, p in self.model.denoiser.named_parameters()}
        self.model.denoiser.zero_grad(set_to_none=True)
        return grads, loss

    def outer_update(self, theta: dict[str, torch.Tensor], adapted: list) -> dict[str, torch.Tensor]:
        """theta after one outer Adam step along the mean query gradient."""
        self.model.load_state_dict(theta)
        for name, p in self.model.denoiser.named_parameters():
            p.grad = torch.stack([grads[name] for grads in adapted]).mean(0)
        self.outer.step()
        self.outer.zero_grad(set_to_none=True)
        return {k: v.detach().clone() for k, v in self.model.state_dict().items()}
