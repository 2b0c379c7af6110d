"""A city's training data for the recovery trainers: scaled, and scored.

A source is read with :func:`mdrc_rl.collectors.buffers.load_training_data` (a city buffer
folder or a trajectory file); both give the same dict (``scenario``, ``features``, ``states`` (E, T, N, 12, F), ``phases``,
``valid``), cut into a TensorDict of windows by :func:`~mdrc_rl.collectors.windows.decision_windows`
(:func:`~mdrc_rl.trainers.recovery_trainer.training_windows`), which :func:`city_windows` puts
in a model's units for the trainers' replay buffers.
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase

from mdrc_rl import keys

#: Noise of the held-out fidelity check (sensor units): the paper's attack scale.
HELD_OUT_NOISE = 3.5


def city_windows(windows: TensorDictBase, scaling: dict) -> TensorDictBase:
    """The windows (batch (M,), ``keys.WINDOW_*``) in a model's units (missing channels 0): a shallow copy, states scaled.

    Examples:
        >>> from tensordict import TensorDict
        >>> w = TensorDict({"states": torch.full((2, 3, 12, 1), 5.0), "phases": torch.zeros(2, 3, 8),
        ...                 "valid": torch.ones(2, 12, dtype=torch.bool)}, batch_size=[2])
        >>> city_windows(w, {"mean": torch.tensor([1.0]), "scale": 2.0})["states"].unique()
        tensor([2.])
    """
    scaled = (windows[keys.WINDOW_STATES] - scaling["mean"]) / scaling["scale"]
    out = windows.copy()
    out.set(keys.WINDOW_STATES, scaled * windows[keys.WINDOW_VALID].view(-1, 1, 12, 1))
    return out


def held_out_fidelity(model, windows: dict[str, torch.Tensor], limit: int = 512, generator: torch.Generator | None = None) -> dict:
    """One-step recovery of a held-out city's states under Gaussian noise 3.5.

    For up to ``limit`` windows of ``history + 1`` clean decisions, the last state gets
    N(0, 3.5^2) noise on its existing channels and is denoised with the clean history and
    the oracle noise level. Returns the MAE (sensor units, existing channels) of the noisy
    and of the recovered state against the clean one: a cheap, fixed check of how theta
    transfers, logged every meta-epoch (the closed-loop evaluation is ``mdrc meta-report``).
    With the ``pressure`` and ``running`` features, also what predicts control
    (:mod:`mdrc_rl.runs.fidelity`): ``*_pressure_bias_abs``, the mean |signed bias| of each
    phase's pressure, and ``*_agreement_amp``, the share of Advanced-MaxPressure decisions
    as on the clean state.
    """
    states, phases, valid = windows["states"][:limit], windows["phases"][:limit], windows["valid"][:limit]
    history, clean = states[:, :-1], states[:, -1]
    mask = valid.unsqueeze(-1).to(states.dtype).expand_as(clean)
    noise = torch.randn(clean.shape, generator=generator) * HELD_OUT_NOISE * mask
    noisy = clean + noise
    recovered = model.denoise(noisy, history, phases[:, -1], valid, noise_std=HELD_OUT_NOISE)
    count = mask.sum().clamp(min=1)
    out = {
        "noisy_mae": float(((noisy - clean).abs() * mask).sum() / count),
        "recovered_mae": float(((recovered - clean).abs() * mask).sum() / count),
    }
    features = tuple(getattr(model, "features", ()))
    if "pressure" in features and "running" in features:
        out |= _control_fidelity(features, clean, {"noisy": noisy, "recovered": recovered}, phases[:, -1], valid)
    return out


def _control_fidelity(features, clean, states: dict, phase, valid) -> dict:
    """Per state: mean |phase-pressure bias| and Advanced-MaxPressure decision agreement with the clean state."""
    from mdrc_rl.controllers.rule_based import AdvancedMaxPressure
    from mdrc_rl.layout import PHASES_4
    from mdrc_rl.phases import phase_availability, phase_matrix
    from mdrc_rl.runs.fidelity import decision_agreement, phase_pressure_bias

    matrix = phase_matrix(PHASES_4)
    available = phase_availability(valid, matrix)
    pressure = features.index("pressure")
    amp = AdvancedMaxPressure(matrix, pressure, features.index("running"), phase_available=available)
    on_clean = amp(clean, phase)[1]
    out = {}
    for role, state in states.items():
        bias = phase_pressure_bias(clean, state, matrix, pressure, available)
        out[f"{role}_pressure_bias_abs"] = float(bias[~bias.isnan()].abs().mean())
        out[f"{role}_agreement_amp"] = decision_agreement(on_clean, amp(state, phase)[1])
    return out


def rescaled(model, windows: dict[str, torch.Tensor]):
    """A copy of ``model`` scaled by the statistics of ``windows`` (a city's clean samples).

    For a model meta-trained with ``scaling="per_city"``: the per-feature mean, the common
    scale and the clean change of the new city replace the stored ones; the weights and the
    sampler's bound (in model units) stay. The original is unchanged.

    Examples:
        >>> from mdrc_rl.diffusion import ConditionalDenoiser
        >>> from mdrc_rl.diffusion.recovery import DiffusionRecovery
        >>> model = DiffusionRecovery(ConditionalDenoiser(n_features=1), features=("pressure",))
        >>> states = torch.randn(8, 10, 12, 1, generator=torch.Generator().manual_seed(0)) * 3.0 + 2.0
        >>> new = rescaled(model, {"states": states, "valid": torch.ones(8, 12, dtype=torch.bool)})
        >>> 2.8 < float(new.scale) < 3.2, float(model.scale)
        (True, 1.0)
    """
    from mdrc_rl.trainers.recovery_trainer import data_scaling

    scaling = data_scaling(windows["states"], windows["valid"])
    out = copy.deepcopy(model)
    out.feature_mean.copy_(scaling["mean"])
    out.scale.fill_(scaling["scale"])
    out.clean_change_ms.fill_(scaling["clean_change_ms"])
    return out
