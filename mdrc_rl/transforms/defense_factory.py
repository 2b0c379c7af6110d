"""Defenses from config (the ``defense`` config group, :mod:`mdrc_rl.configs.groups`): :func:`make_defense`.

``name: none`` is no defense; ``name: mdrc`` is :class:`~mdrc_rl.transforms.MDRCDefense` (the
history, the checks its options switch on, :class:`MDRCRecovery` and the trust box) with a model given
by ``model``: a shipped model's city (``jinan_2``) or a checkpoint path. The baselines:
``name: last_value`` (or ``hold``: :class:`LastValueHold`), ``zero_fill`` (:class:`ZeroFill`),
``interp`` (:class:`UpstreamInterpolation`) and ``name: kalman``
(:class:`KalmanRecovery`, its process variance from ``model``'s training data, its noise
variance ``noise_std`` squared, at least 1e-2). The diffusion baselines and ablations are
:class:`~mdrc_rl.transforms.MDRCDefense` configurations (docs/defenses.md):

- ``robustlight``: a model of the target city only (``model`` is required), DDPM from the
  start step :func:`robustlight_depth` gives, every step, averaged over ``repeats`` copies
  (50); DDPM RePaint over every step from T for failed sensors, also repeated. Its depth
  needs the attack's type and scale: an oracle setting by construction.
- ``dmbp``: a model of the target city only, DDPM from the noise level's start step, one
  copy; DDPM RePaint.
- ``ddim_target``: MDRC's sampler on a model of the target city only.
- ``mdrc_ddpm``: MDRC's model and options with ``sampler: ddpm``.

``noise_std:
from_attack`` takes the std of the configured attack's noise (Gaussian: its scale;
uniform: scale / sqrt 3; MAD / MinQ and the adaptive attacks (pgd, bias, phase_aware,
history_poison): the scale, their corruptions sit on or near the ball's vertices;
failures: 0), ``estimate`` estimates it every step, a number fixes it.

``sanity: true`` (the default of every defense but ``none``) puts a
:class:`~mdrc_rl.transforms.SensorSanityCheck` in front of the recovery, flagging non-finite
and absurd readings (:data:`DEFAULT_CHECKS`) as failed sensors: the defense is then ``Compose(check, recovery)``
(:func:`recovery_of` and :func:`sanity_check_of` take it apart); a list
(``sanity: [negative, over_capacity]``) adds those physical checks; ``sanity: false`` gives
the recovery alone.

Examples:
    >>> round(noise_std_of({"name": "uniform", "scale": 3.0}), 4)
    1.7321
    >>> make_defense({"name": "none"}, ("pressure", "running")) is None
    True
    >>> defense = make_defense({"name": "last_value"}, ("pressure", "running"))
    >>> sanity_check_of(defense), recovery_of(defense)
    (SensorSanityCheck(min_spacing_m=5.0, checks=('absurd',)), LastValueHold())
    >>> make_defense({"name": "last_value", "sanity": False}, ("pressure", "running"))
    LastValueHold()
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from torchrl.envs import Compose

from mdrc_rl.configs import attack_config, option_from_spec
from mdrc_rl.configs.groups import DEFENSE_OPTIONS, MDRCConfig, option_class
from mdrc_rl.diffusion.checkpoint import load_recovery, recovery_path
from mdrc_rl.transforms.mdrc import MDRCDefense
from mdrc_rl.transforms.projection import ModelFeatures, model_feature_indices
from mdrc_rl.transforms.recovery_baselines import (
    KalmanRecovery,
    LastValueHold,
    UpstreamInterpolation,
    ZeroFill,
)
from mdrc_rl.transforms.sanity import SensorSanityCheck

#: The physical checks of the default sanity check: ``absurd`` only (besides non-finite
#: readings): a reading beyond twice what the lanes hold plus 40 sensor units, 10 x the
#: largest noise budget of docs/results/attacks.md. The finer checks (``negative``,
#: ``over_capacity``) stay off: noise attacks push counts below 0 and past short lanes'
#: capacity (14,933 channel readings of jinan_1's Gaussian 3.5 episode), and treating those as
#: failed sensors made recovery worse there (MAE 0.80 -> 0.91, ATT 307.0 -> 310.1 s).
#: ``absurd`` never fires where a stored record was computed (every attack there is within
#: 4.0 of the clean reading but Gaussian noise, whose draws, the same whatever the state, reach
#: 18.3 units at most: docs/reliability/readings.md), so a defended episode is bit-identical
#: with it and the default keeps its store identity (``sanity: true`` stays out of the key).
DEFAULT_CHECKS: tuple[str, ...] = ("absurd",)
#: The options an MDRC-family defense passes to :class:`MDRCDefense`: the fields of its config
#: dataclass but those the factory reads itself, and the seed of its draws.
_OPTIONS = (*(f.name for f in dataclasses.fields(MDRCConfig) if f.name not in ("name", "model", "noise_std", "sanity")), "seed")
#: What ``quiet: auto`` and ``noise_window: auto`` mean when the noise level is estimated
#: (``noise_std: estimate``): measured on clean recordings of the bundled cities, the
#: per-intersection estimate pooled over 4 decisions stays below 1.5 sensor units
#: (99th percentile 0.5-1.5), and at or above 1.8 under Gaussian or uniform noise of scale 3.5
#: (1st percentile; docs/results/blind.md).
BLIND_QUIET, BLIND_WINDOW = 1.5, 4
#: The defense options that read the loops of every road: on (non-zero), the env must count road flows.
ROAD_FLOW_OPTIONS = ("conservation", "silent_window", "floor")


def needs_road_flows(defense: Mapping | None, attack: Mapping | None) -> bool:
    """Whether an episode with this defense and attack config must count road flows (``road_flows=True``).

    A defense option of :data:`ROAD_FLOW_OPTIONS` that is on, or an attack whose config dataclass says
    ``reads_road_flows`` (the loop tampering), asks for them.

    Examples:
        >>> needs_road_flows({"name": "mdrc", "silent_window": 6}, None), needs_road_flows(None, {"name": "loop_tamper"})
        (True, True)
        >>> needs_road_flows({"name": "mdrc"}, {"name": "pgd"})
        False
    """
    from mdrc_rl.transforms.attacks.factory import as_config_dict

    defense = as_config_dict(defense)
    if defense["name"] != "none" and any(defense.get(option) for option in ROAD_FLOW_OPTIONS):
        return True
    attack = as_config_dict(attack)
    return attack["name"] != "none" and bool(getattr(attack_config(attack), "reads_road_flows", False))


def oracle_knowledge(defense: Mapping | str | None) -> list[str]:
    """What a defense config is told that a deployment would not know (empty: it runs blind).

    ``noise_std: from_attack`` is told the attack's noise level, RobustLight's ``depth: rule`` the attack's type
    and scale; ``defense=mdrc`` (the deployable default) is told neither.

    Examples:
        >>> oracle_knowledge("mdrc"), oracle_knowledge("mdrc_paper"), oracle_knowledge(None)
        ([], ["the attack's noise level (noise_std: from_attack)"], [])
    """
    from mdrc_rl.configs import resolve_option

    cfg = resolve_option("defense", defense)
    out = []
    if cfg.get("noise_std") == "from_attack":
        out.append("the attack's noise level (noise_std: from_attack)")
    if cfg["name"] == "robustlight" and cfg.get("depth") == "rule":
        out.append("the attack's type and scale (depth: rule)")
    return out


#: Defense options added after the first records were made: left out of a defense's store
#: identity at MDRC's defaults (those records behave as these defaults), part of it otherwise.
IDENTITY_OPTIONAL = ("quiet", "noise_window", "bound", "stuck_zero", "consistency", "trust_radius", "warm_start",
                     "sampler", "start_step", "inconsistent", "consistency_share", "conservation",
                     "silent_window", "floor", "quiet_tail", "phase_test",
                     "offset_test", "phase_level", "conservation_spread")  # fmt: skip
#: Those options at their defaults: MDRC's (an ablation with another default, as ``mdrc_ddpm``'s
#: sampler, keeps it in its identity), and the sanity check's.
IDENTITY_DEFAULTS = {"sanity": True, **{k: getattr(MDRCConfig, k) for k in IDENTITY_OPTIONAL}}


@dataclass(frozen=True)
class DefenseEntry:
    """How the factory builds one defense (:func:`register_defense`)."""

    name: str
    config: type
    """Its config dataclass (:mod:`mdrc_rl.configs.groups`): the options and their defaults."""
    build: Callable
    """``build(name, options, model, features, attack, seed)``: the recovery transform."""
    needs_model: bool = True
    """Loads ``model`` (a recovery checkpoint) and hands it to ``build``."""
    per_city: bool = False
    """Its model must be trained on the city it runs in: no default model."""

    @property
    def options(self) -> tuple[str, ...]:
        """The config fields handed to ``build`` (all but name, model and sanity)."""
        return tuple(f.name for f in dataclasses.fields(self.config) if f.name not in ("name", "model", "sanity"))


#: Defense name -> its entry (``none`` is no defense).
DEFENSES: dict[str, DefenseEntry] = {}


def register_defense(name: str, config: type, *, needs_model: bool = True, per_city: bool = False):
    """Decorator of a build function: ``defense=<name>`` builds the recovery it returns."""

    def register(build: Callable) -> Callable:
        if name in DEFENSES and DEFENSES[name].build is not build:
            raise ValueError(f"defense {name!r} is registered already")
        DEFENSES[name] = DefenseEntry(name, config, build, needs_model, per_city)
        return build

    return register


def noise_std_of(attack: Mapping | None) -> float:
    """The std of the noise an attack config adds (0 for no attack or failures): its config dataclass's ``noise_std()``."""
    return attack_config(attack).noise_std()


