"""Training to convergence: held-out source windows, a weight average, early stopping.

**The split.** Windows overlap: a window of ``L = history + window`` decisions shares
``L - 1`` decisions with its neighbour, so holding out random windows would validate on
decisions the model trained on. Instead each episode's part of the buffer (the decisions
the windows are cut from, :func:`~mdrc_rl.collectors.windows.buffer_segments`) holds out
**one contiguous block of decisions**, ``max(ceil(val_fraction * decisions), L)`` long, at
a position drawn from ``(seed, city)``, the same block for every intersection of that
episode (so no decision of any intersection is in both sets). A window lies wholly in the
block (validation), wholly outside it (training), or straddles an edge and is dropped: no
decision of a validation window is ever in a training window. The same city and seed give
the same split in every trainer (single-city, Reptile, pooled), whatever the other sources.
Up to 512 validation windows per city are scored, evenly spread over its blocks.

**The metrics** (:class:`Validation`), on the weight average, per city and pooled (the mean
over cities, so a large network does not outweigh a small one): the denoising loss of
training at fixed diffusion steps and noise (a generator seeded the same at every
evaluation), and the one-step recovery fidelity of
:func:`~mdrc_rl.trainers.windows.held_out_fidelity` (MAE of recovered vs clean under
Gaussian 3.5, same noise every evaluation). Deterministic, so comparable across epochs.

**Early stopping** (:class:`EarlyStopping`) keeps the weight average with the lowest metric
and stops after ``patience`` validations without an improvement of more than ``min_delta``;
:class:`Convergence` is what a trainer holds and checkpoints of all this.

Examples:
    >>> stop = EarlyStopping(patience=2, min_delta=0.0)
    >>> [stop.update(m, r, {"w": torch.tensor(m)}) for r, m in enumerate([3.0, 2.0, 2.5, 2.0], 1)]
    [False, False, False, True]
    >>> stop.best_round, float(stop.best_state["w"])
    (2, 2.0)
"""

from __future__ import annotations

import math
import time
import zlib
from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDictBase

from mdrc_rl import keys
from mdrc_rl.collectors.windows import buffer_segments, decision_windows, window_starts
from mdrc_rl.diffusion import non_markovian_loss
from mdrc_rl.trainers.windows import held_out_fidelity

#: Validation windows scored per city (evenly spread over the city's validation windows).
VAL_LIMIT = 512
#: Seed of the validation draws (diffusion steps, noise): the same at every evaluation.
VAL_SEED = 20_251_218
#: The pooled metric each ``val_metric`` is judged by.
METRIC_KEYS = {"fidelity": "val/recovered_mae", "loss": "val/loss"}


def split_seed(seed: int, city: str) -> int:
    """The seed of a city's split: from the run's seed and the city's name (not its place among the sources)."""
    return (seed * 1_000_003 + zlib.crc32(city.encode())) % (2**63)


def validation_split(data: Mapping, length: int, buffer: int, fraction: float, seed: int) -> tuple[TensorDictBase, TensorDictBase | None, dict]:
    """The training and validation windows of a city's data, and what the split was.

    Args:
        data: A city's trajectories (``states`` (E, T, N, 12, F), ``phases``, ``valid``).
        length: Decisions per window (``history + window``).
        buffer: The most recent decisions kept per intersection.
        fraction: Share of each episode's buffered decisions held out; 0: no split (validation None).
        seed: Draws the blocks' positions (:func:`split_seed`).

    Raises:
        ValueError: the split leaves no training or no validation window.

    Examples:
        >>> data = {"states": torch.zeros(1, 40, 2, 12, 1), "phases": torch.zeros(1, 40, 2, 8), "valid": torch.ones(2, 12, dtype=torch.bool)}
        >>> train, val, info = validation_split(data, length=5, buffer=40, fraction=0.25, seed=0)
        >>> info["val_decisions"], info["windows"]
        ([[0, 18, 28]], {'train': 44, 'val': 12, 'dropped': 16})
    """
    windows = decision_windows(data, length, buffer)
    if fraction <= 0:
        return windows, None, {"fraction": 0.0, "windows": {"train": int(windows.shape[0]), "val": 0, "dropped": 0}}
    episode, start = window_starts(data, length, buffer)
    g = torch.Generator().manual_seed(seed)
    in_val = torch.zeros_like(start, dtype=torch.bool)
    in_train = torch.zeros_like(in_val)
    blocks = []
    for e, first, take in buffer_segments(data["states"].shape[:2], length, buffer):
        size = min(max(math.ceil(fraction * take), length), take)
        low = first + int(torch.randint(take - size + 1, (1,), generator=g))
        high = low + size  # decisions [low, high) of episode e are held out
        here = episode == e
        in_val |= here & (start >= low) & (start + length <= high)
        in_train |= here & ((start + length <= low) | (start >= high))
        blocks.append([e, low, high])
    counts = {"train": int(in_train.sum()), "val": int(in_val.sum()), "dropped": int((~in_train & ~in_val).sum())}
    if not counts["train"] or not counts["val"]:
        raise ValueError(f"val_fraction={fraction} of {buffer} buffered decisions leaves {counts['train']} training and "
                         f"{counts['val']} validation windows of {length} decisions; lower val_fraction (0: no validation) "
                         "or keep more decisions (buffer_per_intersection)")  # fmt: skip
    info = {"fraction": float(fraction), "seed": int(seed), "val_decisions": blocks, "windows": counts}
    return windows[in_train], windows[in_val], info


