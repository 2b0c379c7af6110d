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

import functools
import json
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path

from omegaconf import OmegaConf

from mdrc_rl.configs import resolve_option
from mdrc_rl.configs.checks import check_env, check_scenario
from mdrc_rl.configs.groups import ControllerConfig, EnvConfig, ScenarioConfig
from mdrc_rl.envs.traffic_signal_env import UNMAPPABLE
from mdrc_rl.runs.episode import defense_label, episode_features, run_episode
from mdrc_rl.runs.intervals import mean_interval
from mdrc_rl.runs.store import ResultStore, canonical, checkpoint_sha256, file_sha256
from mdrc_rl.scenarios.load import scenario_label

KIND = "episode"
#: The code version of an episode's results (everything ``run_config`` runs: env, controllers, attacks, defenses):
#: bump it in the change that alters them, so the store computes the records older code made again
#: instead of reusing them (``runs/store.py``).
CODE_VERSION = 1
_FILE_SETTINGS = ("routes", "begin", "duration")


def resolve_env(env: Mapping | None = None) -> dict:
    """Every env setting, defaults filled in, types and ranges checked (``ValueError`` otherwise, :func:`~mdrc_rl.configs.checks.check_env`)."""
    from omegaconf.errors import OmegaConfBaseException

    env = dict(env or {})
    unknown = sorted(set(env) - set(OmegaConf.structured(EnvConfig)))
    if unknown:
        raise ValueError(f"unknown env settings {unknown}; expected some of {sorted(OmegaConf.structured(EnvConfig))}")
    if "features" in env:
        env["features"] = list(env["features"])
    try:
        full = OmegaConf.to_container(OmegaConf.merge(OmegaConf.structured(EnvConfig), env), resolve=True)
    except OmegaConfBaseException as err:
        raise ValueError(f"bad env settings {env}: {err}") from err
    check_env(full)
    return full


def resolve_scenario(scenario) -> dict:
    """A scenario's identity: its config with defaults filled in, and for a city given by files their sha256.

    ``scenario`` is a name, a ``.sumocfg``/``.net.xml`` path or a mapping (``name``,
    ``emergency_share``, ``routes``, ``begin``, ``duration``, ``unmappable``). Settings at
    their defaults are left out, so a bundled scenario's identity is what it was before
    cities could be given by files; a city given by files adds ``files_sha256`` (the
    ``.sumocfg`` itself, the network and every file SUMO reads, by file name), so an edited
    file never reuses a stored result, while its path (``name``, as typed) is kept but is no
    part of the record's key (:func:`~mdrc_rl.runs.store.identity`): the same files found
    from another venv or working directory are the same record.
    """
    from mdrc_rl.scenarios import is_scenario_file

    if isinstance(scenario, (str, Path)):
        scenario = {"name": str(scenario)}
    if OmegaConf.is_config(scenario):
        scenario = OmegaConf.to_container(scenario, resolve=True)
    full = OmegaConf.to_container(OmegaConf.merge(OmegaConf.structured(ScenarioConfig), dict(scenario)), resolve=True)
    check_scenario(full)
    out = {"name": full["name"], "emergency_share": full["emergency_share"]}
    out.update({k: full[k] for k in _FILE_SETTINGS if full[k] not in (None, [])})
    if full["unmappable"] != UNMAPPABLE[0]:
        out["unmappable"] = full["unmappable"]
    if is_scenario_file(full["name"]):
        files = {f.resolve(): f for f in (Path(full["name"]), *_input_files(canonical(scenario_spec(out))))}
        out["files_sha256"] = {f.name: file_sha256(f) for f in files}
    return out


@functools.lru_cache(maxsize=64)
def _input_files(spec_json: str) -> tuple[Path, ...]:
    """The files SUMO reads for a city given by files (read once per process; hashed on each call)."""
    from mdrc_rl.scenarios import load_scenario

    return load_scenario(json.loads(spec_json)).input_files