def robustlight_depth(attack: Mapping | None, steps: int = 100) -> int:
    """RobustLight's start step for an attack: k = int((s + 0.02) / d), at most T = ``steps``.

    d is 0.04 for Gaussian and uniform noise of scale s, 0.05 for MAD, MinQ and the other
    l-inf attacks (each attack config's ``robustlight_divisor``); no attack or a sensor failure
    gives 0 (RePaint alone handles failures).

    Examples:
        >>> robustlight_depth({"name": "gaussian", "scale": 3.5}), robustlight_depth({"name": "minq", "scale": 4.0})
        (88, 80)
        >>> robustlight_depth({"name": "gaussian", "scale": 4.0}), robustlight_depth(None)
        (100, 0)
    """
    cfg = attack_config(attack)
    divisor = getattr(cfg, "robustlight_divisor", None)
    if divisor is None:
        return 0
    k = int((float(cfg.scale) + 0.02) / divisor)
    return max(0, min(k, int(steps)))


def make_defense(cfg, features: Sequence[str], attack: Mapping | None = None, seed: int | None = 0):
    """The transform a defense config describes (None for ``name: none``), sanity check included.

    ``cfg`` is a mapping with the config's ``name`` (its missing options take the config dataclass's
    defaults: for ``name: mdrc``, the paper's) or an option spec (``"mdrc"``: the deployable defense).

    Raises:
        ValueError: unknown name or option, ``sanity`` not a boolean, or a model trained on
            a feature the env does not observe. A model trained on some of the env's features
            recovers those and passes the others through
            (:class:`~mdrc_rl.transforms.projection.ModelFeatures`).
    """
    from mdrc_rl.transforms.attacks.factory import as_config_dict

    cfg = as_config_dict(option_from_spec("defense", cfg) if isinstance(cfg, str) else cfg)
    name = cfg.pop("name")
    if name == "none":
        return None
    if name not in DEFENSES:
        raise ValueError(f"unknown defense {name!r}; expected one of {['none', *DEFENSES]}")
    cfg = {**config_defaults(DEFENSES[name].config), **cfg}  # the config dataclass: the one source of defaults
    checks = sanity_checks(cfg.pop("sanity", True))
    recovery = _recovery(name, cfg, features, attack, seed)
    return recovery if checks is None else Compose(SensorSanityCheck(features, checks=checks), recovery)


