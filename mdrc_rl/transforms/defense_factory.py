"""Defenses from config (the ``defense`` config group, :mod:`mdrc_rl.configs.groups`): :func:`make_defense`.

``name: none`` is no defense; ``name: mdrc`` is :class:`MDRCRecovery` with a model given
by ``model``: a shipped model's city (``jinan_2``) or a checkpoint path. The baselines:
``name: last_value`` (:class:`LastValueHold`) and ``name: kalman``
(:class:`KalmanRecovery`, its process variance from ``model``'s training data, its noise
variance ``noise_std`` squared, at least 1e-2). ``noise_std:
from_attack`` takes the std of the configured attack's noise (Gaussian: its scale;
uniform: scale / sqrt 3; MAD / MinQ: the scale, their corruptions sit on the ball's
vertices; failures: 0), ``estimate`` estimates it every step, a number fixes it.

Examples:
    >>> round(noise_std_of({"name": "uniform", "scale": 3.0}), 4)
    1.7321
    >>> make_defense({"name": "none"}, ("pressure", "running")) is None
    True
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from mdrc_rl.transforms.recovery import MDRCRecovery
from mdrc_rl.transforms.recovery_checkpoint import load_recovery, recovery_path

_OPTIONS = ("mode", "steps", "repaint_steps", "resamples", "eta", "repaint_eta", "ensemble", "when", "seed")


def noise_std_of(attack: Mapping | None) -> float:
    """The std of the noise an attack config adds (0 for no attack or failures)."""
    if not attack or attack.get("name", "none") == "none":
        return 0.0
    name = attack["name"]
    if name == "uniform":
        return float(attack["scale"]) / math.sqrt(3.0)
    if name in ("gaussian", "mad", "minq"):
        return float(attack["scale"])
    return 0.0


def make_defense(cfg, features: Sequence[str], attack: Mapping | None = None, seed: int | None = 0):
    """The recovery transform a defense config describes (None for ``name: none``).

    Raises:
        ValueError: unknown name or option, or a model trained on other features.
    """
    from mdrc_rl.transforms.attacks.factory import as_config_dict
    from mdrc_rl.transforms.recovery_baselines import KalmanRecovery, LastValueHold

    cfg = as_config_dict(cfg)
    name = cfg.pop("name")
    if name == "none":
        return None
    if name == "last_value":
        return LastValueHold()
    if name not in ("mdrc", "kalman"):
        raise ValueError(f"unknown defense {name!r}; expected one of ['none', 'mdrc', 'last_value', 'kalman']")
    model = load_recovery(recovery_path(str(cfg.pop("model"))), features=features)
    noise = cfg.pop("noise_std", "from_attack")
    if name == "kalman":
        std = noise_std_of(attack) if noise in ("from_attack", "estimate") else float(noise)
        return KalmanRecovery(float(model.clean_change_ms) * float(model.scale) ** 2, max(std**2, 1e-2))
    unknown = sorted(set(cfg) - set(_OPTIONS))
    if unknown:
        raise ValueError(f"defense 'mdrc' takes model, noise_std and {list(_OPTIONS)}, got unknown {unknown}")
    if noise == "from_attack":
        noise_std = noise_std_of(attack)
    elif noise == "estimate":
        noise_std = None
    else:
        noise_std = float(noise)
    cfg.setdefault("seed", seed)
    return MDRCRecovery(model, noise_std=noise_std, **cfg)