def scenario_spec(scenario: Mapping) -> dict:
    """What :func:`~mdrc_rl.scenarios.load_scenario` takes from a resolved scenario (no hashes)."""
    return {k: v for k, v in scenario.items() if k not in ("files_sha256", "unmappable")}


def resolve_controller(controller) -> dict:
    """A controller config (name, and optional ``checkpoint`` / ``transfer_from``) from a name or mapping."""
    if isinstance(controller, str):
        controller = {"name": controller}
    if OmegaConf.is_config(controller):
        controller = OmegaConf.to_container(controller, resolve=True)
    return OmegaConf.to_container(OmegaConf.merge(OmegaConf.structured(ControllerConfig), dict(controller)), resolve=True)


def controller_identity(controller, scenario: str) -> dict:
    """A controller's name and, for a learned one, the sha256 of the checkpoint it loads.

    ``controller`` is a name or a mapping with ``checkpoint`` (a file trained on this city)
    or ``transfer_from`` (another city's checkpoint, run zero-shot); those appear in the
    identity only when set.
    """
    from mdrc_rl.controllers import required_features
    from mdrc_rl.controllers.learned import controller_checkpoint

    cfg = resolve_controller(controller)
    required_features(cfg["name"])  # unknown names fail here
    if cfg["checkpoint"] is not None and cfg["transfer_from"] is not None:
        raise ValueError("give controller.checkpoint or controller.transfer_from, not both")
    path = cfg["checkpoint"] or controller_checkpoint(cfg["name"], scenario, transfer_from=cfg["transfer_from"])
    if path is not None and cfg["checkpoint"] is None and cfg["transfer_from"] is None and not Path(path).is_file():
        raise ValueError(
            f"no shipped {cfg['name']} checkpoint for scenario {scenario!r}; run another city's zero-shot with "
            f"controller.transfer_from=<city> (e.g. hangzhou_1), train one with `mdrc train-controller --scenario "
            f"<its files> --controller {cfg['name']}` and run it with controller.checkpoint=<file>, or pick a rule-based controller"
        )
    out = {"name": cfg["name"], "checkpoint_sha256": None if path is None else checkpoint_sha256(path)}
    out.update({k: cfg[k] for k in ("checkpoint", "transfer_from") if cfg[k] is not None})
    return out


def defense_identity(defense) -> dict:
    """A defense config with every parameter and the sha256 of the model it loads.

    A model given by its path keeps the path in the config, but the key holds only its
    sha256 (:func:`~mdrc_rl.runs.store.identity`), so a copy of the file anywhere is the
    same defense; a shipped model's name (``"jinan_2"``) stays part of the key.

    ``sanity`` and the blind-operation options are left out at their defaults
    (``IDENTITY_DEFAULTS`` of :mod:`mdrc_rl.transforms.defense_factory`), so the records of
    defenses from before they existed keep their keys: at those defaults a run is
    bit-identical to one from before (the default sanity check changes only non-finite
    readings); any other value is part of the identity.
    """
    from mdrc_rl.diffusion.checkpoint import recovery_path
    from mdrc_rl.transforms.defense_factory import IDENTITY_DEFAULTS

    cfg = resolve_option("defense", defense)
    for key, default in IDENTITY_DEFAULTS.items():
        if key in cfg and cfg[key] == default and type(cfg[key]) is type(default):
            del cfg[key]
    if cfg.get("model") is not None:  # a per-city defense without its model is refused when it is built
        cfg["checkpoint_sha256"] = checkpoint_sha256(recovery_path(str(cfg["model"])))
    return cfg


