"""Recordings are city buffers; a recording made before (a trajectory file) becomes one only when it reproduces."""

from __future__ import annotations

import pytest
import torch

from mdrc_rl.collectors import collect_trajectories, load_training_data, save_trajectories
from mdrc_rl.collectors.recordings import (
    KIND,
    convert_recording,
    recording,
    recording_config,
    stored_recordings,
)
from mdrc_rl.runs.store import ResultStore

pytestmark = pytest.mark.sumo
SEEDS = [0, 1]


def legacy(store: ResultStore, config: dict, data: dict):
    """A recording as it was stored before recordings were buffers: a trajectory file."""
    summary = {"shape": list(data["states"].shape), "max": float(data["states"].max()), "min": float(data["states"].min())}
    return store.put_artefact(KIND, config, lambda p: save_trajectories(data, p), "grid2x2__legacy", summary)


def same(a: dict, b: dict) -> bool:
    tensors = all(a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in ("states", "phases", "valid"))
    return tensors and all(a[k] == b[k] for k in ("scenario", "controller", "seeds", "features"))


def test_a_recording_is_a_buffer_and_an_old_file_is_converted_only_when_it_reproduces(grid2x2, tmp_path, monkeypatch):
    import importlib

    config = recording_config("grid2x2", "advanced_max_pressure", SEEDS, episode_seconds=90)
    data = collect_trajectories("grid2x2", "advanced_max_pressure", SEEDS, episode_seconds=90, progress=False)

    # New recordings are written as buffers, with what the trajectory collector recorded.
    new = recording(ResultStore(tmp_path / "new"), config, progress=False)
    assert new.is_dir() and same(load_training_data(new), data)

    store = ResultStore(tmp_path / "store")
    old = legacy(store, config, data)
    record = store.record(KIND, config)
    assert stored_recordings(store) == [old]
    path, what = convert_recording(store, config, progress=False)
    assert what == "converted" and path.is_dir() and not old.exists() and stored_recordings(store) == [path]
    after = store.record(KIND, config)
    assert (after["key"], after["config"], after["result"], after["label"]) == (record["key"], record["config"],
                                                                                record["result"], record["label"])  # fmt: skip
    assert same(load_training_data(path), data)

    # Idempotent, and read without collecting anything.
    collect = importlib.import_module("mdrc_rl.collectors.collect")
    monkeypatch.setattr(collect, "collect_city", lambda *a, **k: pytest.fail("collected again"))
    assert convert_recording(store, config) == (path, "buffer")
    assert recording(store, config) == path
    monkeypatch.undo()

    # A file the simulation does not reproduce stays as it is.
    other = ResultStore(tmp_path / "other")
    kept = legacy(other, config, {**data, "states": data["states"] + 1.0})
    path, what = convert_recording(other, config, progress=False)
    assert path == kept and kept.is_file() and what == "kept: collected again, its states differ from the file's"
    assert not [p for p in (tmp_path / "other" / KIND).iterdir() if p.is_dir()]  # no scratch left behind
