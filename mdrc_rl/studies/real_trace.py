"""Failed channels of a real controller log recovered: MDRC zero-shot beside zero-fill, hold and a Kalman filter.

The paper's real-data experiment, on the UDOT logs vendored in ``mdrc_rl/data/real`` (``mdrc_rl.data``): half of a
signal's measured movement channels fail at the start of an evaluation window (two whole approaches, or channels
drawn at random) and each method estimates what they would have counted, from what came before and the channels
still working. Everything a method is fitted on comes from the **past window** (before the failure); nothing of
the evaluation window is used but the working channels as they arrive.

Units. A log counts the vehicles crossing a lane's detector; a simulated city's features are ``pressure`` and
``running`` (vehicles moving on the lane at a decision), read every 15 s. The recovery model works on the
simulation's 15 s step: a log is summed into 15 s bins, its count enters the model's ``running`` feature
(times ``scale``), and ``pressure``, which a log does not measure, is inpainted at every channel
(:meth:`~mdrc_rl.diffusion.recovery.DiffusionRecovery.inpaint` with one trust flag per feature). ``scale`` is
1 (a vehicle counted taken as a vehicle running) or the ratio of the simulation's mean ``running`` to the past
window's mean count (:func:`matched_scale`): the only scaling there is, said where it is printed.

Examples:
    >>> import torch
    >>> counts = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [0.0, 0.0]])
    >>> step_sums(counts, 2).tolist()
    [[1.0, 2.0], [1.0, 1.0]]
    >>> failed_channels([True] * 6 + [False] * 6, "approaches", 0).tolist()[:7]
    [True, True, True, True, True, True, False]
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from datetime import datetime
from typing import NamedTuple

import torch

from mdrc_rl import keys
from mdrc_rl.data import (
    SIGNAL_6387,
    SIGNAL_7115,
    read_event_log,
    real_log_path,
    to_tensordict,
)
from mdrc_rl.data.movements import MovementMap
from mdrc_rl.layout import N_CHANNELS

#: Seconds of one step of every simulated city (the decision interval): the recovery model's time step.
STEP_S = 15
#: Bins (seconds) at which the errors are reported.
BINS_S = (1, 10, 60)
#: The channels of two whole approaches (W and E, layout order).
TWO_APPROACHES = tuple(range(6))


class Trace(NamedTuple):
    """One signal's past and evaluation windows, 1 s counts (T, 12), the valid channels and phases (T, 8) or None."""

    name: str
    signal: MovementMap
    past: torch.Tensor
    evaluation: torch.Tensor
    valid: torch.Tensor
    past_phases: torch.Tensor | None
    evaluation_phases: torch.Tensor | None
    windows: tuple[str, str]


def _window(log, signal: MovementMap, start, seconds: int):
    td = to_tensordict(log, signal, start, seconds, bin_s=1.0)
    phases = td[keys.SIGNAL_STATE][:, 0] if keys.SIGNAL_STATE in td.keys(True) else None
    return td[keys.OBSERVATION][:, 0, :, 0], td[keys.VALID][0, 0], phases


def load_trace(name: str) -> Trace:
    """``udot_6387``: past 12:00-16:00, evaluation 16:00-17:00; ``udot_7115``: past 08:00-08:10, evaluation 08:10-08:31.

    ``udot_6387_development``: past 12:00-14:00, evaluation 14:00-15:00, before and disjoint from 6387's
    evaluation window: where a setting of a method is chosen, so that no choice sees an evaluation window.
    """
    if name == "udot_6387_development":
        log, signal = read_event_log(real_log_path("udot_6387")), SIGNAL_6387
        past, valid, pp = _window(log, signal, datetime(2023, 6, 14, 12), 2 * 3600)
        evaluation, _, ep = _window(log, signal, datetime(2023, 6, 14, 14), 3600)
        windows = ("2023-06-14 12:00-14:00", "2023-06-14 14:00-15:00")
    elif name == "udot_6387":
        log, signal = read_event_log(real_log_path(name)), SIGNAL_6387
        past, valid, pp = _window(log, signal, datetime(2023, 6, 14, 12), 4 * 3600)
        evaluation, _, ep = _window(log, signal, datetime(2023, 6, 14, 16), 3600)
        windows = ("2023-06-14 12:00-16:00", "2023-06-14 16:00-17:00")
    elif name == "udot_7115":
        log, signal = read_event_log(real_log_path(name)), SIGNAL_7115
        past, valid, pp = _window(log, signal, 0.0, 600)
        evaluation, _, ep = _window(log, signal, 600.0, 1260)
        windows = ("2023-06-14 08:00:00-08:10:00", "2023-06-14 08:10:00-08:31:00")
    else:
        raise ValueError(f"unknown trace {name!r}; expected 'udot_6387', 'udot_6387_development' or 'udot_7115'")
    return Trace(name, signal, past, evaluation, valid, pp, ep, windows)


