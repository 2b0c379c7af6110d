"""Clean recorded episodes kept in the result store by their settings: city buffers, one data format.

A recording is keyed by the scenario, the env settings it was recorded with, the
controller and its checkpoint's sha256, and the seeds; it is reused only when all of them
match, and collected otherwise. ``mdrc train-recovery`` trains on these, the recovery
report replays them; all of them read a recording with
:func:`~mdrc_rl.collectors.load_training_data`.

**A recording is a** :class:`~mdrc_rl.collectors.CityBuffer`: a folder artefact of the store
(``<store>/trajectories/<label>--<key>/``: ``buffer.json`` and one episode per seed),
collected by :func:`~mdrc_rl.collectors.collect_city` (the TorchRL collector) into a
temporary folder and renamed into place. Its record keeps the kind ``trajectories`` and the
config it always had, so every record keyed by a recording keeps its key.

**Recordings made before** are trajectory files (``.pt``: states, phases in force, valid
mask) and are still read as they are. Such a file cannot be turned into a buffer from its
bytes alone: it lacks the next state and the action of an episode's last decision (the
observation after the last step was not kept; the action of any other decision is the phase
in force at the next one, but nothing follows the last). :func:`convert_recording` (``scripts/recordings_to_buffers.py``) therefore
collects the recording again from its config and replaces the file only when the new
buffer's states, phases, valid mask, city, controller, seeds and features equal the file's
bit for bit; a recording that does not reproduce is left as it is.

Examples:
    >>> cfg = recording_config("grid2x2", "advanced_max_pressure", [0, 1], episode_seconds=300)
    >>> cfg["kind"], cfg["seeds"], cfg["env"]["episode_seconds"], cfg["env"]["features"]
    ('trajectories', [0, 1], 300.0, ['pressure', 'running'])
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from mdrc_rl.runs.grid import (
    controller_identity,
    resolve_env,
    resolve_scenario,
)
from mdrc_rl.runs.store import ResultStore, read_record
from mdrc_rl.scenarios.load import scenario_label

KIND = "trajectories"
#: The code version of a recording's states: bump it in the change that alters them,
#: so the store computes the records older code made again instead of reusing them (``runs/store.py``).
CODE_VERSION = 1
#: What a converted buffer must equal in the trajectory file it replaces.
_SAME = ("states", "phases", "valid", "scenario", "controller", "seeds", "features")


def recording_config(scenario, controller: str, seeds: Sequence[int], features: Sequence[str] | None = None,
                     episode_seconds: float | None = None, env: Mapping | None = None) -> dict:  # fmt: skip
    """The full config of a recording: what its record is keyed by.

    ``env`` holds env settings (the env group, or some of it; the defaults fill in the rest);
    ``features`` and ``episode_seconds``, when given, replace its own.
    """
    from mdrc_rl.controllers import required_features

    given = {"features": None if features is None else list(features), "episode_seconds": episode_seconds}
    env = resolve_env({**dict(env or {}), **{k: v for k, v in given.items() if v is not None}})
    missing = [f for f in required_features(controller) if f not in env["features"]]
    if missing:
        raise ValueError(f"controller {controller!r} reads {missing}, which features {tuple(env['features'])} lack")
    if not seeds:
        raise ValueError("a recording needs at least one seed")
    return {
        "kind": KIND,
        "scenario": resolve_scenario(scenario),
        "env": env,
        "controller": controller_identity(controller, scenario_label(scenario)),
        "seeds": [int(s) for s in seeds],
    }


def _label(config: Mapping) -> str:
    return f"{scenario_label(config['scenario'])}__{config['controller']['name']}__seeds{'_'.join(map(str, config['seeds']))}"


def recording(store: ResultStore, config: dict, progress: bool = True, collect: bool = True) -> Path:
    """The data of a recording config (a buffer folder, or a trajectory file recorded before), collected when missing.

    Raises:
        ValueError: not in the store and not ``collect``.
    """
    found = store.artefact(KIND, config, CODE_VERSION)
    if found is not None:
        return found
    if not collect:
        raise ValueError(f"the store {store.root} holds no recording {_label(config)}; run without render_only to collect it")
    with tempfile.TemporaryDirectory(dir=_scratch(store), prefix=".tmp-") as scratch:
        buffer = collect_recording(config, scratch, progress)
        states = buffer.trajectories()["states"]
        summary = {"shape": list(states.shape), "max": float(states.max()), "min": float(states.min())}
        return store.put_artefact(KIND, config, lambda tmp: _move_into(buffer.path, tmp), _label(config), summary, folder=True,
                                  code_version=CODE_VERSION)  # fmt: skip


def collect_recording(config: Mapping, root: str | Path, progress: bool = True):
    """Collect a recording config's episodes (one per seed) into a :class:`~mdrc_rl.collectors.CityBuffer` under ``root``."""
    from mdrc_rl.collectors.collect import collect_city

    env = dict(config["env"])
    features = env.pop("features")
    scenario = {k: v for k, v in config["scenario"].items() if k != "files_sha256"}  # unmappable too: the env reads it
    return collect_city(scenario, config["controller"]["name"], config["seeds"], features=features, env=env,
                        root=root, progress=progress)  # fmt: skip