def config_defaults(config: type) -> dict:
    """The options of a defense config dataclass at their defaults (``name`` left out).

    Examples:
        >>> from mdrc_rl.configs.groups import DEFENSE_OPTIONS
        >>> config_defaults(DEFENSE_OPTIONS["mdrc_ddpm"])["sampler"], config_defaults(DEFENSE_OPTIONS["robustlight"])["repeats"]
        ('ddpm', 50)
    """
    out = {}
    for field in dataclasses.fields(config):
        if field.name == "name":
            continue
        if field.default is not dataclasses.MISSING:
            out[field.name] = field.default
        elif field.default_factory is not dataclasses.MISSING:
            out[field.name] = field.default_factory()
    return out


def sanity_checks(option) -> tuple[str, ...] | None:
    """The physical checks a defense's ``sanity`` option asks for; None: no sanity check.

    ``true`` (the default): :data:`DEFAULT_CHECKS`; ``false``: none at all; a list of
    :data:`~mdrc_rl.transforms.sanity.CHECKS`: those (non-finite readings are always flagged).

    Examples:
        >>> sanity_checks(True), sanity_checks(False), sanity_checks(["negative", "over_capacity"])
        (('absurd',), None, ('negative', 'over_capacity'))
    """
    from mdrc_rl.transforms.sanity import CHECKS

    if isinstance(option, bool):
        return DEFAULT_CHECKS if option else None
    if isinstance(option, str) or not isinstance(option, Sequence) or sorted(set(option) - set(CHECKS)):
        raise ValueError(f"defense option sanity must be true, false or a list of {list(CHECKS)}, got {option!r}")
    return tuple(c for c in CHECKS if c in option)