def step_sums(counts: torch.Tensor, width: int) -> torch.Tensor:
    """(T, C) counts summed over consecutive bins of ``width`` (T a multiple of it)."""
    if counts.shape[0] % width:
        raise ValueError(f"{counts.shape[0]} bins are not a whole number of bins of {width}")
    return counts.reshape(-1, width, counts.shape[1]).sum(1)


def failed_channels(valid: Sequence[bool], kind: str, seed: int) -> torch.Tensor:
    """(12,) bool: the channels that fail: ``approaches`` (W and E) or ``random`` (half the valid ones, seeded)."""
    valid = torch.as_tensor(valid, dtype=torch.bool)
    failed = torch.zeros(N_CHANNELS, dtype=torch.bool)
    if kind == "approaches":
        failed[list(TWO_APPROACHES)] = True
        return failed & valid
    if kind == "random":
        measured = valid.nonzero().flatten()
        pick = torch.randperm(len(measured), generator=torch.Generator().manual_seed(seed))[
            : round(len(measured) / 2)
        ]
        failed[measured[pick]] = True
        return failed
    raise ValueError(f"unknown failure {kind!r}; expected 'approaches' or 'random'")


# ------------------------------------------------------------------ the methods (each: (S, 12) step counts)
def hold(past_steps: torch.Tensor, n_steps: int) -> torch.Tensor:
    """Every channel's last step before the failure, held."""
    return past_steps[-1].expand(n_steps, -1).clone()


