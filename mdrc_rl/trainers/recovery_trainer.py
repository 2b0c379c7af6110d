"""Single-city training of the MDRC denoiser on offline trajectories (explicit loop).

Data: the clean trajectories of one city (:mod:`mdrc_rl.collectors`): a city buffer folder
read through :class:`~mdrc_rl.collectors.CityBuffer`, or a trajectory file (the legacy
format, read alongside; both give the same dict). The last
``buffer_per_intersection`` decisions of every intersection (240 = one episode, the
paper's buffer), cut into windows of ``history + window`` consecutive decisions that never
cross an episode boundary. Scaling (per-feature mean, one common scale) and the mean
square of the clean change between decisions come from the same data.

Loop: each epoch is one pass over the training windows through a TorchRL replay buffer
(:func:`~mdrc_rl.trainers.fit.epoch_batches`: a permutation seeded from (seed, epoch)) with
Adam steps on the non-Markovian loss over batches of ``batch_size`` windows, and an
exponential moving average of the weights. With ``val_fraction > 0`` a block of each
episode's decisions is held out (:mod:`mdrc_rl.trainers.convergence`), the average is
validated every ``val_every`` epochs, training stops after ``patience`` validations without
improvement, and the best validated average is what gets saved (else the last average).
Every epoch ends with an atomic training checkpoint (weights, average, best state,
patience), so ``resume=True`` continues a killed run and ends with exactly the
parameters of an uninterrupted one.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from mdrc_rl.collectors import load_training_data
from mdrc_rl.collectors.windows import decision_windows
from mdrc_rl.configs.training import RecoveryTrainConfig
from mdrc_rl.diffusion import ConditionalDenoiser, make_schedule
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
from mdrc_rl.trainers.fit import epoch_batches, fit_steps
from mdrc_rl.trainers.windows import city_windows


def training_windows(data: dict, history: int, window: int, buffer: int) -> TensorDict:
    """The windows of ``history + window`` decisions a trainer samples, batch (M,) (``keys.WINDOW_*``).

    Cut from the last ``buffer`` decisions per intersection by
    :func:`~mdrc_rl.collectors.windows.decision_windows` (states (M, L, 12, F), phases, valid).
    """
    return decision_windows(data, history + window, buffer)


def data_scaling(states: torch.Tensor, valid: torch.Tensor) -> dict[str, torch.Tensor | float]:
    """Per-feature mean, common scale and clean change mean square of windows (M, L, 12, F)."""
    mask = valid.view(-1, 1, 12, 1).expand_as(states)
    per_feature = torch.stack([states[..., f][mask[..., f]] for f in range(states.shape[-1])], dim=-1)
    mean = per_feature.mean(0)
    return in_units(states, valid, mean, float((per_feature - mean).std().clamp(min=1e-3)))


def in_units(states: torch.Tensor, valid: torch.Tensor, mean: torch.Tensor, scale: float) -> dict[str, torch.Tensor | float]:
    """A scaling (mean, scale) with the clean change mean square and sample clip of windows in its units."""
    mask = valid.view(-1, 1, 12, 1).expand_as(states)
    z = (states - mean) / scale * mask
    change = (z[:, 1:] - z[:, :-1]) ** 2
    clean_change_ms = float(change.sum() / mask[:, 1:].sum().clamp(min=1))
    return {"mean": mean, "scale": scale, "clean_change_ms": clean_change_ms, "sample_clip": 1.5 * float(z.abs().max())}


def balanced_scaling(windows: list) -> dict[str, torch.Tensor | float]:
    """One scaling shared over several cities in which each city counts once, whatever its traffic.

    Each feature's mean and the common scale are the medians of the cities' own
    (:func:`data_scaling` of each), so a few jammed or gridlocked sources do not set the units of
    every other city, as they do in the scaling of the pooled windows; the clean change mean
    square and the sample clip are then those of the pooled windows in these units.

    Examples:
        >>> calm = {"states": torch.randn(64, 3, 12, 1, generator=torch.Generator().manual_seed(0)), "valid": torch.ones(64, 12, dtype=torch.bool)}
        >>> jam = {"states": 40.0 * calm["states"] + 10.0, "valid": calm["valid"]}
        >>> s = balanced_scaling([calm, calm, jam])
        >>> round(s["scale"], 2) == round(data_scaling(calm["states"], calm["valid"])["scale"], 2)
        True
    """
    own = [data_scaling(w["states"], w["valid"]) for w in windows]
    mean = torch.stack([s["mean"] for s in own]).median(0).values
    scale = float(torch.tensor([s["scale"] for s in own]).median())
    return in_units(torch.cat([w["states"] for w in windows]), torch.cat([w["valid"] for w in windows]), mean, scale)


class RecoveryTrainer:
    """Trains a :class:`DiffusionRecovery` model on one city's trajectories."""

    def __init__(self, config: RecoveryTrainConfig) -> None:
        self.config = config
        data = load_training_data(config.data)  # a city buffer folder, or a (legacy) trajectory file
        self.features = tuple(data["features"])
        self.source = {k: data[k] for k in ("scenario", "controller", "seeds")}
        city = str(data["scenario"])
        self.windows, val, split = validation_split(data, config.history + config.window, config.buffer_per_intersection,
                                                    float(config.val_fraction), split_seed(config.seed, city))  # fmt: skip
        scaling = data_scaling(self.windows["states"], self.windows["valid"])  # of the training windows only
        self.model = new_model(config, self.features, scaling)
        self._clip = scaling["sample_clip"]
        self.ema = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        self.schedule = make_schedule(config.schedule, config.diffusion_steps)
        self.optimizer = torch.optim.Adam(self.model.denoiser.parameters(), lr=config.lr)
        self.epoch, self.history, self.train_seconds, self.logger_id = 0, [], 0.0, None
        self.logger = None  # the run's logger once train() starts (finished by the command that saves the model)
        self._scaled = city_windows(self.windows, scaling)  # the replay buffer's storage, in model units
        validation = None if val is None else Validation([city], [val], [city_windows(val, scaling)], [self._clip],
                                                         self.schedule, config.history)  # fmt: skip
        self.convergence = Convergence(config, validation, {city: split}, "epoch")
        self._average = copy.deepcopy(self.model)  # holds the weight average while it is validated

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {
            "round": self.epoch,  # the key checkpointing.load_training_state checks
            "config": dataclasses.asdict(self.config),
            "model": self.model.state_dict(),
            "ema": self.ema,
            "optimizer": self.optimizer.state_dict(),
            "history": list(self.history),
            "train_seconds": self.train_seconds,
            "logger_id": self.logger_id,
            "convergence": self.convergence.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        saved = dict(state["config"])
        mine = dataclasses.asdict(self.config)
        changed = sorted(k for k in mine if k not in ("epochs", "progress", "logger") and saved.get(k) != mine[k])
        if changed:
            raise ValueError(f"cannot resume: settings changed since the checkpoint: {changed}")
        self.model.load_state_dict(state["model"])
        self.ema = {k: v.clone() for k, v in state["ema"].items()}
        self.optimizer.load_state_dict(state["optimizer"])
        self.epoch, self.history = int(state["round"]), list(state["history"])
        self.train_seconds, self.logger_id = float(state["train_seconds"]), state["logger_id"]
        self.convergence.load_state_dict(state["convergence"])

    @property
    def state_path(self) -> Path:
        return self.config.run_dir / "training_state.pt"

    # ------------------------------------------------------------------ loop
    def train(self, resume: bool = False) -> list[dict]:
        from mdrc_rl.trainers.checkpointing import begin_run
        from mdrc_rl.trainers.loggers import log_settings

        cfg = self.config
        logger = self.logger = begin_run(self, resume, f"recovery_{cfg.name}")
        log_settings(logger, cfg)
        bar = tqdm(total=cfg.epochs, initial=self.epoch, desc=f"recovery {cfg.name}", disable=not cfg.progress, unit="epoch")
        while self.epoch < cfg.epochs and self.convergence.stopped is None:
            start = time.perf_counter()
            g = torch.Generator().manual_seed(cfg.seed * 100_003 + self.epoch)
            losses = fit_steps(self.model, self.optimizer, epoch_batches(self._scaled, cfg.batch_size, g), self.schedule,
                               cfg.history, g, self._clip, after_step=self._update_average)  # fmt: skip
            self.epoch += 1
            self.train_seconds += time.perf_counter() - start
            row = {"epoch": self.epoch, "loss": sum(losses) / len(losses), "seconds": self.train_seconds}
            row["train_loss"] = row["loss"]
            self.convergence.end_round(row, self.epoch, len(losses), self.average_model)
            self.history.append(row)
            if logger is not None:
                for key, value in row.items():
                    if isinstance(value, float):
                        logger.log_scalar(key, value, step=self.epoch)
            torch_save_atomic(self.state_dict(), self.state_path)
            bar.update(1)
            bar.set_postfix(loss=f"{row['loss']:.4f}")
        bar.close()
        return self.history

    def _update_average(self) -> None:
        """An exponential moving average of the trained weights, one update per gradient step."""
        ema_update(self.ema, self.model.state_dict(), 1.0 - float(self.config.ema_decay))

    def average_model(self) -> DiffusionRecovery:
        """The weight average now, in a model kept for validation (eval mode; the next call overwrites it)."""
        self._average.load_state_dict(self.ema)
        return self._average.eval()

    def trained_model(self) -> DiffusionRecovery:
        """The saved weights in a fresh model (eval mode): the best validated average, else the last average."""
        model = DiffusionRecovery(
            ConditionalDenoiser(**self.model.config()["denoiser"]), self.features,
            self.config.schedule, self.config.diffusion_steps,
        )  # fmt: skip
        model.load_state_dict(self.convergence.saved_state(self.ema))
        return model.eval()

    def provenance(self) -> dict:
        """What a shipped checkpoint records about its training."""
        return {
            "source": self.source,
            "config": dataclasses.asdict(self.config),
            "epochs_trained": self.epoch,
            "train_seconds": self.train_seconds,
            "history": list(self.history),
            "windows": int(self._scaled.shape[0]),
            "convergence": self.convergence.provenance(self.epoch, self.config.epochs),
        }
