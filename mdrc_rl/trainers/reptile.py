"""``ReptileTrainer``: meta-learns the MDRC denoiser theta across source cities (explicit loop).

Each meta-epoch visits the source cities (all of them, or ``cities_per_step`` drawn at
random); for each city i, ``inner_steps`` Adam steps of the same non-Markovian loss as the
single-city trainer, from theta and on batches drawn from **that city's windows only** (its
own TorchRL replay buffer, :func:`~mdrc_rl.trainers.fit.random_batches`),
give phi_i; then theta <- theta + (mu / n) * sum_i (phi_i - theta). The inner optimiser is
fresh for every (meta-epoch, city), so nothing of one city's adaptation leaks into
another's except through theta. With ``inner_steps=None`` a city's inner loop is one pass
over its windows (``ceil(windows / batch_size)`` steps): 25 meta-epochs then see each city's
data 25 times, the paper's "25 meta epochs".

**Scaling.** A model maps sensor values to its own units with one per-feature mean and one
common scale. By default (``scaling="shared"``) a meta-model's scaling is **shared over the
source cities**: computed once from their pooled windows and stored in the model, as a
single-city model's is, so the recovery transform, its noise-level estimate and the DDIM
start step work unchanged in any city. ``scaling="balanced"`` is shared too, but each
feature's mean and the scale are the medians of the sources' own, so a few jammed sources do
not set every city's units (:func:`~mdrc_rl.trainers.recovery_trainer.balanced_scaling`,
``docs/results/cross_city.md``). ``scaling="per_city"`` scales each source's windows
by that city's own statistics during training (the model stores the pooled scaling as a
default); in a new city it is then rescaled from that city's clean samples with
:func:`~mdrc_rl.trainers.windows.rescaled` (the few-shot samples: no evaluation data).
Scaling from the *received* stream at run time is not offered: the attacker's noise would
set the scale. ``docs/results/meta_data.md`` measures the two.

**Convergence** (:mod:`mdrc_rl.trainers.convergence`). With ``val_fraction > 0`` a block of
each source episode's decisions is held out of training; theta's exponential moving
average (``ema_decay`` per gradient step: a meta-epoch of k inner steps in all moves it
``1 - ema_decay**k`` of the way to the new theta, so its horizon in gradient steps is the
single-city and pooled trainers') is validated every ``val_every`` meta-epochs, training
stops after ``patience`` validations without improvement, and the best validated average
is what :meth:`ReptileTrainer.trained_model` gives (else the last average).

Every meta-epoch ends with an atomic training checkpoint (theta, its average, the best
state, patience); ``train(resume=True)`` after a kill continues from the last one and ends
with exactly the parameters of an uninterrupted run (all randomness is drawn from
generators seeded by (seed, meta-epoch, city)).

Examples:
    >>> ReptileConfig(data=["a.pt"], meta_step=1.5)
    Traceback (most recent call last):
    ...
    ValueError: meta_step (mu) must be in (0, 1], got 1.5
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from mdrc_rl.collectors.buffers import load_training_data, source_network
from mdrc_rl.configs.training import ReptileConfig
from mdrc_rl.diffusion import make_schedule
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.io import torch_save_atomic
from mdrc_rl.trainers.convergence import (
    Convergence,
    Validation,
    ema_update,
    split_seed,
    validation_split,
)
from mdrc_rl.trainers.denoiser_settings import new_model
from mdrc_rl.trainers.fit import fit_steps, random_batches
from mdrc_rl.trainers.recovery_trainer import (
    balanced_scaling,
    data_scaling,
    in_units,
    training_windows,
)
from mdrc_rl.trainers.windows import city_windows, held_out_fidelity, rescaled


def reptile_update(theta: dict[str, torch.Tensor], adapted: list[dict[str, torch.Tensor]], mu: float) -> dict[str, torch.Tensor]:
    """theta + (mu / n) * sum_i (phi_i - theta) for every floating-point entry; the rest from theta.

    Examples:
        >>> theta = {"w": torch.zeros(2)}
        >>> reptile_update(theta, [{"w": torch.tensor([1.0, 2.0])}, {"w": torch.tensor([3.0, 2.0])}], 0.5)["w"]
        tensor([1., 1.])
    """
    if not adapted:
        raise ValueError("a Reptile step needs at least one adapted copy")
    out = {}
    for key, value in theta.items():
        if value.is_floating_point():
            delta = torch.stack([phi[key] - value for phi in adapted]).mean(0)
            out[key] = value + mu * delta
        else:
            out[key] = value.clone()
    return out


class ReptileTrainer:
    """Meta-trains a :class:`DiffusionRecovery` model across the cities of ``config.data``."""

    #: The method's name (progress bar, provenance).
    method = "reptile"

    def __init__(self, config: ReptileConfig) -> None:
        self.config = config
        datasets = [load_training_data(path) for path in config.data]
        features = {tuple(d["features"]) for d in datasets}
        if len(features) != 1:
            raise ValueError(f"every source must observe the same features, got {sorted(features)}")
        self.features = features.pop()
        self.cities = [str(d["scenario"]) for d in datasets]
        if len(set(self.cities)) != len(self.cities):
            raise ValueError(f"each source must be another city, got {self.cities}")
        length, fraction = config.history + config.window, float(config.val_fraction)
        splits = [validation_split(d, length, config.buffer_per_intersection, fraction, split_seed(config.seed, c))
                  for d, c in zip(datasets, self.cities, strict=True)]  # fmt: skip
        self.windows = [train for train, _, _ in splits]  # what is trained on (and scaled by)
        pooled_states = torch.cat([w["states"] for w in self.windows])
        pooled_valid = torch.cat([w["valid"] for w in self.windows])
        if config.scaling == "balanced":  # shared, each source counted once (the median of their own)
            scaling = balanced_scaling(self.windows)
        else:  # shared over the pooled source windows: the model's
            scaling = data_scaling(pooled_states, pooled_valid)
        if config.scale is not None:  # one unit fixed in vehicles; the means stay the rule's
            scaling = in_units(pooled_states, pooled_valid, scaling["mean"], config.scale)
        self.model = new_model(config, self.features, scaling)
        own = [data_scaling(w["states"], w["valid"]) for w in self.windows] if config.scaling == "per_city" else None
        self._clips = [s["sample_clip"] for s in own] if own else [scaling["sample_clip"]] * len(self.windows)
        self._clip = max(self._clips)
        scalings = own or [scaling] * len(self.windows)
        self._scaled = [city_windows(w, s) for w, s in zip(self.windows, scalings, strict=True)]
        self.schedule = make_schedule(config.schedule, config.diffusion_steps)
        validation = None
        if fraction > 0:
            val = [v for _, v, _ in splits]
            model_for = (lambda model, i: rescaled(model, self.windows[i])) if config.scaling == "per_city" else None
            validation = Validation(self.cities, val, [city_windows(v, s) for v, s in zip(val, scalings, strict=True)],
                                    self._clips, self.schedule, config.history, model_for)  # fmt: skip
        self.convergence = Convergence(config, validation, {c: info for c, (_, _, info) in zip(self.cities, splits, strict=True)},
                                       "meta_epoch")  # fmt: skip
        self.ema = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        self._average = copy.deepcopy(self.model)  # holds the weight average while it is scored
        self.held_out = None
        if config.held_out is not None:
            held = load_training_data(config.held_out)
            if tuple(held["features"]) != self.features:
                raise ValueError(f"held_out observes {held['features']}, the sources {list(self.features)}")
            if str(held["scenario"]) in self.cities:
                raise ValueError(f"held_out city {held['scenario']!r} is also a source")
            self.held_out = (str(held["scenario"]), training_windows(held, config.history, 1, config.buffer_per_intersection))
        self.meta_epoch, self.history, self.train_seconds, self.logger_id = 0, [], 0.0, None
        self.logger = None  # the run's logger once train() starts (finished by the command that saves the model)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {
            "round": self.meta_epoch,  # the key checkpointing.load_training_state checks
            "config": dataclasses.asdict(self.config),
            "cities": list(self.cities),
            "model": self.model.state_dict(),
            "ema": self.ema,
            "history": list(self.history),
            "train_seconds": self.train_seconds,
            "logger_id": self.logger_id,
            "convergence": self.convergence.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        saved, mine = dict(state["config"]), dataclasses.asdict(self.config)
        changed = sorted(k for k in mine if k not in ("meta_epochs", "progress", "logger") and saved.get(k) != mine[k])
        if changed or list(state["cities"]) != self.cities:
            raise ValueError(f"cannot resume: settings changed since the checkpoint: {changed or ['cities']}")
        self.model.load_state_dict(state["model"])
        self.ema = {k: v.clone() for k, v in state["ema"].items()}
        self.meta_epoch, self.history = int(state["round"]), list(state["history"])
        self.train_seconds, self.logger_id = float(state["train_seconds"]), state["logger_id"]
        self.convergence.load_state_dict(state["convergence"])

    @property
    def state_path(self) -> Path:
        return self.config.run_dir / "training_state.pt"

    # ------------------------------------------------------------------ loop
    def _generator(self, *parts: int) -> torch.Generator:
        seed = self.config.seed
        for part in parts:
            seed = (seed * 1_000_003 + part) % (2**63)
        return torch.Generator().manual_seed(seed)

    def inner_loop(self, city: int, theta: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], float]:
        """Adapt a copy of theta to one city; its parameters and mean inner loss."""
        cfg = self.config
        windows = self._scaled[city]
        steps = self.inner_steps(city)
        self.model.load_state_dict(theta)
        optimizer = torch.optim.Adam(self.model.denoiser.parameters(), lr=cfg.lr)  # fresh for every city
        g = self._generator(self.meta_epoch, city)
        losses = fit_steps(self.model, optimizer, random_batches(windows, cfg.batch_size, steps, g), self.schedule,
                           cfg.history, g, self._clips[city])  # fmt: skip
        return {k: v.detach().clone() for k, v in self.model.state_dict().items()}, sum(losses) / steps

    def inner_steps(self, city: int) -> int:
        """Adam steps of one city's inner loop: ``inner_steps``, or one pass over its windows."""
        return self.config.inner_steps or math.ceil(self._scaled[city].shape[0] / self.config.batch_size)

    def city_steps(self, city: int) -> int:
        """Gradient steps one city's adaptation takes in a meta-epoch (counted in ``grad_steps``)."""
        return self.inner_steps(city)

    def outer_update(self, theta: dict[str, torch.Tensor], adapted: list) -> dict[str, torch.Tensor]:
        """The next theta from what :meth:`inner_loop` gave for each city: theta + mu * mean(phi_i - theta)."""
        return reptile_update(theta, adapted, float(self.config.meta_step))

    def meta_step(self) -> dict:
        """One meta-epoch: adapt to the sampled cities, move theta; the logged row."""
        cfg = self.config
        start = time.perf_counter()
        theta = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        order = list(range(len(self.cities)))
        if cfg.cities_per_step is not None:
            order = torch.randperm(len(order), generator=self._generator(self.meta_epoch, 10**6))[: cfg.cities_per_step].tolist()
        adapted, row, steps, total = [], {"meta_epoch": self.meta_epoch + 1}, 0, 0.0
        for city in order:
            phi, loss = self.inner_loop(city, theta)
            adapted.append(phi)
            row[f"inner_loss/{self.cities[city]}"] = loss
            n = self.city_steps(city)
            steps, total = steps + n, total + loss * n
        new = self.outer_update(theta, adapted)
        row["meta_step_norm"] = float(torch.sqrt(sum(((new[k] - theta[k]) ** 2).sum() for k in theta if theta[k].is_floating_point())))
        row["steps"], row["train_loss"] = steps, total / steps
        self.model.load_state_dict(new)
        self.model.eval()
        ema_update(self.ema, new, 1.0 - float(cfg.ema_decay) ** steps)
        self.meta_epoch += 1
        self.train_seconds += time.perf_counter() - start
        row["seconds"] = self.train_seconds
        return row

    def train(self, resume: bool = False) -> list[dict]:
        """Run (or resume) until ``meta_epochs``; the per-meta-epoch rows."""
        from mdrc_rl.trainers.checkpointing import begin_run
        from mdrc_rl.trainers.loggers import log_settings

        cfg = self.config
        logger = self.logger = begin_run(self, resume, f"meta_{cfg.name}")
        log_settings(logger, cfg)
        bar = tqdm(total=cfg.meta_epochs, initial=self.meta_epoch, desc=f"{self.method} {'+'.join(self.cities)}",
                   disable=not cfg.progress, unit="meta-epoch")  # fmt: skip
        while self.meta_epoch < cfg.meta_epochs and self.convergence.stopped is None:
            row = self.meta_step()
            self.convergence.end_round(row, self.meta_epoch, row["steps"], self.average_model)
            self._score_held_out(row)
            self.history.append(row)
            if logger is not None:
                for key, value in row.items():
                    if isinstance(value, float):
                        logger.log_scalar(key, value, step=self.meta_epoch)
            torch_save_atomic(self.state_dict(), self.state_path)
            bar.update(1)
            bar.set_postfix(step=f"{row['meta_step_norm']:.3g}")
        bar.close()
        return self.history

    def _score_held_out(self, row: dict) -> None:
        """The held-out city's one-step fidelity of the weight average (``held_out/...``), when one is given."""
        if self.held_out is None:
            return
        name, windows = self.held_out
        model = self.average_model()
        model = rescaled(model, windows) if self.config.scaling == "per_city" else model
        row.update({f"held_out/{k}": v for k, v in held_out_fidelity(model, windows, generator=self._generator(0)).items()})
        row["held_out/city"] = name

    def average_model(self) -> DiffusionRecovery:
        """theta's weight average now, in a model kept for scoring (eval mode; the next call overwrites it)."""
        self._average.load_state_dict(self.ema)
        return self._average.eval()

    def trained_model(self) -> DiffusionRecovery:
        """The saved weights in a fresh model (eval mode), loadable with ``load_recovery`` once saved.

        The best validated weight average of theta; without validation the last average
        (theta itself with ``ema_decay=0``).
        """
        model = DiffusionRecovery(type(self.model.denoiser)(**self.model.config()["denoiser"]), self.features,
                                  self.config.schedule, self.config.diffusion_steps)  # fmt: skip
        model.load_state_dict(self.convergence.saved_state(self.ema))
        return model.eval()

    def provenance(self) -> dict:
        """What a saved meta-model records about its training."""
        return {
            "source": {"cities": list(self.cities), "data": list(self.config.data), "method": self.method,
                       "scaling": self.config.scaling, "scale": self.config.scale,
                       "networks": [source_network(path, city) for path, city in zip(self.config.data, self.cities, strict=True)]},
            "config": dataclasses.asdict(self.config),
            "meta_epochs_trained": self.meta_epoch,
            "train_seconds": self.train_seconds,
            "history": list(self.history),
            "windows": {c: int(s.shape[0]) for c, s in zip(self.cities, self._scaled, strict=True)},
            "convergence": self.convergence.provenance(self.meta_epoch, self.config.meta_epochs),
        }
