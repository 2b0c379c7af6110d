"""A resumable grid of closed-loop episodes (scenarios x controllers x attacks x defenses x seeds).

Each episode's fully resolved config (:func:`episode_config`: scenario, env settings,
controller and its checkpoint's sha256, attack and defense with every parameter and the
defense checkpoint's sha256, seed) keys its record in the :class:`ResultStore`; a finished
episode is written at once, so a killed grid resumes where it stopped, and an episode whose
settings differ in any way from a stored one is run again.

Examples:
    >>> cfg = episode_config("grid2x2", "fixed_time", 2, attack={"name": "gaussian", "scale": 3.54})
    >>> cfg["attack"], cfg["env"]["decision_interval"], cfg["controller"]
    ({'name': 'gaussian', 'scale': 3.54}, 15, {'name': 'fixed_time', 'checkpoint_sha256': None})
    >>> episode_label(cfg)
    'grid2x2__fixed_time__gaussian_3.54__seed2'
"""

from __future__ import annotations

import statistics
from collections.abc import Mapping, Sequence

from omegaconf import OmegaConf
from tqdm.auto import tqdm

from mdrc_rl.configs import resolve_option
from mdrc_rl.configs.groups import EnvConfig, ScenarioConfig
from mdrc_rl.evaluation.closed_loop import defense_label, episode_features, run_episode
from mdrc_rl.evaluation.store import ResultStore, checkpoint_sha256

KIND = "episode"


def resolve_env(env: Mapping | None = None) -> dict:
    """Every env setting, defaults filled in and types checked (``ValueError`` otherwise)."""
    from omegaconf.errors import OmegaConfBaseException

    env = dict(env or {})
    unknown = sorted(set(env) - set(OmegaConf.structured(EnvConfig)))
    if unknown:
        raise ValueError(f"unknown env settings {unknown}; expected some of {sorted(OmegaConf.structured(EnvConfig))}")
    if "features" in env:
        env["features"] = list(env["features"])
    try:
        return OmegaConf.to_container(OmegaConf.merge(OmegaConf.structured(EnvConfig), env), resolve=True)
    except OmegaConfBaseException as err:
        raise ValueError(f"bad env settings {env}: {err}") from err


def resolve_scenario(scenario) -> dict:
    """A scenario config dict from a name or a mapping (``name``, ``emergency_share``)."""
    if isinstance(scenario, str):
        scenario = {"name": scenario}
    if OmegaConf.is_config(scenario):
        scenario = OmegaConf.to_container(scenario, resolve=True)
    return OmegaConf.to_container(OmegaConf.merge(OmegaConf.structured(ScenarioConfig), dict(scenario)), resolve=True)


def controller_identity(controller: str, scenario: str) -> dict:
    """A controller's name and, for a learned one, the sha256 of the checkpoint it loads."""
    from mdrc_rl.controllers import LEARNED, required_features
    from mdrc_rl.controllers.learned import shipped_checkpoint

    required_features(controller)  # unknown names fail here
    sha = checkpoint_sha256(shipped_checkpoint(controller, scenario)) if controller in LEARNED else None
    return {"name": controller, "checkpoint_sha256": sha}


def defense_identity(defense) -> dict:
    """A defense config with every parameter and the sha256 of the model it loads."""
    from mdrc_rl.transforms.recovery_checkpoint import recovery_path

    cfg = resolve_option("defense", defense)
    if "model" in cfg:
        cfg["checkpoint_sha256"] = checkpoint_sha256(recovery_path(str(cfg["model"])))
    return cfg


def episode_config(scenario, controller: str, seed: int, attack=None, defense=None, env: Mapping | None = None) -> dict:
    """The fully resolved config of one closed-loop episode: what its record is keyed by."""
    scen = resolve_scenario(scenario)
    env_cfg = resolve_env(env)
    env_cfg["features"] = list(episode_features(controller, env_cfg["features"]))
    attack_cfg = resolve_option("attack", attack)
    defense_cfg = defense_identity(defense)
    if attack_cfg.get("knows_defense") and defense_cfg["name"] == "none":
        raise ValueError(f"attack {attack_cfg['name']!r} has knows_defense: true but no defense was given to query")
    return {
        "scenario": scen,
        "env": env_cfg,
        "controller": controller_identity(controller, scen["name"]),
        "attack": attack_cfg,
        "defense": defense_cfg,
        "seed": int(seed),
    }


def episode_label(cfg: Mapping) -> str:
    """A readable name of an episode config (display only; the key is the config's hash)."""
    from mdrc_rl.transforms import attack_label

    parts = [cfg["scenario"]["name"], cfg["controller"]["name"]]
    attack, defense = attack_label(cfg["attack"]), defense_label(cfg["defense"])
    parts += [p for p in (attack, defense) if p != "none"]
    return "__".join([*parts, f"seed{cfg['seed']}"])


def run_config(cfg: Mapping, progress: bool = False, on_step=None) -> dict:
    """Run the episode a resolved config describes; its metrics (``on_step``: see ``run_episode``)."""
    env = dict(cfg["env"])
    if cfg["scenario"].get("emergency_share") is not None:
        env["emergency_share"] = float(cfg["scenario"]["emergency_share"])
    defense = {k: v for k, v in cfg["defense"].items() if k != "checkpoint_sha256"}
    return run_episode(cfg["scenario"]["name"], cfg["controller"]["name"], cfg["seed"],
                       attack=dict(cfg["attack"]), defense=defense, on_step=on_step, progress=progress, **env)  # fmt: skip


def run_grid(
    store: ResultStore,
    scenarios: Sequence,
    controllers: Sequence[str],
    seeds: Sequence[int],
    attacks: Sequence = (None,),
    defenses: Sequence = (None,),
    env: Mapping | None = None,
    progress: bool = True,
    run: bool = True,
) -> list[dict]:
    """Every episode of the grid from the store, running the missing ones (unless ``run=False``).

    Returns:
        The results of the episodes present, each with its record's ``config`` under
        ``"config"``, in grid order.
    """
    configs = [episode_config(s, c, seed, a, d, env) for s in scenarios for c in controllers
               for a in attacks for d in defenses for seed in seeds]  # fmt: skip
    results = []
    bar = tqdm(configs, desc="grid", unit="episode", disable=not progress)
    for cfg in bar:
        label = episode_label(cfg)
        result = store.get(KIND, cfg)
        if result is None and run:
            bar.set_postfix_str(label)
            result = run_config(cfg)
            store.put(KIND, cfg, result, label)
        if result is not None:
            results.append({**result, "config": cfg})
    return results


def mean_std(values: Sequence[float]) -> str:
    """``mean ± std`` (sample std; just the mean for one value).

    Examples:
        >>> mean_std([1.0, 2.0, 3.0])
        '2.0 ± 1.0'
        >>> mean_std([4.0])
        '4.0'
    """
    mean = statistics.fmean(values)
    if len(values) < 2:
        return f"{mean:.1f}"
    return f"{mean:.1f} ± {statistics.stdev(values):.1f}"


def summarize(results: Sequence[dict], metrics: Sequence[str]) -> dict[tuple[str, str], dict]:
    """Group results by (scenario, controller): per metric ``mean ± std`` and the seeds."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        groups.setdefault((r["scenario"], r["controller"]), []).append(r)
    out = {}
    for key, rows in groups.items():
        out[key] = {m: mean_std([float(r[m]) for r in rows]) for m in metrics}
        out[key]["seeds"] = sorted(int(r["seed"]) for r in rows)
        out[key]["wall_seconds"] = statistics.fmean(float(r["wall_seconds"]) for r in rows)
    return out
