"""One closed-loop episode: a scenario, a controller, a seed, metrics out."""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch
from tqdm.auto import tqdm

from mdrc_rl import keys
from mdrc_rl.controllers import make_controller, required_features
from mdrc_rl.envs import DEFAULT_FEATURES, TrafficSignalEnv


def episode_features(controller: str, features: Sequence[str] = DEFAULT_FEATURES) -> tuple[str, ...]:
    """The configured features plus whatever the controller reads, in a stable order.

    Examples:
        >>> episode_features("max_pressure")
        ('pressure', 'running', 'raw_pressure')
    """
    out = list(features)
    out += [f for f in required_features(controller) if f not in out]
    return tuple(out)


def run_episode(
    scenario,
    controller: str,
    seed: int = 0,
    *,
    progress: bool = True,
    **env_cfg,
) -> dict:
    """Run one episode of ``controller`` on ``scenario`` and return its metrics.

    The env is opened and closed here (libsumo holds one simulation per process), so
    episodes can run one after another in a process.

    Args:
        scenario: Registry name or built scenario.
        controller: A name from :data:`mdrc_rl.controllers.CONTROLLERS`.
        seed: SUMO seed.
        progress: Show a progress bar over decisions.
        **env_cfg: Keyword arguments of :class:`TrafficSignalEnv`.

    Returns:
        The metrics dict of :mod:`mdrc_rl.envs.metrics` plus ``scenario``, ``controller``,
        ``seed``, ``decisions`` and ``wall_seconds``.
    """
    features = episode_features(controller, env_cfg.pop("features", DEFAULT_FEATURES))
    env = TrafficSignalEnv(scenario, seed=seed, features=features, **env_cfg)
    try:
        policy = make_controller(controller, env)
        n_decisions = int(env.episode_seconds // env.decision_interval)
        start = time.perf_counter()
        td = env.reset()
        name = getattr(env.scenario, "name", str(scenario))
        bar = tqdm(total=n_decisions, desc=f"{name} {controller}", disable=not progress, unit="dec")
        decisions = 0
        with torch.no_grad():
            while True:
                td = env.step(policy(td))
                decisions += 1
                bar.update(1)
                td = td["next"]
                if bool(td.get(keys.DONE).all()):
                    break
        bar.close()
        wall = time.perf_counter() - start
        metrics = env.episode_metrics()
    finally:
        env.close()
    return {
        "scenario": name,
        "controller": controller,
        "seed": seed,
        "decisions": decisions,
        "wall_seconds": wall,
        **metrics,
    }
