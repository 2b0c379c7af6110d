"""Attacks from config (the ``attack`` config group, :mod:`mdrc_rl.configs.groups`): :func:`make_attack` and :func:`attack_label`.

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

from mdrc_rl.transforms.attacks.detector import FaultDetector
from mdrc_rl.transforms.attacks.failures import (
    IntersectionFailureAttack,
    RandomChannelFailureAttack,
    SensorFailureAttack,
)
from mdrc_rl.transforms.attacks.history_poisoning import HistoryPoisoningAttack
from mdrc_rl.transforms.attacks.noise import GaussianNoiseAttack, UniformNoiseAttack
from mdrc_rl.transforms.attacks.policy_aware import MADAttack, MinQAttack
from mdrc_rl.transforms.attacks.structured import ConstantBiasAttack, PhaseAwareAttack
from mdrc_rl.transforms.attacks.white_box import WhiteBoxPGDAttack

_POLICY = ("scale", "queries", "rounds", "method", "pgd_steps", "per_intersection", "objective")
#: Attack name -> (class, its config arguments, whether it queries the policy, seeded).
ATTACKS: dict[str, tuple[type, tuple[str, ...], bool, bool]] = {
    "gaussian": (GaussianNoiseAttack, ("scale",), False, True),
    "uniform": (UniformNoiseAttack, ("scale",), False, True),
    "mad": (MADAttack, _POLICY, True, True),
    "minq": (MinQAttack, _POLICY, True, True),
    "sensor_failure": (SensorFailureAttack, ("directions",), False, False),
    "intersection_failure": (IntersectionFailureAttack, ("rate", "resample"), False, True),
    "random_missing": (RandomChannelFailureAttack, ("rate",), False, True),
    "pgd": (WhiteBoxPGDAttack, ("scale", "steps", "step_size", "random_start", "eot", "loss", "per_intersection"), True, True),
    "bias": (ConstantBiasAttack, ("scale", "sign", "features"), False, False),
    "phase_aware": (PhaseAwareAttack, ("scale", "pattern", "features"), False, False),
    "history_poison": (HistoryPoisoningAttack, ("scale", "ramp_decisions", "method", "sign", "features", "steps",
                                                 "step_size", "random_start", "eot"), False, True),
}  # fmt: skip
#: What the adaptive attacks are given besides their arguments: the controller, the defense.
ADAPTIVE_INPUTS: dict[str, tuple[str, ...]] = {"pgd": ("defense",), "phase_aware": ("policy",), "history_poison": ("defense",)}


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
        cfg: Mapping (or OmegaConf node) with ``name`` and the attack's arguments.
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
    name = cfg.pop("name")
    detector = cfg.pop("detector", None)
    knows_defense = bool(cfg.pop("knows_defense", False))
    if knows_defense and name not in ("mad", "minq"):
        raise ValueError(f"knows_defense applies to the policy-aware attacks (mad, minq), not {name!r}")
    if knows_defense:
        if defense is None:
            raise ValueError(f"attack {name!r} has knows_defense: true but no defense was given to query")
        if policy is not None:
            from tensordict.nn import TensorDictSequential

            policy = TensorDictSequential(defense, policy)
    if name == "none":
        return None
    if name not in ATTACKS:
        raise ValueError(f"unknown attack {name!r}; expected one of {['none', *ATTACKS]}")
    cls, arguments, needs_policy, seeded = ATTACKS[name]
    through_defense = bool(cfg.pop("through_defense", True)) if name == "pgd" else True
    given = {"policy": policy, "defense": defense if through_defense else None}
    unknown = sorted(set(cfg) - set(arguments))
    if unknown:
        raise ValueError(f"attack {name!r} takes {list(arguments)}, got unknown {unknown}")
    if "directions" in cfg:
        cfg["directions"] = tuple(cfg["directions"])
    if seeded:
        cfg["seed"] = seed
    cfg.update({what: given[what] for what in ADAPTIVE_INPUTS.get(name, ())})
    if needs_policy:
        if policy is None:
            raise ValueError(f"attack {name!r} queries the policy: pass policy=<controller module>")
        attack = cls(policy, **cfg)
    else:
        attack = cls(**cfg)
    if detector is None:
        return attack
    if name not in ("sensor_failure", "intersection_failure", "random_missing"):
        raise ValueError(f"a detector applies to sensor failures, not to attack {name!r}")
    detector = dict(detector)
    extra = sorted(set(detector) - {"recall", "precision"})
    if extra:
        raise ValueError(f"detector takes recall and precision, got unknown {extra}")
    return Compose(attack, FaultDetector(**detector, seed=None if seed is None else seed + 1))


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
    if name == "sensor_failure":
        label = "sensor_failure_" + "".join(cfg.get("directions", ("W",)))
    elif name in ("intersection_failure", "random_missing"):
        label = f"{name}_{float(cfg.get('rate', 0.125)):g}"
    elif name in ADAPTIVE_LABELS:
        label = ADAPTIVE_LABELS[name](cfg)
    else:
        label = f"{name}_{float(cfg.get('scale'))}"
        if cfg.get("method", "query") != "query":
            label += f"_{cfg['method']}{int(cfg.get('pgd_steps', 10))}"
        else:
            if "queries" in cfg:
                label += f"_q{int(cfg['queries'])}"
            if "rounds" in cfg:
                label += f"r{int(cfg['rounds'])}"
        if not cfg.get("per_intersection", True):
            label += "_joint"
        if cfg.get("knows_defense"):
            label += "_aware"
    detector = cfg.get("detector")
    if detector:
        label += f"_det_r{float(detector.get('recall', 1.0)):g}_p{float(detector.get('precision', 1.0)):g}"
    return label


def _features(cfg) -> str:
    features = cfg.get("features")
    return "" if features is None else "_f" + "".join(str(int(f)) for f in features)


def _pgd_label(cfg) -> str:
    label = f"pgd_{float(cfg.get('scale', 4.0))}_s{int(cfg.get('steps', 20))}"
    if int(cfg.get("eot", 1)) > 1:
        label += f"_eot{int(cfg['eot'])}"
    if cfg.get("loss", "margin") != "margin":
        label += f"_{cfg['loss']}"
    if cfg.get("step_size") is not None:
        label += f"_a{float(cfg['step_size']):g}"
    if not cfg.get("random_start", True):
        label += "_zerostart"
    if not cfg.get("per_intersection", True):
        label += "_joint"
    return label + ("" if cfg.get("through_defense", True) else "_unaware")


def _bias_label(cfg) -> str:
    return f"bias_{float(cfg.get('scale', 4.0))}" + ("_neg" if int(cfg.get("sign", 1)) < 0 else "") + _features(cfg)


def _phase_label(cfg) -> str:
    return f"phase_{cfg.get('pattern', 'hold')}_{float(cfg.get('scale', 4.0))}" + _features(cfg)


def _poison_label(cfg) -> str:
    method = cfg.get("method", "drift")
    label = f"poison_{method}_{float(cfg.get('scale', 4.0))}_r{int(cfg.get('ramp_decisions', 8))}"
    if method == "drift":
        return label + ("_neg" if int(cfg.get("sign", 1)) < 0 else "") + _features(cfg)
    label += f"_s{int(cfg.get('steps', 10))}"
    if int(cfg.get("eot", 1)) > 1:
        label += f"_eot{int(cfg['eot'])}"
    return label + ("" if cfg.get("step_size") is None else f"_a{float(cfg['step_size']):g}")


#: Labels of the adaptive attacks (attack_label).
ADAPTIVE_LABELS = {"pgd": _pgd_label, "bias": _bias_label, "phase_aware": _phase_label, "history_poison": _poison_label}
