"""``mdrc train-controller``: config -> trained, checkpointed (and optionally shipped) controller."""

from __future__ import annotations

import dataclasses
from collections.abc import Collection, Sequence

import torch
from omegaconf import DictConfig, OmegaConf

from mdrc_rl.configs.groups import EnvConfig
from mdrc_rl.configs.training import CONTROLLER_ENV_SETTINGS
from mdrc_rl.controllers.learned import LEARNED, shipped_checkpoint
from mdrc_rl.io import torch_save_atomic
from mdrc_rl.runs.config import load_config
from mdrc_rl.scenarios.load import given_by_files, scenario_label, scenario_setting
from mdrc_rl.trainers.controller_dqn import ControllerTrainConfig, ControllerTrainer, run_dir
from mdrc_rl.trainers.loggers import finish_run


def training_config(cfg: DictConfig | Sequence[str]) -> tuple[ControllerTrainConfig, bool, bool]:
    """The training config and the ``ship`` and ``resume`` flags from a composed config or overrides.

    Examples:
        >>> cfg, ship, resume = training_config(["scenario=hangzhou_1", "rounds=3"])
        >>> cfg.scenario, cfg.rounds, cfg.controller, ship, resume
        ('hangzhou_1', 3, 'advanced_mplight', False, False)
    """
    if not isinstance(cfg, DictConfig):
        cfg = load_config("train_controller", cfg)
    raw = OmegaConf.to_container(cfg, resolve=True)
    ship, resume = bool(raw.pop("ship")), bool(raw.pop("resume"))
    raw["scenario"] = scenario_setting(raw["scenario"])
    raw["controller"] = raw["controller"]["name"]
    if "env" in raw:
        raw["env"], raw["episode_seconds"] = controller_env(raw["controller"], raw["env"], raw["episode_seconds"])
    known = {f.name for f in dataclasses.fields(ControllerTrainConfig)}
    return ControllerTrainConfig(**{k: v for k, v in raw.items() if k in known}), ship, resume


def controller_env(controller: str, env: dict, episode_seconds: float | None,
                   given: Collection[str] = ()) -> tuple[dict, float | None]:  # fmt: skip
    """The env group of ``mdrc train-controller`` as the trainer takes it: the settings changed, and the episode length.

    The features and reward are the controller's: ``env.features`` or ``env.reward`` naming others
    is refused, as is an ``env.episode_seconds`` beside another ``episode_seconds``. At its default
    a setting looks the same given or not; ``given`` (the keys given on the command line) tells them
    apart, so ``env.reward=queue`` given is refused for a controller trained on ``pressure``.
    """
    features, reward = LEARNED[controller]
    default = EnvConfig()
    takes_features = (features,) if "env.features" in given else (tuple(default.features), features)
    takes_reward = (reward,) if "env.reward" in given else (default.reward, reward)
    if tuple(env["features"]) not in takes_features or env["reward"] not in takes_reward:
        raise ValueError(f"{controller} trains on features {features} with reward {reward!r}; leave env.features and "
                         f"env.reward out, got {list(env['features'])} and {env['reward']!r}")  # fmt: skip
    given = env["episode_seconds"]
    if given is not None and episode_seconds is not None and given != episode_seconds:
        raise ValueError(f"give the episode length as episode_seconds or env.episode_seconds, not both "
                         f"(got {episode_seconds} and {given})")  # fmt: skip
    changed = {k: env[k] for k in CONTROLLER_ENV_SETTINGS if env[k] != getattr(default, k)}
    return changed, episode_seconds if episode_seconds is not None else given


def train_controller(cfg: DictConfig | Sequence[str], resume: bool | None = None, ship: bool | None = None) -> dict:
    """Train (or resume) a controller; write its checkpoint; return a summary.

    Args:
        cfg: The composed ``train_controller`` config, or overrides of it.
        resume: Continue the run in ``out_dir`` where it stopped (default: the config's).
        ship: Copy the result into the package's checkpoints (default: the config's).
    """
    config, ship_cfg, resume_cfg = training_config(cfg)
    ship = ship_cfg if ship is None else ship
    resume = resume_cfg if resume is None else resume
    if ship and given_by_files(config.scenario):
        raise ValueError("--ship copies a controller into the package for a bundled scenario; a city given by "
                         "files keeps its checkpoint in out_dir (run it with controller.checkpoint=<file>)")
    torch.set_num_threads(1)  # small networks: one thread each lets two runs share 2 cores
    trainer = ControllerTrainer(config)
    try:
        history = trainer.train(resume=resume)
        checkpoint = trainer.controller_checkpoint()
    finally:
        trainer.close()
    out = torch_save_atomic(checkpoint, run_dir(config) / f"{config.controller}__{scenario_label(config.scenario)}.pt")
    finish_run(trainer.logger, out, f"{config.controller}__{scenario_label(config.scenario)}", {"rounds": trainer.round})
    shipped = None
    if ship:
        shipped = torch_save_atomic(checkpoint, shipped_checkpoint(config.controller, scenario_label(config.scenario)))
    return {
        "checkpoint": str(out),
        "shipped": str(shipped) if shipped else None,
        "rounds": trainer.round,
        "train_seconds": trainer.train_seconds,
        "last_round": history[-1] if history else None,
    }