def recovery_of(defense):
    """The recovery of a defense :func:`make_defense` built (itself when it has no sanity check).

    For MDRC that is the whole :class:`MDRCDefense` chain (history, checks, recovery, box), or
    the :class:`~mdrc_rl.transforms.projection.ModelFeatures` around it when the env observes
    features the model was not trained on (it reads the chain's attributes through).
    """
    if isinstance(defense, Compose) and not isinstance(defense, MDRCDefense):
        return defense[-1]
    return defense


def sanity_check_of(defense) -> SensorSanityCheck | None:
    """The sanity check of a defense :func:`make_defense` built, None without one."""
    if isinstance(defense, Compose) and isinstance(defense[0], SensorSanityCheck):
        return defense[0]
    return None


def _recovery(name: str, cfg: dict, features: Sequence[str], attack: Mapping | None, seed: int | None):
    if name not in DEFENSES:
        raise ValueError(f"unknown defense {name!r}; expected one of {['none', *DEFENSES]}")
    entry = DEFENSES[name]
    if not entry.needs_model:
        return entry.build(name, cfg, None, features, attack, seed)
    if cfg.get("model") is None:
        if entry.per_city:
            raise ValueError(f"defense {name!r} runs a model trained on the target city only: train it with "
                             f"`mdrc train-recovery --method {name} --scenario <city>` and give model=<its checkpoint>")  # fmt: skip
        raise ValueError(f"defense {name!r} needs a model (a shipped model's city or a checkpoint path)")
    path = recovery_path(str(cfg.pop("model")))
    model = load_recovery(path)
    model_feature_indices(features, model.features, f"{path} (defense {name!r})")  # refuses a feature it cannot see
    recovery = entry.build(name, cfg, model, features, attack, seed)
    if tuple(model.features) == tuple(features) or not _feature_bound(recovery):
        return recovery
    return ModelFeatures(recovery, features, model.features)


def _feature_bound(recovery) -> bool:
    """Whether a recovery works on its model's features only (the baselines work on any)."""
    stages = recovery.transforms if isinstance(recovery, Compose) else [recovery]
    return any(getattr(stage, "required_features", lambda: None)() is not None for stage in stages)


for _name, _cls in (("last_value", LastValueHold), ("hold", LastValueHold), ("zero_fill", ZeroFill), ("interp", UpstreamInterpolation)):
    register_defense(_name, DEFENSE_OPTIONS[_name], needs_model=False)(lambda name, cfg, model, features, attack, seed, _cls=_cls: _cls())


def _noise_option(cfg: dict, attack: Mapping | None) -> float | None:
    """``noise_std`` of a config: from_attack (the attack's, an oracle), estimate (None) or a number."""
    noise = cfg.pop("noise_std", "from_attack")
    if noise == "from_attack":
        return noise_std_of(attack)
    return None if noise == "estimate" else float(noise)


