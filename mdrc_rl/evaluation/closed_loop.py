"""One closed-loop episode: a scenario, a controller, a seed, metrics out."""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch
from torchrl.envs import Compose, TransformedEnv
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
    attack=None,
    progress: bool = True,
    **env_cfg,
) -> dict:
    """Run one episode of ``controller`` on ``scenario`` and return its metrics.

    The env is opened and closed here (libsumo holds one simulation per process), so
    episodes can run one after another in a process.

    Args:
        scenario: Registry name or built scenario.
        controller: A name from :data:`mdrc_rl.controllers.CONTROLLERS`.
        seed: SUMO seed; the attack's draws are seeded with it too.
        attack: An attack config (see :func:`mdrc_rl.transforms.make_attack`) put between
            the sensors and the controller; policy-aware attacks query the controller.
        progress: Show a progress bar over decisions.
        **env_cfg: Keyword arguments of :class:`TrafficSignalEnv`.

    Returns:
        The metrics dict of :mod:`mdrc_rl.envs.metrics` plus ``scenario``, ``controller``,
        ``attack`` (its label), ``seed``, ``decisions``, ``wall_seconds`` and, under an
        attack, ``attack_seconds_per_decision``.
    """
    from mdrc_rl.transforms import attack_label, make_attack

    label = attack_label(attack)
    features = episode_features(controller, env_cfg.pop("features", DEFAULT_FEATURES))
    base_env = TrafficSignalEnv(scenario, seed=seed, features=features, **env_cfg)
    env = base_env
    try:
        policy = make_controller(controller, base_env)
        transform = make_attack(attack, policy=policy, seed=seed)
        timer = None
        if transform is not None:
            timer = _TimedTransform(transform)
            env = TransformedEnv(base_env, timer)
        n_decisions = int(base_env.episode_seconds // base_env.decision_interval)
        start = time.perf_counter()
        td = env.reset()
        name = getattr(base_env.scenario, "name", str(scenario))
        desc = f"{name} {controller}" + ("" if label == "none" else f" {label}")
        bar = tqdm(total=n_decisions, desc=desc, disable=not progress, unit="dec")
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
        metrics = base_env.episode_metrics()
    finally:
        env.close()
    out = {
        "scenario": name,
        "controller": controller,
        "attack": label,
        "seed": seed,
        "decisions": decisions,
        "wall_seconds": wall,
        **metrics,
    }
    if timer is not None:
        out["attack_seconds_per_decision"] = timer.seconds / max(timer.calls, 1)
    return out


class _TimedTransform(Compose):
    """Wraps a transform and sums the time spent in it on reset and step."""

    def __init__(self, transform) -> None:
        super().__init__(transform)
        self.seconds, self.calls = 0.0, 0

    def _step(self, tensordict, next_tensordict):
        start = time.perf_counter()
        out = super()._step(tensordict, next_tensordict)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out

    def _reset(self, tensordict, tensordict_reset):
        start = time.perf_counter()
        out = super()._reset(tensordict, tensordict_reset)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out