class Validation:
    """The validation windows of each city and the metrics of a model on them.

    Args:
        cities: One name per city.
        windows: Each city's validation windows in sensor units (for the fidelity).
        scaled: The same in the training units (for the loss).
        clips: Each city's sampler bound in training units.
        schedule: The model's noise schedule.
        history: Condition states.
        model_for: ``(model, city index) -> model`` to score (a per-city rescaled copy); None: the model.
    """

    def __init__(self, cities, windows, scaled, clips, schedule, history: int,
                 model_for: Callable | None = None) -> None:  # fmt: skip
        spread = [torch.linspace(0, w.shape[0] - 1, min(VAL_LIMIT, w.shape[0])).round().long() for w in windows]
        self.windows = [w[i] for w, i in zip(windows, spread, strict=True)]
        self.scaled = [w[i] for w, i in zip(scaled, spread, strict=True)]
        self.cities, self.clips = list(cities), list(clips)
        self.schedule, self.history, self.model_for = schedule, history, model_for

    @torch.no_grad()
    def metrics(self, model) -> dict[str, float]:
        """``val/<city>/{loss,noisy_mae,recovered_mae}`` per city and ``val/...`` their mean over cities."""
        was_training = model.training
        model.eval()
        out: dict[str, float] = {}
        for i, city in enumerate(self.cities):
            s = self.scaled[i]
            g = torch.Generator().manual_seed(VAL_SEED)
            loss = non_markovian_loss(model.denoiser, s[keys.WINDOW_STATES], s[keys.WINDOW_PHASES], s[keys.WINDOW_VALID],
                                      self.schedule, self.history, g, self.clips[i])  # fmt: skip
            w = self.windows[i]
            one_step = {"states": w[keys.WINDOW_STATES][:, : self.history + 1], "phases": w[keys.WINDOW_PHASES][:, : self.history + 1],
                        "valid": w[keys.WINDOW_VALID]}  # fmt: skip
            scored = model if self.model_for is None else self.model_for(model, i)
            fidelity = held_out_fidelity(scored, one_step, VAL_LIMIT, torch.Generator().manual_seed(VAL_SEED))
            out.update({f"val/{city}/loss": float(loss), **{f"val/{city}/{k}": v for k, v in fidelity.items()}})
        for name in ("loss", "noisy_mae", "recovered_mae"):
            out[f"val/{name}"] = sum(out[f"val/{c}/{name}"] for c in self.cities) / len(self.cities)
        model.train(was_training)
        return out


def ema_update(ema: dict[str, torch.Tensor], state: Mapping[str, torch.Tensor], weight: float) -> None:
    """``ema <- ema + weight * (state - ema)`` for floating-point entries (in place); the rest copied.

    Examples:
        >>> ema = {"w": torch.zeros(2)}
        >>> ema_update(ema, {"w": torch.ones(2)}, 0.25); ema["w"]
        tensor([0.2500, 0.2500])
    """
    with torch.no_grad():
        for k, v in state.items():
            if v.is_floating_point():
                ema[k].lerp_(v, weight)  # weight 1 gives v exactly (torch.lerp computes end - (1 - w) * (end - start))
            else:
                ema[k].copy_(v)


