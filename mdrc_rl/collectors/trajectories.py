"""Clean sensor trajectories of one city under a controller, on disk.

A trajectory file holds, for E episodes of T decisions in a city of N intersections:
``states`` (E, T, N, 12, F) clean observations, ``phases`` (E, T, N, 8) the phase in force
at each observation (the previous action), ``valid`` (N, 12), and the feature names,
scenario, controller and seeds. It is written atomically and read with
``weights_only=True``. One city per process (libsumo), one file per city.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tqdm.auto import tqdm

from mdrc_rl import keys
from mdrc_rl.envs import DEFAULT_FEATURES
from mdrc_rl.io import load_plain, torch_save_atomic

FORMAT = "mdrc_rl.trajectories"


def collect_trajectories(
    scenario,
    controller: str = "advanced_max_pressure",
    seeds: Sequence[int] = (0,),
    features: Sequence[str] = DEFAULT_FEATURES,
    episode_seconds: float | None = None,
    progress: bool = True,
) -> dict:
    """Run ``controller`` on ``scenario`` for one episode per seed and keep the clean states.

    ``scenario`` is anything :func:`mdrc_rl.scenarios.load_scenario` takes; the data records
    its short name (a city given by files: its file's stem).
    """
    from mdrc_rl.controllers import make_controller, required_features
    from mdrc_rl.envs import TrafficSignalEnv

    missing = [f for f in required_features(controller) if f not in features]
    if missing:
        raise ValueError(f"controller {controller!r} reads {missing}, which features {tuple(features)} lack")
    states, phases, valid = [], [], None
    for seed in seeds:
        env = TrafficSignalEnv(scenario, seed=int(seed), features=tuple(features), episode_seconds=episode_seconds)
        try:
            policy = make_controller(controller, env)
            n = int(env.episode_seconds // env.decision_interval)
            td, obs, ph = env.reset(), [], []
            with torch.no_grad():
                for _ in tqdm(range(n), desc=f"collect {env.scenario.name} seed {seed}", disable=not progress, unit="dec"):
                    obs.append(td.get(keys.OBSERVATION))
                    ph.append(td.get(keys.PHASE))
                    td = env.step(policy(td))["next"]
            states.append(torch.stack(obs))
            phases.append(torch.stack(ph))
            valid = env.valid.clone()
        finally:
            env.close()
    return {
        "format": FORMAT,
        "scenario": env.scenario.name,
        "controller": controller,
        "seeds": [int(s) for s in seeds],
        "features": list(features),
        "states": torch.stack(states),
        "phases": torch.stack(phases),
        "valid": valid,
    }


def save_trajectories(data: dict, path: str | Path) -> Path:
    """Write a trajectory file atomically."""
    return torch_save_atomic(data, path)


def load_trajectories(path: str | Path) -> dict:
    """Read and check a trajectory file.

    Raises:
        ValueError: missing, corrupt, not plain data, wrong format, or NaN / inconsistent shapes.
    """
    data = load_plain(path, FORMAT, "trajectory file")
    states, phases, valid = data["states"], data["phases"], data["valid"]
    e, t, n = states.shape[:3]
    if states.shape[3:] != (12, len(data["features"])) or phases.shape[:3] != (e, t, n) or valid.shape != (n, 12):
        raise ValueError(
            f"{path}: inconsistent shapes states {tuple(states.shape)}, phases {tuple(phases.shape)}, "
            f"valid {tuple(valid.shape)} for features {data['features']}"
        )
    if not torch.isfinite(states).all():
        raise ValueError(f"{path}: states contain NaN or infinite values")
    return data