def convert_recording(store: ResultStore, config: dict, progress: bool = True) -> tuple[Path, str]:
    """Replace a recording's trajectory file by a buffer collected again, when it reproduces the file exactly.

    Returns:
        The recording's artefact and what happened: ``"buffer"`` (it was one already),
        ``"converted"``, or ``"kept: <why>"`` (the file stays, still read as it is).

    Raises:
        ValueError: the store holds no recording of ``config`` (or its bytes do not match its record).
    """
    from mdrc_rl.collectors.trajectories import load_trajectories

    found = store.artefact(KIND, config, CODE_VERSION)
    if found is None:
        raise ValueError(f"the store {store.root} holds no intact recording {_label(config)}")
    if found.is_dir():
        return found, "buffer"
    old = load_trajectories(found)
    record = store.record(KIND, config, CODE_VERSION)
    with tempfile.TemporaryDirectory(dir=_scratch(store), prefix=".tmp-") as scratch:
        buffer = collect_recording(config, scratch, progress)
        new = buffer.trajectories()
        differ = [k for k in _SAME if not _equal(old[k], new[k])]
        if differ:
            return found, f"kept: collected again, its {', '.join(differ)} differ from the file's"
        path = store.put_artefact(KIND, config, lambda tmp: _move_into(buffer.path, tmp), record["label"], record["result"],
                                  folder=True, code_version=CODE_VERSION)  # fmt: skip
    return path, "converted"


def recording_configs(store: ResultStore, pattern: str = "*") -> list[dict]:
    """The config of every recording of ``store`` whose record's file name matches ``<pattern>.json``, by name.

    Found by their kind (the records under ``<store>/trajectories/`` whose config is a
    recording's), so a rekeyed or relabelled store is read the same way.
    """
    out = []
    for record in sorted((store.root / KIND).glob(f"{pattern}.json")):
        data = read_record(record, KIND)  # an invalid record is reported, and is no recording anyone can use
        if data is not None and data["config"].get("kind") == KIND:
            out.append(data["config"])
    return out


def stored_recordings(store: ResultStore, pattern: str = "*") -> list[Path]:
    """The intact artefacts (buffer folders or trajectory files) of :func:`recording_configs`, in that order."""
    return [p for p in (store.artefact(KIND, config, CODE_VERSION) for config in recording_configs(store, pattern)) if p is not None]


def _equal(a, b) -> bool:
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    return a == b


def _scratch(store: ResultStore) -> Path:
    """A folder on the store's file system (so the collected buffer moves by rename)."""
    path = store.root / KIND
    path.mkdir(parents=True, exist_ok=True)
    return path


def _move_into(source: Path, target: Path) -> None:
    for item in sorted(source.iterdir()):
        os.rename(item, target / item.name)
    shutil.rmtree(source)
