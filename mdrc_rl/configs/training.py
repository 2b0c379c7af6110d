"""The trainers' settings: one dataclass per training run, the defaults of the paper's table.

Defaults are the paper's table (DESIGN.md): batch 16, Adam 3e-4, buffer 240 per
intersection, condition length 4, non-Markovian window 6, T = 100 with the paper's
schedule, embed 64 / hidden 256 / attention 64 with 4 heads; DQN gamma 0.8, buffer 12000,
80 rounds, batch 20, lr 1e-3, epsilon 0.8 -> 0.2 (x0.95 per round), target update every 5
rounds. The trainers (:mod:`mdrc_rl.trainers`) take these; the training commands
(:mod:`mdrc_rl.configs.commands`) extend them, so each default is written once.

Examples:
    >>> DenoiserSettings().history, DenoiserSettings().diffusion_steps
    (4, 100)
    >>> DenoiserSettings(heads=3)
    Traceback (most recent call last):
    ...
    ValueError: attention_dim (64) must be a multiple of heads (3)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mdrc_rl.configs.checks import check_env
from mdrc_rl.configs.groups import LEARNED_CONTROLLERS, EnvConfig
from mdrc_rl.io import safe_name
from mdrc_rl.limits import MAX_DIFFUSION_STEPS

#: Samples (decisions) per simulated minute: one decision every 15 s.
SAMPLE_SECONDS = 15
#: How a meta-model scales its source cities' data (see :mod:`mdrc_rl.trainers.reptile`).
SCALINGS = ("shared", "balanced", "per_city")


#: The env settings a controller's training takes (:class:`~mdrc_rl.configs.groups.EnvConfig`'s, less the features
#: and reward, which are the controller's, and the episode length, its own setting).
CONTROLLER_ENV_SETTINGS = ("n_phases", "decision_interval", "yellow", "reward_scale", "time_to_teleport")


def check_int(settings, key: str, low: int, high: int) -> None:
    """``ValueError`` unless ``settings.<key>`` is an integer (not a bool) in ``[low, high]``."""
    value = getattr(settings, key)
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{key} must be an integer in [{low}, {high}], got {value!r}")


@dataclass
class ControllerTrainConfig:
    """Settings of one controller training run (defaults: the paper's table)."""

    scenario: Any = "jinan_1"
    """Scenario to train on: a bundled name, a city's .sumocfg, or a mapping (name, routes, begin, duration,
    emergency_share, unmappable)."""
    controller: str = "advanced_mplight"
    """advanced_mplight or advanced_colight."""
    rounds: int = 80
    """Episodes of collection + training."""
    seed: int = 0
    """Base seed: SUMO gets seed + round, torch is seeded from (seed, round)."""
    gamma: float = 0.8
    """Discount."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 20
    """Decisions (whole-network transitions) per gradient step."""
    buffer_size: int = 12000
    """Replay capacity in intersection transitions."""
    updates_per_round: int = 400
    """Gradient steps after each collected episode."""
    target_update_rounds: int = 5
    """Rounds between hard target-network updates."""
    eps_init: float = 0.8
    """Exploration at round 0."""
    eps_decay: float = 0.95
    """Exploration multiplier per round."""
    eps_min: float = 0.2
    """Exploration floor."""
    episode_seconds: float | None = None
    """Episode length (None: the scenario's 3,600 s)."""
    env: dict = field(default_factory=dict)
    """Other env settings (of :data:`CONTROLLER_ENV_SETTINGS`); the features and reward are the controller's."""
    out_dir: str = "runs/controllers"
    """Checkpoints and logs go to out_dir/<scenario>/<controller>/."""
    logger: str = "wandb"
    """wandb (offline by default), csv or none."""
    progress: bool = True
    """Show a progress bar over rounds."""

    def __post_init__(self) -> None:
        if self.controller not in LEARNED_CONTROLLERS:
            raise ValueError(f"unknown learned controller {self.controller!r}; expected one of {sorted(LEARNED_CONTROLLERS)}")
        for name in ("rounds", "batch_size", "buffer_size", "target_update_rounds"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.updates_per_round < 0:
            raise ValueError(f"updates_per_round must be >= 0, got {self.updates_per_round}")
        if not 0.0 <= self.eps_min <= self.eps_init <= 1.0:
            raise ValueError(f"need 0 <= eps_min <= eps_init <= 1, got {self.eps_min}, {self.eps_init}")
        unknown = sorted(set(self.env) - set(CONTROLLER_ENV_SETTINGS))
        if unknown:
            raise ValueError(f"env settings {unknown} are not for a controller's training; expected some of "
                             f"{list(CONTROLLER_ENV_SETTINGS)} (the features and reward are the controller's)")  # fmt: skip
        check_env({**dataclasses.asdict(EnvConfig()), **self.env})

    def epsilon(self, round_index: int) -> float:
        """Exploration rate of a round.

        Examples:
            >>> ControllerTrainConfig().epsilon(0), round(ControllerTrainConfig().epsilon(2), 4)
            (0.8, 0.722)
        """
        return max(self.eps_min, self.eps_init * self.eps_decay**round_index)


#: The noise schedules a denoiser trains with (:data:`mdrc_rl.diffusion.SCHEDULES`).
SCHEDULES = ("paper", "linear", "cosine")


#: What early stopping and the best state are judged by (:mod:`mdrc_rl.trainers.convergence`).
VAL_METRICS = ("fidelity", "loss")


@dataclass
class ConvergenceSettings:
    """Training to convergence: a weight average, a validation split, early stopping (every denoiser trainer)."""

    ema_decay: float = 0.995
    """Decay per gradient step of the weight average that is validated and saved; 0: the trained weights."""
    val_fraction: float = 0.1
    """Share of each source episode's buffered decisions held out (one contiguous block), never trained on; 0: no validation."""
    val_every: int = 1
    """Epochs (meta-epochs; few-shot: steps) between validations."""
    val_metric: str = "fidelity"
    """fidelity (one-step recovery MAE under Gaussian 3.5) or loss (the denoising loss at fixed steps and noise)."""
    patience: int | None = 10
    """Stop after this many validations without improvement; None: run every epoch (the best state is still saved)."""
    min_delta: float = 0.0
    """How much lower than the best a validation must be to count as an improvement."""

    def __post_init__(self) -> None:
        if not 0.0 <= float(self.ema_decay) < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not 0.0 <= float(self.val_fraction) <= 0.5:
            raise ValueError(f"val_fraction must be in [0, 0.5], got {self.val_fraction}")
        check_int(self, "val_every", 1, 10_000_000)
        if self.patience is not None:
            check_int(self, "patience", 1, 1_000_000)
        if not 0.0 <= float(self.min_delta) < 1e6:
            raise ValueError(f"min_delta must be in [0, 1e6), got {self.min_delta}")
        if self.val_metric not in VAL_METRICS:
            raise ValueError(f"val_metric must be one of {VAL_METRICS}, got {self.val_metric!r}")


@dataclass
class DenoiserSettings(ConvergenceSettings):
    """Model and optimisation settings shared by the recovery trainers."""

    batch_size: int = 16
    """Windows per gradient step."""
    lr: float = 3e-4
    """Adam learning rate."""
    buffer_per_intersection: int = 240
    """Most recent decisions kept per intersection."""
    history: int = 4
    """Condition states."""
    window: int = 6
    """Future steps of the non-Markovian loss."""
    schedule: str = "paper"
    """paper, linear or cosine."""
    diffusion_steps: int = 100
    """T."""
    embed_dim: int = 64
    """State / step / phase embedding width."""
    hidden_dim: int = 256
    """MLP width."""
    attention_dim: int = 64
    """Attention width."""
    heads: int = 4
    """Attention heads."""
    seed: int = 0
    """Seed of initialisation, sampling of batches, steps and noise."""
    logger: str = "wandb"
    """wandb (offline by default), csv or none."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        super().__post_init__()
        bounds = {"batch_size": (1, 65_536), "buffer_per_intersection": (2, 10_000_000), "history": (1, 64),
                  "window": (1, 64), "diffusion_steps": (1, MAX_DIFFUSION_STEPS), "embed_dim": (1, 4096), "hidden_dim": (1, 4096),
                  "attention_dim": (1, 4096), "heads": (1, 64)}  # fmt: skip
        for key, (low, high) in bounds.items():
            check_int(self, key, low, high)
        if self.history + self.window > self.buffer_per_intersection:
            raise ValueError(f"history + window ({self.history + self.window}) must fit in buffer_per_intersection "
                             f"({self.buffer_per_intersection})")  # fmt: skip
        if self.attention_dim % self.heads:
            raise ValueError(f"attention_dim ({self.attention_dim}) must be a multiple of heads ({self.heads})")
        if not 0.0 < float(self.lr) < 1.0:
            raise ValueError(f"lr must be in (0, 1), got {self.lr}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise ValueError(f"seed must be an integer in [0, 2**63), got {self.seed!r}")


@dataclass
class RecoveryTrainConfig(DenoiserSettings):
    """Settings of one single-city recovery training run (defaults: the paper's table)."""

    data: str = "runs/trajectories/jinan_2.pt"
    """A city buffer folder (``runs/buffers/<city>``, from ``mdrc collect``) or a legacy trajectory file."""
    epochs: int = 90
    """Passes over the windows."""
    out_dir: str = "runs/recovery"
    """Checkpoints and logs go to out_dir/<name>/."""
    name: str = "jinan_2"
    """Run name (the city by default): a plain file name (no '/', not starting with '.')."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int(self, "epochs", 1, 100_000)
        safe_name(self.name, "name")  # out_dir/<name>/ must stay in out_dir

    @property
    def run_dir(self) -> Path:
        return Path(self.out_dir) / self.name


@dataclass
class FewShotConfig(ConvergenceSettings):
    """Settings of one few-shot adaptation."""

    samples: int = 100
    """K: consecutive decisions of the target city (see the module docstring)."""
    start: int = 0
    """First decision of the samples in the episode."""
    episode: int = 0
    """Which episode of the target data the samples come from."""
    steps: int = 300
    """Adam steps on the samples' windows."""
    lr: float = 3e-4
    batch_size: int = 16
    history: int = 4
    """Must be the model's."""
    window: int = 6
    seed: int = 0
    """Seed of batches, steps and noise."""
    eval_seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Seeds the adapted model will be evaluated on: the samples may not come from them."""
    ema_decay: float = 0.0
    """Decay per step of the weight average that is validated and saved; 0 (default): the adapted weights."""
    val_fraction: float = 0.0
    """Share of the K samples held out for validation (one block of at least history + window decisions); 0 (default): none."""
    val_every: int = 25
    """Steps between validations."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for key, (low, high) in {"samples": (1, 10_000_000), "start": (0, 10_000_000), "episode": (0, 100_000),
                                 "steps": (0, 10_000_000), "batch_size": (1, 65_536), "history": (1, 64),
                                 "window": (1, 64)}.items():  # fmt: skip
            check_int(self, key, low, high)
        if self.samples < self.history + self.window:
            raise ValueError(f"samples ({self.samples}) must be at least history + window "
                             f"({self.history + self.window}) decisions")  # fmt: skip
        if not 0.0 < float(self.lr) < 1.0:
            raise ValueError(f"lr must be in (0, 1), got {self.lr}")

    @property
    def minutes(self) -> float:
        """The samples as minutes of target-city traffic."""
        return self.samples * SAMPLE_SECONDS / 60.0


@dataclass
class ReptileConfig(DenoiserSettings):
    """Settings of one Reptile meta-training run (defaults: the paper's table)."""

    data: list[str] = field(default_factory=list)
    """One source per city: a buffer folder (``runs/buffers/<city>``) or a trajectory file."""
    held_out: str | None = None
    """Data of a city kept out of training, for the per-meta-epoch fidelity log; None: none."""
    meta_epochs: int = 25
    """Outer iterations."""
    inner_steps: int | None = None
    """Adam steps per city per meta-epoch; None: one pass over that city's windows."""
    meta_step: float = 0.1
    """mu: theta moves mu times the mean of (phi_i - theta)."""
    cities_per_step: int | None = None
    """Cities adapted per meta-epoch, drawn without replacement; None: every source."""
    scaling: str = "shared"
    """shared: one scaling from the pooled source windows; balanced: one shared scaling, each feature's mean and the
    scale the median of the sources' own (a few jammed sources do not set it); per_city: each source scaled by its own."""
    scale: float | None = None
    """The model's common scale in sensor units (vehicles), fixed instead of measured; the feature means still come
    from ``scaling`` (shared or balanced, not per_city). None: the scale ``scaling`` measures. A unit fixed in
    vehicles is the same in every city whatever the sources' traffic (``docs/results/cross_city.md``)."""
    out_dir: str = "runs/meta"
    """Checkpoints and logs go to out_dir/<name>/."""
    name: str = "meta"
    """Run name: a plain file name (no '/', not starting with '.')."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int(self, "meta_epochs", 1, 100_000)
        safe_name(self.name, "name")  # out_dir/<name>/ and the shipped mdrc__<name>.pt must stay in their folders
        if self.inner_steps is not None:
            check_int(self, "inner_steps", 1, 10_000_000)
        if not 0.0 < float(self.meta_step) <= 1.0:
            raise ValueError(f"meta_step (mu) must be in (0, 1], got {self.meta_step}")
        self.data = [str(d) for d in self.data]
        if not self.data:
            raise ValueError("data must name at least one source city (a buffer folder or trajectory file)")
        if self.cities_per_step is not None:
            check_int(self, "cities_per_step", 1, len(self.data))
        if self.scaling not in SCALINGS:
            raise ValueError(f"scaling must be one of {SCALINGS}, got {self.scaling!r}")
        if self.scale is not None:
            if isinstance(self.scale, bool) or not isinstance(self.scale, (int, float)) or not 1e-3 <= float(self.scale) <= 1e3:
                raise ValueError(f"scale must be a number of vehicles in [0.001, 1000] or None, got {self.scale!r}")
            if self.scaling == "per_city":
                raise ValueError("scale fixes one common unit for every city; it cannot be given with scaling='per_city'")
            self.scale = float(self.scale)

    @property
    def run_dir(self) -> Path:
        return Path(self.out_dir) / self.name
