"""Atomic writes: the umask's permissions, nothing left behind by a crash, the old file kept."""

from __future__ import annotations

import os
import stat

import pytest
import torch

from mdrc_rl import io


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def write_text(path):
    return io.write_text_atomic(path, "text\n")


def write_json(path):
    return io.write_json_atomic(path, {"a": 1})


def write_torch(path):
    return io.torch_save_atomic({"w": torch.ones(2)}, path)


WRITERS = [write_text, write_json, write_torch]


@pytest.mark.parametrize("write", WRITERS, ids=lambda w: w.__name__)
def test_files_get_the_umask_permissions_not_mkstemps(write, tmp_path, umask_022):
    assert io.current_umask() == 0o022
    path = write(tmp_path / "deep" / "out.bin")
    assert mode(path) == 0o644
    os.umask(0o077)
    assert mode(write(path)) == 0o600  # a replacement follows the umask in force
    assert sorted(p.name for p in path.parent.iterdir()) == ["out.bin"]


def test_the_umask_fallback_agrees_and_restores(monkeypatch, umask_022):
    real_open = open

    def no_proc(file, *args, **kwargs):
        if str(file) == "/proc/self/status":
            raise OSError("no /proc here")
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr("builtins.open", no_proc)
    assert io.current_umask() == 0o022
    assert io.current_umask() == 0o022  # restored after reading


class Unpicklable:
    def __reduce__(self):
        raise RuntimeError("cannot serialize this")


class ExplodingText(str):
    def encode(self, *args, **kwargs):
        raise RuntimeError("cannot encode this")


@pytest.mark.parametrize(
    "crash",
    [
        lambda p: io.torch_save_atomic({"w": torch.ones(3), "bad": Unpicklable()}, p),
        lambda p: io.write_text_atomic(p, ExplodingText("new")),
    ],
    ids=["torch", "text"],
)
def test_a_crash_midway_leaves_the_old_file_and_no_temporary(crash, tmp_path):
    path = tmp_path / "result"
    path.write_bytes(b"old content")
    with pytest.raises(RuntimeError, match="cannot"):
        crash(path)
    assert path.read_bytes() == b"old content"
    assert [p.name for p in tmp_path.iterdir()] == ["result"]


def test_a_failed_replace_leaves_no_temporary(tmp_path, monkeypatch):
    path = io.write_text_atomic(tmp_path / "r.md", "old")

    def refuse(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(OSError, match="disk gone"):
        io.write_text_atomic(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["r.md"]


def test_checkpointing_re_exports_the_same_writer():
    from mdrc_rl.trainers import checkpointing

    assert checkpointing.torch_save_atomic is io.torch_save_atomic