class EarlyStopping:
    """The best state seen (by a metric, lower is better) and the validations since it improved."""

    def __init__(self, patience: int | None, min_delta: float) -> None:
        self.patience, self.min_delta = patience, float(min_delta)
        self.best, self.best_round, self.best_state, self.bad = math.inf, None, None, 0

    def update(self, metric: float, round_: int, state: Mapping[str, torch.Tensor]) -> bool:
        """Record a validation; True when training should stop (``patience`` without improvement)."""
        if metric < self.best - self.min_delta:
            self.best, self.best_round, self.bad = float(metric), int(round_), 0
            self.best_state = {k: v.detach().clone() for k, v in state.items()}
        else:
            self.bad += 1
        return self.patience is not None and self.bad >= self.patience

    def state_dict(self) -> dict:
        return {"best": self.best, "best_round": self.best_round, "best_state": self.best_state, "bad": self.bad}

    def load_state_dict(self, state: dict) -> None:
        self.best, self.best_round, self.bad = float(state["best"]), state["best_round"], int(state["bad"])
        self.best_state = None if state["best_state"] is None else {k: v.clone() for k, v in state["best_state"].items()}


class Convergence:
    """What a trainer keeps to train to convergence: gradient steps, validations, the best state, why it stopped.

    Args:
        settings: The run's :class:`~mdrc_rl.configs.training.ConvergenceSettings`.
        validation: The held-out windows (None: no validation, the final weight average is saved).
        splits: Each city's split (:func:`validation_split`'s info), for the provenance.
        unit: What a round is (``epoch``, ``meta_epoch``, ``step``), for the stop reason.
    """

    def __init__(self, settings, validation: Validation | None, splits: dict, unit: str) -> None:
        self.settings, self.validation, self.splits, self.unit = settings, validation, splits, unit
        self.stopping = EarlyStopping(settings.patience, settings.min_delta)
        self.grad_steps, self.val_seconds, self.stopped = 0, 0.0, None

    @property
    def metric_key(self) -> str:
        return METRIC_KEYS[self.settings.val_metric]

    def end_round(self, row: dict, round_: int, steps: int, model: Callable[[], torch.nn.Module]) -> bool:
        """Count ``steps``, validate ``model()`` (the weight average) when due; True when training should stop."""
        self.grad_steps += int(steps)
        row["grad_steps"] = self.grad_steps
        if self.validation is None or round_ % self.settings.val_every:
            return False
        start = time.perf_counter()
        scored = model()
        row.update(self.validation.metrics(scored))
        self.val_seconds += time.perf_counter() - start
        row["val_seconds"] = self.val_seconds
        if self.stopping.update(row[self.metric_key], round_, scored.state_dict()):
            self.stopped = (f"patience: {self.stopping.bad} validations without {self.metric_key} improving by more than "
                            f"{self.settings.min_delta} (best at {self.unit} {self.stopping.best_round})")  # fmt: skip
        return self.stopped is not None

    def saved_state(self, ema: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The weights a trainer saves: the best validated weight average, else the last one."""
        return self.stopping.best_state if self.stopping.best_state is not None else ema

    def state_dict(self) -> dict:
        return {"stopping": self.stopping.state_dict(), "grad_steps": self.grad_steps, "val_seconds": self.val_seconds,
                "stopped": self.stopped}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.stopping.load_state_dict(state["stopping"])
        self.grad_steps, self.val_seconds, self.stopped = int(state["grad_steps"]), float(state["val_seconds"]), state["stopped"]

    def provenance(self, rounds: int, limit: int) -> dict:
        """The split, the best round and why training stopped (for a saved model's provenance)."""
        s = self.settings
        stopped = self.stopped or (f"{self.unit}s: the budget of {limit} was spent" if rounds >= limit else f"interrupted at {rounds}")
        return {
            "split": self.splits, "ema_decay": float(s.ema_decay), "val_every": s.val_every, "metric": self.metric_key,
            "patience": s.patience, "min_delta": float(s.min_delta), "grad_steps": self.grad_steps,
            "best_round": self.stopping.best_round, "best": None if self.stopping.best_round is None else self.stopping.best,
            "saved": "best validated weight average" if self.stopping.best_state is not None else "last weight average",
            "stopped": stopped,
        }  # fmt: skip
