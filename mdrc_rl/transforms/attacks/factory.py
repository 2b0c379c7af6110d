"""Attacks from config (the ``attack`` config group, :mod:`mdrc_rl.configs.groups`): :func:`make_attack` and :func:`attack_label`.

Which class an attack name builds, and with which arguments, is the attack registry
(:mod:`mdrc_rl.transforms.attacks.registry`): every field of the attack's config dataclass
is passed to its class, the dataclass's defaults filling what a config leaves out.

A config is a mapping with ``name`` and the attack's arguments; failure attacks may carry a
``detector`` mapping (``recall``, ``precision``) that puts a :class:`FaultDetector` after
them; MAD and MinQ may carry ``knows_defense: true``: they then query the defense followed
by the controller, so the defense must be given. ``name: none`` means no attack.

The adaptive attacks (docs/adaptive_attacks.md) are given what they adapt to: ``pgd``
(:class:`WhiteBoxPGDAttack`) the controller and, unless ``through_defense: false``, the
defense, differentiated through; ``history_poison`` the defense whose history it poisons;
``phase_aware`` the controller (its ``avoid`` pattern asks for the clean choice);
``bias`` nothing. Without a defense they attack what is there.

Examples:
    >>> make_attack({"name": "gaussian", "scale": 3.5}, seed=0)
    GaussianNoiseAttack(scale=3.5)
    >>> attack_label({"name": "sensor_failure", "directions": ["W", "E"]})
    'sensor_failure_WE'
    >>> make_attack({"name": "gaussian", "sigma": 1})
    Traceback (most recent call last):
    ...
    ValueError: attack 'gaussian' takes ['scale'], got unknown ['sigma']
"""

from __future__ import annotations

from collections.abc import Mapping

from torchrl.envs import Compose

from mdrc_rl.configs import resolve_option
from mdrc_rl.transforms.attacks.detector import FaultDetector
from mdrc_rl.transforms.attacks.registry import ATTACKS


def as_config_dict(cfg) -> dict:
    """A plain dict of a config mapping or OmegaConf node (``None``: no attack / defense)."""
    if cfg is None:
        return {"name": "none"}
    if not isinstance(cfg, Mapping):
        try:
            from omegaconf import OmegaConf

            cfg = OmegaConf.to_container(cfg, resolve=True)
        except Exception as err:
            raise TypeError(f"an attack config must be a mapping, got {type(cfg).__name__}") from err
    cfg = dict(cfg)
    if "name" not in cfg:
        raise ValueError(f"an attack config needs a 'name' (one of {['none', *ATTACKS]}), got {cfg}")
    return cfg


def make_attack(cfg, policy=None, seed: int | None = None, defense=None):
    """The transform an attack config describes (``None`` for ``name: none``).

    Args:
        cfg: Mapping (or OmegaConf node) with ``name`` and any of the attack's arguments;
            the rest come from its config dataclass.
        policy: What the policy-aware attacks (``mad``, ``minq``, ``pgd``, ``phase_aware``)
            query: the controller.
        seed: Seed of the attack's draws (and of its detector's, offset by one).
        defense: The defense in front of the controller. An attack with
            ``knows_defense: true`` queries ``TensorDictSequential(defense, policy)``; the
            adaptive ``pgd`` and ``history_poison`` differentiate through it. Its direct
            calls read its live history and never change it.

    Raises:
        ValueError: Unknown name or argument, a policy-aware attack without a policy, or
            ``knows_defense: true`` without a defense (or on an attack that queries nothing).
    """
    cfg = as_config_dict(cfg)
    name = cfg["name"]
    if name == "none":
        return None
    if name not in ATTACKS:
        raise ValueError(f"unknown attack {name!r}; expected one of {['none', *ATTACKS]}")
    entry = ATTACKS[name]
    fields = entry.field_names()
    if "knows_defense" in cfg and "knows_defense" not in fields:
        raise ValueError(f"knows_defense applies to the policy-aware attacks ({_having('knows_defense')}), not {name!r}")
    if "detector" in cfg and "detector" not in fields:
        raise ValueError(f"a detector applies to sensor failures ({_having('detector')}), not to attack {name!r}")
    unknown = sorted(set(cfg) - set(fields))
    if unknown:
        raise ValueError(f"attack {name!r} takes {list(entry.arguments)}, got unknown {unknown}")
    cfg = resolve_option("attack", cfg)  # every argument, the dataclass's defaults where cfg is silent
    knows_defense, detector = bool(cfg.get("knows_defense", False)), cfg.get("detector")
    if knows_defense:
        if defense is None:
            raise ValueError(f"attack {name!r} has knows_defense: true but no defense was given to query")
        if policy is not None:
            from tensordict.nn import TensorDictSequential

            policy = TensorDictSequential(defense, policy)
    given = {"policy": policy, "defense": defense if cfg.get("through_defense", True) else None}
    kwargs = {k: cfg[k] for k in entry.arguments if k in cfg}  # a field left out at its default (ATTACK_IDENTITY_OPTIONAL) is the default
    if "directions" in kwargs:
        kwargs["directions"] = tuple(kwargs["directions"])
    if entry.seeded:
        kwargs["seed"] = seed
    kwargs.update({what: given[what] for what in entry.given})
    if entry.queries_policy:
        if policy is None:
            raise ValueError(f"attack {name!r} queries the policy: pass policy=<controller module>")
        attack = entry.cls(policy, **kwargs)
    else:
        attack = entry.cls(**kwargs)
    if detector is None:
        return attack
    return Compose(attack, FaultDetector(**detector, seed=None if seed is None else seed + 1))


def _having(field: str) -> str:
    return ", ".join(n for n, e in ATTACKS.items() if field in e.field_names())


def attack_label(cfg) -> str:
    """A short, file-name-safe label of an attack config (``none`` for no attack).

    Examples:
        >>> attack_label({"name": "mad", "scale": 4.0, "queries": 64, "rounds": 4})
        'mad_4.0_q64r4'
        >>> attack_label(None)
        'none'
    """
    cfg = as_config_dict(cfg)
    name = cfg["name"]
    if name == "none":
        return "none"
    if name not in ATTACKS:
        raise ValueError(f"unknown attack {name!r}; expected one of {['none', *ATTACKS]}")
    label = ATTACKS[name].label(cfg)
    detector = cfg.get("detector")
    if detector:
        label += f"_det_r{float(detector.get('recall', 1.0)):g}_p{float(detector.get('precision', 1.0)):g}"
    return label
