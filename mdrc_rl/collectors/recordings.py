"""Clean recorded episodes (trajectory files) kept in the result store by their settings.

A recording is keyed by the scenario, the env settings it was recorded with, the
controller and its checkpoint's sha256, and the seeds; it is reused only when all of them
match, and collected otherwise. ``mdrc train-recovery`` trains on these, the recovery
report replays them.

Examples:
    >>> cfg = recording_config("grid2x2", "advanced_max_pressure", [0, 1], episode_seconds=300)
    >>> cfg["kind"], cfg["seeds"], cfg["env"]["episode_seconds"], cfg["env"]["features"]
    ('trajectories', [0, 1], 300.0, ['pressure', 'running'])
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from mdrc_rl.runs.grid import (
    controller_identity,
    resolve_env,
    resolve_scenario,
    scenario_spec,
)
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.scenarios.load import scenario_label

KIND = "trajectories"


def recording_config(scenario, controller: str, seeds: Sequence[int], features: Sequence[str] = ("pressure", "running"),
                     episode_seconds: float | None = None) -> dict:  # fmt: skip
    """The full config of a recording: what its record is keyed by."""
    from mdrc_rl.controllers import required_features

    missing = [f for f in required_features(controller) if f not in features]
    if missing:
        raise ValueError(f"controller {controller!r} reads {missing}, which features {tuple(features)} lack")
    if not seeds:
        raise ValueError("a recording needs at least one seed")
    env = resolve_env({"features": list(features), "episode_seconds": episode_seconds})
    return {
        "kind": KIND,
        "scenario": resolve_scenario(scenario),
        "env": env,
        "controller": controller_identity(controller, scenario_label(scenario)),
        "seeds": [int(s) for s in seeds],
    }


def recording(store: ResultStore, config: dict, progress: bool = True, collect: bool = True) -> Path:
    """The trajectory file of a recording config, collected (and stored) when missing (``ValueError`` instead when not ``collect``)."""
    from mdrc_rl.collectors import collect_trajectories, save_trajectories

    found = store.artefact(KIND, config)
    if found is not None:
        return found
    label = f"{scenario_label(config['scenario'])}__{config['controller']['name']}__seeds{'_'.join(map(str, config['seeds']))}"
    if not collect:
        raise ValueError(f"the store {store.root} holds no recording {label}; run without render_only to collect it")
    env = config["env"]
    data = collect_trajectories(scenario_spec(config["scenario"]), config["controller"]["name"], config["seeds"],
                                features=env["features"], episode_seconds=env["episode_seconds"], progress=progress)  # fmt: skip
    summary = {"shape": list(data["states"].shape), "max": float(data["states"].max()), "min": float(data["states"].min())}
    return store.put_artefact(KIND, config, lambda p: save_trajectories(data, p), label, summary)
