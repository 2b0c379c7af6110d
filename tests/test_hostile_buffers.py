"""City buffers as hostile input: pickled leaves, truncated or huge memmaps, incomplete episodes
(docs/reliability/buffers.md lists them)."""

from __future__ import annotations

import hashlib
import json
import pathlib

import pytest
import torch

from mdrc_rl import keys
from mdrc_rl.collectors import CityBuffer, load_training_data
from mdrc_rl.collectors.buffers import dummy_episode, episode_settings

T, N = 4, 2


@pytest.fixture
def buffer(tmp_path):
    """A grid2x2 buffer holding one dummy episode."""
    writer = CityBuffer.create(tmp_path / "root", "grid2x2", env={"episode_seconds": 60})
    writer.add_episode(episode_settings("fixed_time", "grid2x2", seed=0), dummy_episode(T, N, 2))
    return CityBuffer.open(writer.path)


def only(buffer: CityBuffer) -> pathlib.Path:
    (name,) = buffer.episodes()
    return buffer.path / name


def digest(folder: pathlib.Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


class Payload:
    """Unpickling it writes a marker file: what a hostile buffer's pickled leaf would run."""

    def __init__(self, marker: pathlib.Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.write_text, (self.marker, "the payload ran"))


def test_a_pickled_leaf_is_refused_and_never_unpickled(buffer, tmp_path):
    from tensordict import TensorDict

    folder, marker = only(buffer), tmp_path / "marker"
    rows = TensorDict.load_memmap(folder).to_tensordict()  # the honest episode, plus a pickled leaf
    rows.set_non_tensor("note", Payload(marker))
    rows.memmap_(prefix=folder, existsok=True)
    assert (folder / "note").is_dir()
    with pytest.raises(ValueError, match=r"meta\.json lists entries \['note'\] beyond the buffer's.*plain tensors"):
        buffer.episode(folder.name)
    with pytest.raises(ValueError, match="is refused"):
        load_training_data(buffer.path)  # what meta-train --sources and finetune data= read
    assert not marker.exists()


def test_a_truncated_memmap_is_refused_and_left_as_it_is(buffer):
    folder = only(buffer)
    state = folder / "state.memmap"
    state.write_bytes(state.read_bytes()[:100])
    before = digest(folder)
    with pytest.raises(ValueError, match=r"state\.memmap holds 100 bytes; expected 768 \(float32, shape \(4, 2, 12, 2\)\)"):
        buffer.episode(folder.name)
    with pytest.raises(ValueError, match=r"state\.memmap holds 100 bytes"):
        buffer.trajectories()
    assert digest(folder) == before and state.stat().st_size == 100  # never re-extended with zeros
    assert not buffer.is_intact(folder.name)


def test_a_meta_json_claiming_a_huge_shape_is_refused(buffer):
    folder = only(buffer)
    meta = json.loads((folder / "meta.json").read_text())
    meta["state"]["shape"] = [2_000_000, 2_000, 12, 2]  # 384 GB of float32
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"entry 'state' is .*expected a plain tensor \{'dtype': 'torch.float32', 'shape': \[4, 2, 12, 2\]\}"):
        buffer.episode(folder.name)
    # The same claim made consistently in episode.json and every meta.json: the file sizes refuse it.
    info = json.loads((folder / "episode.json").read_text())
    info.update(decisions=2_000_000, intersections=2_000)
    (folder / "episode.json").write_text(json.dumps(info))
    for sub in (folder, folder / "next"):
        meta = json.loads((sub / "meta.json").read_text())
        for entry in meta.values():
            if isinstance(entry, dict) and "shape" in entry:
                entry["shape"][:2] = [2_000_000, 2_000]
        meta["shape"] = [2_000_000, 2_000]
        (sub / "meta.json").write_text(json.dumps(meta))
    before = digest(folder)
    with pytest.raises(ValueError, match=r"holds \d+ bytes; expected \d{12}"):
        buffer.episode(folder.name)
    assert digest(folder) == before


def test_reading_never_changes_the_files(buffer):
    folder = only(buffer)
    before = digest(folder)
    rows = buffer.episode(folder.name)
    assert rows.batch_size == (T, N) and torch.equal(rows[keys.BUFFER_STATE], dummy_episode(T, N, 2)[keys.BUFFER_STATE])
    rows[keys.BUFFER_STATE].zero_()  # a private mapping: memory only
    assert digest(folder) == before
    assert not torch.equal(buffer.episode(folder.name)[keys.BUFFER_STATE], rows[keys.BUFFER_STATE])


@pytest.mark.parametrize("damage", ["only_episode_json", "no_next_state", "linked_memmap", "nan_states"])
def test_an_incomplete_published_episode_is_refused_then_replaced_by_its_writer(buffer, damage, tmp_path):
    folder = only(buffer)
    if damage == "only_episode_json":  # what a writer whose tmp folder was removed under it published
        for p in sorted(folder.rglob("*"), reverse=True):
            if p.name != "episode.json":
                p.unlink() if p.is_file() else p.rmdir()
    elif damage == "no_next_state":
        (folder / "next" / "state.memmap").unlink()
    elif damage == "linked_memmap":
        (tmp_path / "elsewhere").write_bytes((folder / "action.memmap").read_bytes())
        (folder / "action.memmap").unlink()
        (folder / "action.memmap").symlink_to(tmp_path / "elsewhere")
    else:
        state = folder / "state.memmap"
        state.write_bytes(torch.full((T * N * 24,), float("nan")).numpy().tobytes())
    message = {"only_episode_json": "missing", "no_next_state": "missing", "linked_memmap": "not a regular file",
               "nan_states": "NaN or infinite"}[damage]  # fmt: skip
    with pytest.raises(ValueError, match=rf"episode '{folder.name}' of the buffer .* is refused: .*{message}"):
        buffer.episode(folder.name)
    assert folder.name in buffer and not buffer.is_intact(folder.name)
    writer = CityBuffer.create(buffer.path.parent, "grid2x2", env={"episode_seconds": 60})
    writer.add_episode(episode_settings("fixed_time", "grid2x2", seed=0), dummy_episode(T, N, 2))
    assert torch.equal(buffer.episode(folder.name)[keys.BUFFER_STATE], dummy_episode(T, N, 2)[keys.BUFFER_STATE])


def test_bad_episode_names_are_refused(buffer):
    for name in ("..", "../root", "/etc", ".tmp-x", 3):
        with pytest.raises(ValueError, match="no episode"):
            buffer.episode(name)