def kalman(
    past_steps: torch.Tensor, observed: torch.Tensor, failed: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """A random-walk Kalman filter over the 12 channels, its noise fitted on the past window.

    The state is the 12 step counts; it moves as a random walk whose covariance is that of the past
    window's step-to-step changes (the cross-channel part is what lets working channels inform failed
    ones); a reading has Poisson noise (variance: the channel's past mean). The working channels are
    read each step; the failed ones come from the filtered state, cut at 0.
    """
    x = past_steps[:, valid]
    changes = x[1:] - x[:-1]
    q = torch.cov(changes.T) + 1e-3 * torch.eye(x.shape[1])
    r = torch.diag(x.mean(0).clamp_min(0.1))
    state, cov = x[-1].clone(), q.clone()
    seen = ~failed[valid]
    out = torch.zeros(observed.shape[0], N_CHANNELS)
    for t in range(observed.shape[0]):
        cov = cov + q
        h = torch.eye(x.shape[1])[seen]
        s = h @ cov @ h.T + r[seen][:, seen]
        gain = cov @ h.T @ torch.linalg.inv(s)
        state = state + gain @ (observed[t, valid][seen] - h @ state)
        cov = (torch.eye(x.shape[1]) - gain @ h) @ cov
        out[t, valid] = state.clamp_min(0.0)
    return out


def matched_scale(
    simulated_running: torch.Tensor, past_steps: torch.Tensor, valid: torch.Tensor
) -> float:
    """The simulation's mean ``running`` over the past window's mean step count (valid channels)."""
    return float(simulated_running.mean() / past_steps[:, valid].mean().clamp_min(1e-6))


def recover_stream(
    recovery,
    stream: torch.Tensor,
    working: torch.Tensor,
    valid: torch.Tensor,
    phases: torch.Tensor | None,
    scale: float,
    seed: int = 0,
    steps: int = 10,
    resamples: int = 1,
    eta: float = 0.0,
    ensemble: int = 8,
) -> torch.Tensor:
    """MDRC's RePaint step by step over (S, 12) step counts: (S, 12, F) recovered states in sensor units.

    At step t the channels ``working[t]`` ((S, 12) bool) are read (their count, times ``scale``, as ``running``);
    every other entry, and ``pressure`` everywhere, is inpainted, conditioned on the model's own last
    recovered states (zeros before the first) and the phase (``phases`` (S, 8) one-hot; None: zeros).
    """
    n_features = len(recovery.features)
    f_running = recovery.features.index("running")
    phase = torch.zeros(stream.shape[0], recovery.denoiser.n_phases) if phases is None else phases
    history = torch.zeros(1, recovery.history, N_CHANNELS, n_features)
    generator = torch.Generator().manual_seed(seed)
    out = torch.zeros(stream.shape[0], N_CHANNELS, n_features)
    for t in range(stream.shape[0]):
        x = torch.zeros(1, N_CHANNELS, n_features)
        x[0, :, f_running] = stream[t] * scale
        trusted = torch.zeros(1, N_CHANNELS, n_features, dtype=torch.bool)
        trusted[0, :, f_running] = working[t] & valid
        with torch.no_grad():
            state = recovery.inpaint(x, trusted, history, phase[t : t + 1], valid[None].float(), steps=steps, resamples=resamples,
                                     eta=eta, ensemble=ensemble, generator=generator)  # fmt: skip
        history = torch.cat([history[:, 1:], state[:, None]], dim=1)
        out[t] = state[0]
    return out


def mdrc(
    recovery,
    past_steps: torch.Tensor,
    observed: torch.Tensor,
    failed: torch.Tensor,
    valid: torch.Tensor,
    phases: torch.Tensor | None,
    scale: float,
    warmup: int = 20,
    seed: int = 0,
    **sampler,
) -> torch.Tensor:
    """The failed channels' step counts (S, 12) through :func:`recover_stream`, after a warm-up on the past.

    The last ``warmup`` past steps run first with every channel working, so the model's history is its own
    recovery of real readings when the failure begins. ``phases``: (warmup + S, 8) one-hot or None.
    """
    stream = torch.cat([past_steps[-warmup:], observed])
    working = torch.ones(stream.shape[0], N_CHANNELS, dtype=torch.bool)
    working[warmup:] = ~failed
    states = recover_stream(recovery, stream, working, valid, phases, scale, seed, **sampler)
    f_running = recovery.features.index("running")
    return (states[warmup:, :, f_running] / scale).clamp_min(0.0)


def adapt(recovery, past_steps: torch.Tensor, valid: torch.Tensor, phases: torch.Tensor | None, scale: float,
          samples: int, steps: int = 300, seed: int = 0, **settings):  # fmt: skip
    """A copy of ``recovery`` few-shot adapted on the last ``samples`` past steps (every channel working).

    A log gives ``running`` (its scaled counts) but no ``pressure``: the training states' ``pressure`` is the
    given model's own inpainting of it (:func:`recover_stream`), so the adaptation fits the counts' joint
    movement across channels and time and keeps the model's reading of what it cannot see. The
    :class:`~mdrc_rl.trainers.fewshot.FewShotFinetuner` of simulated cities, from the same settings
    (Adam, 300 steps, batch 16, the model's scaling unchanged).
    """
    from mdrc_rl.configs.training import FewShotConfig
    from mdrc_rl.trainers.fewshot import FewShotFinetuner

    part = past_steps[-samples:]
    phase = None if phases is None else phases[-samples:]
    states = recover_stream(
        recovery, part, torch.ones(samples, N_CHANNELS, dtype=torch.bool), valid, phase, scale, seed
    )
    f_running = recovery.features.index("running")
    states[:, :, f_running] = part * scale
    data = {"format": "mdrc_rl.trajectories", "scenario": "real_log", "controller": "field", "seeds": [-1],
            "features": list(recovery.features), "states": states[None, :, None],
            "phases": (torch.zeros(samples, recovery.denoiser.n_phases) if phase is None else phase)[None, :, None],
            "valid": valid[None].clone()}  # fmt: skip
    config = FewShotConfig(
        samples=samples, steps=steps, seed=seed, history=recovery.history, **settings
    )
    return FewShotFinetuner(recovery, data, config).finetune()


# ------------------------------------------------------------------ errors
def per_second(step_estimates: torch.Tensor, width: int = STEP_S) -> torch.Tensor:
    """(S, C) step counts -> (S * width, C) counts per second, each step's count spread evenly over its seconds."""
    return (step_estimates / width).repeat_interleave(width, dim=0)


def errors(
    estimate_1s: torch.Tensor,
    measured_1s: torch.Tensor,
    failed: torch.Tensor,
    bins: Sequence[int] = BINS_S,
) -> dict:
    """MAE and RMSE on the failed channels at each bin width (counts per bin): {bin: (mae, rmse)}.

    Examples:
        >>> m = torch.zeros(20, 12); m[::2, 0] = 1.0
        >>> e = errors(torch.full((20, 12), 0.5), m, torch.tensor([True] + [False] * 11), bins=(1, 10))
        >>> e[1], e[10]
        ((0.5, 0.5), (0.0, 0.0))
    """
    out = {}
    for b in bins:
        n = estimate_1s.shape[0] // b * b
        diff = step_sums(estimate_1s[:n], b)[:, failed] - step_sums(measured_1s[:n], b)[:, failed]
        out[b] = (float(diff.abs().mean()), float(math.sqrt(float((diff**2).mean()))))
    return out
