"""``FewShotFinetuner``: adapt a (meta-trained) recovery model to a target city on K clean samples.

**A sample** is one control step of the whole target city: the clean state of every
intersection at one decision, 15 simulated seconds apart. K samples are K consecutive
decisions of one episode, so K = 100 is 25 minutes of the city's traffic (K = 50: 12.5
minutes). The finetuner cuts them into every window of ``history + window`` consecutive
decisions of each intersection ((K - 9) x N windows with the defaults) and takes
``steps`` Adam steps of the same non-Markovian loss as training, from the given model and
with its scaling unchanged (so it still runs with the recovery transform as before).

The samples' episode must come from a seed that no evaluation uses: the finetuner refuses
data whose seed is one of ``eval_seeds``. Zero-shot is the model as it is, with no steps.

Off by default, as the K samples are few: ``ema_decay > 0`` averages the adapted weights
step by step, and ``val_fraction > 0`` holds one block of the K decisions out
(:mod:`mdrc_rl.trainers.convergence`), validates the average every ``val_every`` steps, stops
after ``patience`` validations without improvement and returns the best validated average.

Examples:
    >>> FewShotConfig(samples=5)
    Traceback (most recent call last):
    ...
    ValueError: samples (5) must be at least history + window (10) decisions
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import time

import torch

from mdrc_rl.configs.training import FewShotConfig
from mdrc_rl.diffusion import make_schedule
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.trainers.convergence import (
    Convergence,
    Validation,
    ema_update,
    split_seed,
    validation_split,
)
from mdrc_rl.trainers.fit import fit_steps, random_batches
from mdrc_rl.trainers.windows import city_windows


def few_shot_samples(data: dict, config: FewShotConfig) -> dict:
    """The K-decision slice of the target data the finetuner may see (a trajectory-format dict).

    Raises:
        ValueError: the episode's seed is an evaluation seed, or the slice does not fit.
    """
    episodes, steps = data["states"].shape[:2]
    if config.episode >= episodes:
        raise ValueError(f"episode {config.episode} requested, the target data holds {episodes}")
    seed = int(data["seeds"][config.episode])
    if seed in set(config.eval_seeds):
        raise ValueError(f"the few-shot samples come from seed {seed}, an evaluation seed {sorted(config.eval_seeds)}; "
                         "collect the target data with another seed")  # fmt: skip
    if config.start + config.samples > steps:
        raise ValueError(f"samples {config.start}..{config.start + config.samples} do not fit in an episode of {steps} decisions")
    part = slice(config.start, config.start + config.samples)
    return {**data, "seeds": [seed], "states": data["states"][config.episode : config.episode + 1, part],
            "phases": data["phases"][config.episode : config.episode + 1, part]}  # fmt: skip


class FewShotFinetuner:
    """Adapts a copy of ``model`` to the samples of a target city."""

    def __init__(self, model: DiffusionRecovery, data: dict, config: FewShotConfig) -> None:
        if model.history != config.history:
            raise ValueError(f"the model conditions on {model.history} states, the config on {config.history}")
        if tuple(data["features"]) != tuple(model.features):
            raise ValueError(f"the target data observes {data['features']}, the model {list(model.features)}")
        self.config = config
        self.samples = few_shot_samples(data, config)
        city = str(self.samples["scenario"])
        windows, val, split = validation_split(self.samples, config.history + config.window, config.samples,
                                               float(config.val_fraction), split_seed(config.seed, city))  # fmt: skip
        scaling = {"mean": model.feature_mean, "scale": float(model.scale)}
        self._scaled = city_windows(windows, scaling)  # the replay buffer's storage
        self.model = copy.deepcopy(model)
        self.schedule = make_schedule(model.schedule_name, model.diffusion_steps)
        self._clip = float(self.model.sample_clip) if torch.isfinite(self.model.sample_clip) else 6.0
        validation = None if val is None else Validation([city], [val], [city_windows(val, scaling)], [self._clip],
                                                         self.schedule, config.history)  # fmt: skip
        self.convergence = Convergence(config, validation, {city: split}, "step")
        self.ema = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        self._average = copy.deepcopy(self.model)
        self.seconds, self.losses, self.history = 0.0, [], []

    def average_model(self) -> DiffusionRecovery:
        """The weight average now, in a model kept for validation (the next call overwrites it)."""
        self._average.load_state_dict(self.ema)
        return self._average.eval()

    def finetune(self) -> DiffusionRecovery:
        """Run the steps (in rounds of ``val_every`` when validating); the adapted model (eval mode).

        The best validated weight average; without validation the last average (the
        adapted weights themselves with ``ema_decay=0``).
        """
        cfg = self.config
        start = time.perf_counter()
        g = torch.Generator().manual_seed(cfg.seed)
        optimizer = torch.optim.Adam(self.model.denoiser.parameters(), lr=cfg.lr)
        weight = 1.0 - float(cfg.ema_decay)
        batches = random_batches(self._scaled, cfg.batch_size, cfg.steps, g)  # one stream, however it is cut in rounds
        chunk = cfg.val_every if self.convergence.validation is not None else max(cfg.steps, 1)
        done = 0
        while done < cfg.steps and self.convergence.stopped is None:
            n = min(chunk, cfg.steps - done)
            losses = fit_steps(self.model, optimizer, itertools.islice(batches, n), self.schedule, cfg.history, g, self._clip,
                               after_step=lambda: ema_update(self.ema, self.model.state_dict(), weight))  # fmt: skip
            done += n
            self.losses += losses
            row = {"step": done, "train_loss": sum(losses) / n, "seconds": time.perf_counter() - start}
            self.convergence.end_round(row, done, n, self.average_model)
            self.history.append(row)
        self.seconds = time.perf_counter() - start
        self.model.load_state_dict(self.convergence.saved_state(self.ema))
        return self.model.eval()

    def provenance(self) -> dict:
        """What an adapted model records: the samples' city, seed, span and the settings."""
        return {
            "few_shot": {"city": self.samples["scenario"], "seed": self.samples["seeds"][0],
                         "decisions": [self.config.start, self.config.start + self.config.samples],
                         "minutes": self.config.minutes, "windows": int(self._scaled.shape[0])},
            "config": dataclasses.asdict(self.config),
            "train_seconds": self.seconds,
            "final_loss": self.losses[-1] if self.losses else None,
            "steps_taken": len(self.losses),
            "history": list(self.history),
            "convergence": self.convergence.provenance(len(self.losses), self.config.steps),
        }  # fmt: skip
