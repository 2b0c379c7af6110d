"""City buffers as hostile input, and their writers: pickled leaves, truncated or huge memmaps, incomplete
episodes, a second writer, a worker whose parent was killed (docs/reliability/buffers.md lists them)."""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import torch

from mdrc_rl import keys
from mdrc_rl.collectors import CityBuffer, load_training_data
from mdrc_rl.collectors.buffers import dummy_episode, episode_settings

T, N = 4, 2


@pytest.fixture
def buffer(tmp_path):
    """A grid2x2 buffer holding one dummy episode, its writer lock released."""
    with CityBuffer.create(tmp_path / "root", "grid2x2", env={"episode_seconds": 60}) as writer:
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
    with CityBuffer.create(buffer.path.parent, "grid2x2", env={"episode_seconds": 60}) as writer:
        writer.add_episode(episode_settings("fixed_time", "grid2x2", seed=0), dummy_episode(T, N, 2))
    assert torch.equal(buffer.episode(folder.name)[keys.BUFFER_STATE], dummy_episode(T, N, 2)[keys.BUFFER_STATE])


def test_bad_episode_names_are_refused(buffer):
    for name in ("..", "../root", "/etc", ".tmp-x", 3):
        with pytest.raises(ValueError, match="no episode"):
            buffer.episode(name)


def test_a_second_writer_is_refused_while_the_first_holds_the_lock(buffer):
    first = CityBuffer.create(buffer.path.parent, "grid2x2", env={"episode_seconds": 60})
    live = buffer.path / f".tmp-{'x' * 8}-{os.getpid()}"  # the first writer's episode being written
    live.mkdir()
    with pytest.raises(ValueError, match=rf"has a live writer \(pid {os.getpid()}; lock file .*\.writer\.lock\)"):
        CityBuffer.create(buffer.path.parent, "grid2x2", env={"episode_seconds": 60})
    assert live.is_dir()  # the refused writer removed nothing
    with pytest.raises(ValueError, match="not open for writing"):
        buffer.add_episode(episode_settings("fixed_time", "grid2x2", seed=1), dummy_episode(T, N, 2))
    first.close()
    assert not (buffer.path / ".writer.lock").exists()  # a released buffer's folder is as it was
    with CityBuffer.create(buffer.path.parent, "grid2x2", env={"episode_seconds": 60}) as second:
        assert not live.exists()  # the lock holder removes what a dead writer left
        second.add_episode(episode_settings("fixed_time", "grid2x2", seed=1), dummy_episode(T, N, 2))
    assert len(buffer.episodes()) == 2


def test_an_episode_whose_folder_is_removed_while_written_is_not_published(buffer, monkeypatch):
    import shutil

    import mdrc_rl.collectors.buffers as buffers

    write = buffers.write_json_atomic

    def removed_then_written(path, data):  # the forced interleaving: the folder goes, episode.json comes
        shutil.rmtree(path.parent)
        return write(path, data)

    with CityBuffer.create(buffer.path.parent, "grid2x2", env={"episode_seconds": 60}) as writer:
        monkeypatch.setattr(buffers, "write_json_atomic", removed_then_written)
        with pytest.raises(ValueError, match=r"meta\.json is missing .*incomplete"):
            writer.add_episode(episode_settings("fixed_time", "grid2x2", seed=1), dummy_episode(T, N, 2))
    assert len(buffer.episodes()) == 1 and not list(buffer.path.glob(".tmp-*"))


ORPHAN = """
import importlib, os, sys, time
from pathlib import Path
collect = importlib.import_module("mdrc_rl.collectors.collect")  # the module (the package exports a function of that name)

def task(kwargs):  # stands for a city's collection: it would write episodes for minutes
    Path(sys.argv[2]).write_text(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    collect._collect_task = task
    collect.collect(["grid2x2"], "fixed_time", [0], root=sys.argv[1], workers=1, episode_seconds=60, progress=False)
"""


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has exited
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc; the parent-death signal is Linux's")
def test_a_killed_collectors_worker_exits(tmp_path):
    script, pidfile = tmp_path / "orphan.py", tmp_path / "worker.pid"
    script.write_text(textwrap.dedent(ORPHAN))
    parent = subprocess.Popen([sys.executable, script, tmp_path / "root", pidfile], stderr=subprocess.PIPE)
    worker = None
    try:
        deadline = time.monotonic() + 120
        while not pidfile.exists() or not pidfile.read_text():
            assert parent.poll() is None and time.monotonic() < deadline, parent.stderr.read().decode()[-2000:]
            time.sleep(0.2)
        worker = int(pidfile.read_text())
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not alive(worker), "the worker outlived its killed parent"
    finally:
        parent.kill()
        parent.wait(10)
        if worker is not None and alive(worker):
            os.kill(worker, signal.SIGKILL)


def test_an_orphaned_worker_exits_before_its_next_episode(monkeypatch):
    collect = importlib.import_module("mdrc_rl.collectors.collect")

    exits = []
    monkeypatch.setattr(collect.os, "_exit", exits.append)
    monkeypatch.setattr(collect, "_PARENT_PID", os.getppid())
    collect._exit_if_orphaned()
    assert exits == []
    monkeypatch.setattr(collect, "_PARENT_PID", os.getppid() + 1)  # the parent is gone: init or a reaper adopted us
    collect._exit_if_orphaned()
    assert exits == [1]