@register_defense("kalman", DEFENSE_OPTIONS["kalman"])
def _kalman(name: str, cfg: dict, model, features, attack, seed) -> KalmanRecovery:
    if cfg.get("noise_std", "from_attack") == "estimate":
        raise ValueError("defense 'kalman' has no blind mode: give noise_std from_attack (oracle) or a number")
    std = _noise_option(cfg, attack)
    return KalmanRecovery(float(model.clean_change_ms) * float(model.scale) ** 2, max(std**2, 1e-2))


def _mdrc(name: str, cfg: dict, model, features, attack, seed) -> MDRCDefense:
    noise_std = _noise_option(cfg, attack)
    unknown = sorted(set(cfg) - set(_OPTIONS))
    if unknown:
        raise ValueError(f"defense {name!r} takes model, noise_std and {list(_OPTIONS)}, got unknown {unknown}")
    cfg.setdefault("seed", seed)
    start = cfg.get("start_step")
    if start is not None and start > model.diffusion_steps:  # the config bounds it by MAX_DIFFUSION_STEPS only
        raise ValueError(f"defense.start_step={start} is beyond the model's T={model.diffusion_steps} diffusion steps; "
                         f"give a step in [0, {model.diffusion_steps}] or null (from the noise level)")  # fmt: skip
    blind = noise_std is None
    if cfg.get("quiet", "auto") == "auto":
        cfg["quiet"] = BLIND_QUIET if blind else 0.0
    if cfg.get("noise_window", "auto") == "auto":
        cfg["noise_window"] = BLIND_WINDOW if blind else 1
    return MDRCDefense(model, noise_std=noise_std, **cfg)


for _name in ("mdrc", "ddim_target", "mdrc_ddpm"):  # by the config's name: mdrc's dataclass is the paper's (mdrc_paper)
    register_defense(_name, option_class("defense", _name), per_city=_name == "ddim_target")(_mdrc)


@register_defense("dmbp", DEFENSE_OPTIONS["dmbp"], per_city=True)
def _dmbp(name: str, cfg: dict, model, features, attack, seed) -> MDRCDefense:
    """DDPM from the noise level's step, one copy; DDPM RePaint over every step."""
    noise = cfg.pop("noise_std", "from_attack")
    unknown = sorted(set(cfg) - {"resamples", "seed"})
    if unknown:
        raise ValueError(f"defense 'dmbp' takes model, noise_std, resamples, got unknown {unknown}")
    options = {"noise_std": noise, "sampler": "ddpm", "repaint_steps": model.diffusion_steps,
               "resamples": int(cfg.get("resamples", 1)), "seed": cfg.get("seed", seed)}  # fmt: skip
    return _mdrc(name, options, model, features, attack, seed)


@register_defense("robustlight", DEFENSE_OPTIONS["robustlight"], per_city=True)
def _robustlight(name: str, cfg: dict, model, features, attack: Mapping | None, seed: int | None) -> MDRCDefense:
    """RobustLight as an :class:`MDRCDefense`: DDPM from its depth rule's step, ``repeats`` copies averaged."""
    unknown = sorted(set(cfg) - {"repeats", "depth", "resamples", "seed"})
    if unknown:
        raise ValueError(f"defense 'robustlight' takes model, repeats, depth, resamples, got unknown {unknown}")
    repeats, depth = int(cfg.get("repeats", 50)), cfg.get("depth", "rule")
    if repeats < 1:
        raise ValueError(f"robustlight repeats must be >= 1, got {repeats}")
    if depth == "rule":
        k = robustlight_depth(attack, model.diffusion_steps)
    elif isinstance(depth, int) and not isinstance(depth, bool) and 0 <= depth <= model.diffusion_steps:
        k = depth
    else:
        raise ValueError(f"robustlight depth must be 'rule' or a step in [0, {model.diffusion_steps}], got {depth!r}")
    # noise_std only decides whether to denoise (mode auto); the start step is k.
    noise_std = noise_std_of(attack) if k > 0 else 0.0
    return MDRCDefense(model, noise_std=noise_std, start_step=k, sampler="ddpm", ensemble=repeats,
                        repaint_steps=model.diffusion_steps, resamples=int(cfg.get("resamples", 1)),
                        seed=cfg.get("seed", seed))  # fmt: skip
