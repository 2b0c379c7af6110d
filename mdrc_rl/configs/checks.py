"""Checks of a composed command config that a type alone cannot express, run before any work.

Examples:
    >>> from mdrc_rl.runs.config import load_config
    >>> check_command("simulate", load_config("simulate", ["env.episode_seconds=0"]))
    Traceback (most recent call last):
    ...
    ValueError: env.episode_seconds must be null (the scenario's length) or between 15 and 604800 s, got 0.0
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from mdrc_rl.configs.groups import FEATURES, SANITY_CHECKS, EnvConfig, option_class
from mdrc_rl.layout import APPROACHES
from mdrc_rl.limits import (
    MAX_ATTACK_SCALE,
    MAX_DIFFUSION_STEPS,
    MAX_EPISODE_SECONDS,
    MAX_SAMPLES,
    MAX_SEED,
)

_OUTPUT_FILES = ("out", "report")
_OUTPUT_DIRS = ("store", "figures_dir", "out_dir")
#: Commands whose ``out`` is a folder, not a file.
_OUT_IS_DIR = ("corpus", "export")
#: What ``mdrc corpus --probe`` may run on a city nobody trained on.
PROBE_CONTROLLERS = ("none", "fixed_time", "max_pressure", "advanced_max_pressure")


def check_seed(key: str, value) -> None:
    """A seed SUMO and torch accept."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        raise ValueError(f"{key} must be an integer in [0, {MAX_SEED}] (SUMO's seed range), got {value!r}")


def check_integer(key: str, value, low: int, high: int, what: str = "") -> None:
    """``ValueError`` unless ``value`` is an integer (not a bool) in ``[low, high]``; ``what`` says what it is."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{key} must be an integer in [{low}, {high}]{what}, got {value!r}")


def check_number(key: str, value, low: float = -math.inf, high: float = math.inf, what: str = "",
                 above: bool = False) -> None:  # fmt: skip
    """``ValueError`` unless ``value`` is a finite number in ``[low, high]`` (``(low, high]`` when ``above``)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (low < value if above else low <= value) or not value <= high:
        bounds = (f"> {low:g}" if above else f">= {low:g}") if high == math.inf else f"in {'(' if above else '['}{low:g}, {high:g}]"
        raise ValueError(f"{key} must be a finite number {bounds}{what}, got {value!r}")


def check_features(features, key: str = "features") -> tuple[str, ...]:
    """Feature names, some of :data:`~mdrc_rl.configs.groups.FEATURES` each once, as a tuple.

    Examples:
        >>> check_features(["pressure", "speed"], "env.features")
        Traceback (most recent call last):
        ...
        ValueError: unknown feature 'speed' in env.features; expected some of ('pressure', 'running', 'queue', 'count', 'raw_pressure', 'outgoing_queue')
    """
    if isinstance(features, str):
        raise TypeError(f"{key} must be a sequence of names, got the string {features!r}")
    features = tuple(features)
    if not features:
        raise ValueError(f"{key} must name at least one of {FEATURES}")
    for name in features:
        if name not in FEATURES:
            raise ValueError(f"unknown feature {name!r}{'' if key == 'features' else ' in ' + key}; expected some of {FEATURES}")
    if len(set(features)) != len(features):
        raise ValueError(f"{key} repeat a name: {features}")
    return features


def check_choices(group: str, cfg: Mapping, choices: Mapping[str, tuple]) -> None:
    """``ValueError`` unless each choice field of ``cfg`` (``choices``: field -> accepted values) holds an accepted value.

    Examples:
        >>> check_choices("defense", {"mode": "fast"}, {"mode": ("auto", "denoise")})
        Traceback (most recent call last):
        ...
        ValueError: defense.mode must be one of ('auto', 'denoise'), got 'fast'
    """
    for key, accepted in choices.items():
        if key in cfg and (isinstance(cfg[key], bool) or cfg[key] not in accepted):
            raise ValueError(f"{group}.{key} must be one of {accepted}, got {cfg[key]!r}")


def option_choices(group: str, cfg: Mapping) -> dict[str, tuple]:
    """The choice fields of the ``attack`` or ``defense`` option ``cfg`` names (its dataclass's ``choices``)."""
    return getattr(option_class(group, cfg["name"]), "choices", {}) if "name" in cfg else {}


#: Integer fields of the attack options: (low, high, what they are).
_ATTACK_INTEGERS = {
    "queries": (1, 1_000_000, " (candidates per decision)"),
    "rounds": (1, 10_000, " (rounds the query budget is spent over)"),
    "pgd_steps": (1, 10_000, " (PGD steps)"),
    "steps": (1, 10_000, " (gradient steps per decision)"),
    "eot": (1, MAX_SAMPLES, " (defense draws averaged per step)"),
    "ramp_decisions": (1, 1_000_000, " (decisions the budget takes to reach scale)"),
}


def check_attack(cfg: Mapping) -> None:
    """An attack config's values in their ranges (the options of :mod:`mdrc_rl.configs.groups`).

    Examples:
        >>> check_attack({"name": "gaussian", "scale": 1e30})
        Traceback (most recent call last):
        ...
        ValueError: attack.scale must be a finite number in [0, 1e+06] (sensor units), got 1e+30
    """
    check_choices("attack", cfg, option_choices("attack", cfg))
    for direction in cfg.get("directions") or ():
        if direction not in APPROACHES:
            raise ValueError(f"attack.directions must name approaches among {APPROACHES} (a directional sensor each), "
                             f"got {direction!r}")  # fmt: skip
    if "scale" in cfg:
        check_number("attack.scale", cfg["scale"], 0.0, MAX_ATTACK_SCALE, " (sensor units)")
    for key, (low, high, what) in _ATTACK_INTEGERS.items():
        if key in cfg:
            check_integer(f"attack.{key}", cfg[key], low, high, what)
    if "rate" in cfg:
        check_number("attack.rate", cfg["rate"], 0.0, 1.0, " (a share of intersections or channels)")
    if "gain" in cfg:
        check_number("attack.gain", cfg["gain"], 0.0, MAX_ATTACK_SCALE, " (a factor on every reading)")
    if "sign" in cfg and cfg["sign"] not in (1, -1):
        raise ValueError(f"attack.sign must be 1 (readings too high) or -1 (too low), got {cfg['sign']!r}")
    if cfg.get("step_size") is not None:
        check_number("attack.step_size", cfg["step_size"], 0.0, MAX_ATTACK_SCALE, " or null (2.5 * scale / steps)", above=True)
    detector = cfg.get("detector") or {}
    if not 0 <= detector.get("recall", 1.0) <= 1:
        raise ValueError(f"attack.detector.recall must be in [0, 1] (a share of failed channels), got {detector['recall']}")
    if not 0 < detector.get("precision", 1.0) <= 1:
        raise ValueError(f"attack.detector.precision must be in (0, 1], got {detector['precision']}")


#: Integer fields of the defense options: (low, high, what they are).
_DEFENSE_INTEGERS = {
    "steps": (1, MAX_DIFFUSION_STEPS, " (strided DDIM steps of the partial denoising; 0 would switch it off)"),
    "repaint_steps": (1, MAX_DIFFUSION_STEPS, " (RePaint's reverse steps)"),
    "resamples": (1, MAX_SAMPLES, " (RePaint's U)"),
    "ensemble": (1, MAX_SAMPLES, " (samples averaged per recovery)"),
    "repeats": (1, MAX_SAMPLES, " (copies denoised and averaged)"),
}
#: Number fields of the defense options that are >= 0: (high, what they are).
_DEFENSE_NUMBERS = {
    "eta": (1.0, " (DDIM stochasticity: 0 deterministic, 1 DDPM-like)"),
    "repaint_eta": (1.0, " (stochasticity of RePaint's reverse steps)"),
    "consistency_share": (1.0, " (a share of an intersection's channels; 0: off)"),
    "stuck_zero": (math.inf, " (sensor units; 0: off)"),
    "consistency": (math.inf, " (sensor units; 0: off)"),
    "trust_radius": (math.inf, " (sensor units; 0: off)"),
}


def check_defense(cfg: Mapping) -> None:
    """A defense config's values in their ranges (the options of :mod:`mdrc_rl.configs.groups`).

    A fixed ``start_step`` is bounded here by :data:`~mdrc_rl.limits.MAX_DIFFUSION_STEPS`, the
    largest T a denoiser is trained with; the model's own T is known once it loads, and the
    defense factory refuses a start step beyond it then, before the episode starts.

    Examples:
        >>> check_defense({"name": "mdrc", "steps": 0})
        Traceback (most recent call last):
        ...
        ValueError: defense.steps must be an integer in [1, 1000] (strided DDIM steps of the partial denoising; 0 would switch it off), got 0
    """
    check_choices("defense", cfg, option_choices("defense", cfg))
    sanity = cfg.get("sanity", True)
    if not isinstance(sanity, bool) and (isinstance(sanity, str) or not isinstance(sanity, (list, tuple))
                                         or any(c not in SANITY_CHECKS for c in sanity)):  # fmt: skip
        raise ValueError(f"defense.sanity must be true, false or a list of {list(SANITY_CHECKS)} (physical checks "
                         f"besides the finite one), got {sanity!r}")  # fmt: skip
    for key, (low, high, what) in _DEFENSE_INTEGERS.items():
        if key in cfg:
            check_integer(f"defense.{key}", cfg[key], low, high, what)
    for key, (high, what) in _DEFENSE_NUMBERS.items():
        if key in cfg:
            check_number(f"defense.{key}", cfg[key], 0.0, high, what)
    if cfg.get("start_step") is not None:
        check_integer("defense.start_step", cfg["start_step"], 0, MAX_DIFFUSION_STEPS,
                      " or null (from the noise level); at most the model's T")  # fmt: skip
    if "depth" in cfg and cfg["depth"] != "rule":
        check_integer("defense.depth", cfg["depth"], 0, MAX_DIFFUSION_STEPS, " or 'rule'; at most the model's T")
    noise = cfg.get("noise_std", "from_attack")
    if noise not in ("from_attack", "estimate"):
        check_number("defense.noise_std", noise, 0.0, MAX_ATTACK_SCALE, " or from_attack (oracle) or estimate (blind)")
    if cfg.get("quiet", "auto") != "auto":
        check_number("defense.quiet", cfg["quiet"], 0.0, what=" or auto (sensor units)")
    if cfg.get("noise_window", "auto") != "auto":
        check_integer("defense.noise_window", cfg["noise_window"], 1, 1_000_000, " or auto (decisions)")


def check_option(group: str, cfg: Mapping) -> Mapping:
    """An option of the ``attack`` or ``defense`` group checked (:func:`check_attack`, :func:`check_defense`); returned unchanged.

    A controller's settings are checked when they resolve (its checkpoint is read then).
    """
    check = {"attack": check_attack, "defense": check_defense}.get(group)
    if check is not None:
        check(cfg)
    return cfg


def check_scenario(scenario) -> None:
    """Scenario settings a type cannot check: ``unmappable`` one of :data:`~mdrc_rl.configs.groups.UNMAPPABLE`."""
    from mdrc_rl.configs.groups import UNMAPPABLE

    if scenario["unmappable"] not in UNMAPPABLE:
        raise ValueError(f"scenario.unmappable must be one of {UNMAPPABLE} (refuse the city, or leave those signals "
                         f"their own program), got {scenario['unmappable']!r}")  # fmt: skip
    share = scenario["emergency_share"]
    if share is not None:
        check_number("scenario.emergency_share", share, 0.0, 1.0, " or null (a share of the trips)")


def check_env(env) -> None:
    """Env settings in their ranges (decision interval, yellow, phases, episode length, features, reward, teleports).

    ``env`` is a mapping or an OmegaConf node of :class:`~mdrc_rl.configs.groups.EnvConfig`.
    """
    interval = env["decision_interval"]
    if not 1 <= interval <= 3600:
        raise ValueError(f"env.decision_interval must be in [1, 3600] s, got {interval}")
    if not 0 <= env["yellow"] < interval:
        raise ValueError(f"env.yellow must be >= 0 and below env.decision_interval ({interval}), got {env['yellow']}")
    if not 2 <= env["n_phases"] <= 8:
        raise ValueError(f"env.n_phases must be in [2, 8], got {env['n_phases']}")
    seconds = env["episode_seconds"]
    if seconds is not None and not interval <= seconds <= MAX_EPISODE_SECONDS:
        raise ValueError(f"env.episode_seconds must be null (the scenario's length) or between "
                         f"{interval} and {MAX_EPISODE_SECONDS} s, got {seconds}")  # fmt: skip
    check_features(env["features"], "env.features")
    check_choices("env", env, EnvConfig.choices)
    check_number("env.reward_scale", env["reward_scale"], 0.0, what=" (the factor on the reward)", above=True)
    teleport = env["time_to_teleport"]
    if teleport != -1:
        check_number("env.time_to_teleport", teleport, 0.0, MAX_EPISODE_SECONDS, " s, or -1 (no teleports)", above=True)


def check_groups(cfg: DictConfig) -> None:
    """The ``attack`` and ``defense`` options as the run builds them: their fields, types and ranges.

    Checked here as well as where the objects are built, so ``--show-config`` refuses what
    the run would (``+defense.steps=8`` with no defense, ``attack.scale=1e30``).
    """
    from mdrc_rl.configs import resolve_option  # the package imports this module

    for group in ("attack", "defense"):
        if group not in cfg or not isinstance(cfg[group], DictConfig):
            continue
        resolve_option(group, cfg[group])  # checks the values (check_attack / check_defense)


def check_writable(key: str, path: str | None, directory: bool = False) -> None:
    """``path`` (a file, or a directory) can be written: checked before a long run, not after."""
    if path is None:
        return
    target = Path(path)
    if not directory and target.is_dir():
        raise ValueError(f"{key}={path} is a directory; expected a file path")
    if directory and target.exists() and not target.is_dir():
        raise ValueError(f"{key}={path} is a file; expected a directory")
    parent = target if directory else target.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    try:  # a real write: os.access says yes to root on read-only and virtual file systems
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as err:
        raise ValueError(f"{key}={path} cannot be written: {parent} refuses new files ({err.strerror})") from err
    if not directory and target.exists() and not os.access(target, os.W_OK):
        raise ValueError(f"{key}={path} cannot be written (the file is read-only)")


def check_once(key: str, values, what: str, shown=None) -> None:
    """``ValueError`` when a list repeats an entry: a repeated seed or controller would be run and averaged twice.

    ``shown``: how each entry is named in the message (``values`` by default; the specs when
    ``values`` are what they resolve to, so two spellings of one controller are a repeat).
    """
    seen, twice = [], []
    for v, label in zip(values, values if shown is None else shown, strict=True):
        if v in seen:
            twice += [label] if label not in twice else []
        seen.append(v)
    if twice:
        raise ValueError(f"{key} lists {', '.join(map(str, twice))} more than once; give each {what} once "
                         f"(a repeat would run the same episodes again and weigh them twice in the means)")  # fmt: skip


def check_command(command: str, cfg: DictConfig) -> DictConfig:
    """Every check that applies to the command's config; returns it unchanged.

    The groups every command that runs a city shares are checked the same way wherever they
    stand: ``env`` (:func:`check_env`), ``attack`` and ``defense`` (:func:`check_option`, also
    an attack spec such as collect's ``attack_spec``), the seeds; a list of controller specs
    (``controllers``) resolves here, so a bad one fails before the first episode.
    """
    from mdrc_rl.configs import option_from_spec

    if "env" in cfg:
        check_env(cfg.env)
    if OmegaConf.is_dict(cfg.get("scenario")):
        check_scenario(cfg.scenario)
    check_groups(cfg)  # attack and defense: fields, types and ranges (check_option), the scale, the detector
    if "attack_spec" in cfg:
        option_from_spec("attack", cfg.attack_spec)
        if cfg.attack_spec != "none" and OmegaConf.is_dict(cfg.get("attack")) and cfg.attack.name != "none":
            raise ValueError(f"give the attack as the attack group (attack={cfg.attack.name} attack.<key>=...) or as a "
                             f"spec (--attack {cfg.attack_spec}), not both")  # fmt: skip
    if "controllers" in cfg:
        if not cfg.controllers:
            raise ValueError("controllers must list at least one controller")
        resolved = [json.dumps(c, sort_keys=True) for c in controller_specs(cfg)]
        check_once("controllers", resolved, "controller", shown=list(cfg.controllers))
    for key in ("seed", "recording_seed"):
        if key in cfg:
            check_seed(key, cfg[key])
    for key in ("seeds", "seeds_large", "collect_seeds"):
        if key in cfg:
            if not cfg[key]:
                raise ValueError(f"{key} must list at least one seed")
            for s in cfg[key]:
                check_seed(key, s)
            check_once(key, list(cfg[key]), "seed")
    if command == "meta_train":
        if len(cfg.sources) < 2:
            raise ValueError(f"sources must list two or more source cities (names or files) or their data for "
                             f"Reptile to meta-learn across, got {list(cfg.sources)}")  # fmt: skip
        check_once("sources", list(cfg.sources), "source")
    dirs = (*_OUTPUT_DIRS, "out") if command in _OUT_IS_DIR else _OUTPUT_DIRS
    for key in _OUTPUT_FILES:
        if key in cfg and key not in dirs:
            check_writable(key, cfg[key])
    for key in dirs:
        if key in cfg:
            check_writable(key, cfg[key], directory=True)
    if command == "corpus":
        if cfg.networks < 1:
            raise ValueError(f"networks must be an integer >= 1, got {cfg.networks}")
        if not 0 < cfg.duration <= MAX_EPISODE_SECONDS:
            raise ValueError(f"duration must be > 0 and at most {MAX_EPISODE_SECONDS} s, got {cfg.duration}")
        if cfg.probe not in PROBE_CONTROLLERS:
            raise ValueError(f"probe must be one of {list(PROBE_CONTROLLERS)} (a learned controller has no checkpoint for a "
                             f"generated city), got {cfg.probe!r}")  # fmt: skip
        if cfg.probe != "none" and not cfg.check:
            raise ValueError("probe runs in the env check's process; it needs check=true")
    if command in ("train_controller", "train_recovery") and "episode_seconds" in cfg:
        seconds = cfg.episode_seconds
        if seconds is not None and not 15 <= seconds <= MAX_EPISODE_SECONDS:
            raise ValueError(f"episode_seconds must be null or between 15 and {MAX_EPISODE_SECONDS} s, got {seconds}")
    return cfg


def controller_specs(cfg: DictConfig) -> list[dict]:
    """The controllers of a command with a ``controllers`` list (``name`` or ``name:key=value`` specs), as configs.

    The command's ``controller`` group, when it has one, gives the ``checkpoint`` and
    ``transfer_from`` of the entries of its name that set neither (``mdrc compare
    --controllers advanced_mplight fixed_time controller=advanced_mplight
    controller.transfer_from=hangzhou_1``).

    Raises:
        ValueError: an unknown controller or key, or ``controller`` settings that no entry takes.
    """
    from mdrc_rl.configs import option_from_spec

    specs = [option_from_spec("controller", str(c)) for c in cfg.controllers]
    group = cfg.get("controller")
    if not OmegaConf.is_dict(group) or (group.checkpoint is None and group.transfer_from is None):
        return specs
    takes = [s for s in specs if s["name"] == group.name and s["checkpoint"] is None and s["transfer_from"] is None]
    if not takes:
        given = "controller.checkpoint" if group.checkpoint is not None else "controller.transfer_from"
        raise ValueError(f"{given} is given for controller {group.name!r} (controller.name), but controllers "
                         f"{list(cfg.controllers)} lists no {group.name} without its own settings; add it, or give "
                         f"the settings in its spec ({group.name}:transfer_from=<city>)")  # fmt: skip
    for s in takes:
        s.update(checkpoint=group.checkpoint, transfer_from=group.transfer_from)
    return specs