def episode_config(scenario, controller: str, seed: int, attack=None, defense=None, env: Mapping | None = None) -> dict:
    """The fully resolved config of one closed-loop episode: what its record is keyed by."""
    scen = resolve_scenario(scenario)
    env_cfg = resolve_env(env)
    controller_cfg = controller_identity(controller, scenario_label(scen))
    env_cfg["features"] = list(episode_features(controller_cfg["name"], env_cfg["features"]))
    attack_cfg = resolve_option("attack", attack)
    defense_cfg = defense_identity(defense)
    if attack_cfg.get("knows_defense") and defense_cfg["name"] == "none":
        raise ValueError(f"attack {attack_cfg['name']!r} has knows_defense: true but no defense was given to query")
    return {
        "scenario": scen,
        "env": env_cfg,
        "controller": controller_cfg,
        "attack": attack_cfg,
        "defense": defense_cfg,
        "seed": int(seed),
    }


def episode_label(cfg: Mapping) -> str:
    """A readable name of an episode config (display only; the key is the config's hash)."""
    from mdrc_rl.transforms import attack_label

    parts = [scenario_label(cfg["scenario"]), cfg["controller"]["name"]]
    if cfg["controller"].get("transfer_from"):
        parts[-1] += f"_from_{scenario_label(cfg['controller']['transfer_from'])}"
    attack, defense = attack_label(cfg["attack"]), defense_label(cfg["defense"])
    parts += [p for p in (attack, defense) if p != "none"]
    return "__".join([*parts, f"seed{cfg['seed']}"])


def run_config(cfg: Mapping, progress: bool = False, on_step=None) -> dict:
    """Run the episode a resolved config describes; its metrics (``on_step``: see ``run_episode``)."""
    env = dict(cfg["env"])
    if "unmappable" in cfg["scenario"]:
        env["unmappable"] = cfg["scenario"]["unmappable"]
    defense = {k: v for k, v in cfg["defense"].items() if k != "checkpoint_sha256"}
    controller = {k: v for k, v in cfg["controller"].items() if k != "checkpoint_sha256"}
    return run_episode(scenario_spec(cfg["scenario"]), controller, cfg["seed"],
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
    backend: str | None = None,
    workers: int | None = None,
) -> list[dict]:
    """Every episode of the grid from the store, running the missing ones (unless ``run=False``).

    Args:
        backend: Where the missing episodes run (:func:`~mdrc_rl.runs.runner.run_cells`): ``inline`` (this
            process, one after another), ``local`` (``workers`` processes) or ``ray``; None: what
            :func:`~mdrc_rl.runs.runner.grid_settings` set (``inline`` outside it).
        workers: Episodes at once (default: the backend's).

    Returns:
        The results of the episodes present, each with its record's ``config`` under
        ``"config"``, in grid order.

    Raises:
        ValueError: an episode failed (after the runner's retries): its label and error.
    """
    from mdrc_rl.runs.runner import Cell, current_settings, run_cells

    configs = [episode_config(s, c, seed, a, d, env) for s in scenarios for c in controllers
               for a in attacks for d in defenses for seed in seeds]  # fmt: skip
    if run:
        cells = [Cell(KIND, cfg, episode_label(cfg), CODE_VERSION) for cfg in configs]
        settings = current_settings() if backend is None else {"backend": backend, "workers": workers}
        report = run_cells(store, cells, progress=progress, **settings)
        if report.failed:
            raise ValueError("episodes failed: " + report.summary())
    results = []
    for cfg in configs:
        result = store.get(KIND, cfg, CODE_VERSION)
        if result is not None:
            results.append({**result, "config": cfg})
    return results


def summarize(results: Sequence[dict], metrics: Sequence[str]) -> dict[tuple[str, str], dict]:
    """Group results by (scenario, controller): per metric ``mean [95% t interval]`` and the seeds."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        groups.setdefault((r["scenario"], r["controller"]), []).append(r)
    out = {}
    for key, rows in groups.items():
        out[key] = {m: mean_interval([float(r[m]) for r in rows]) for m in metrics}
        out[key]["seeds"] = sorted(int(r["seed"]) for r in rows)
        out[key]["wall_seconds"] = statistics.fmean(float(r["wall_seconds"]) for r in rows)
    return out
