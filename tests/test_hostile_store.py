"""The result store refuses what it should not reuse: invalid records, records of other code, stale file hashes.

Every committed record must still be valid (so the reports render from them as before).
"""

from __future__ import annotations

import json
import os
import re
import warnings
from pathlib import Path

import pytest

from mdrc_rl.runs import grid
from mdrc_rl.runs.records import SCHEMAS, example_result, record_problems
from mdrc_rl.runs.store import RecordWarning, ResultStore, config_key, file_sha256, read_record

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = (ROOT / "docs/results/store", ROOT / "docs/results/models")
CFG = {"scenario": "grid2x2", "seed": 0}


def test_every_committed_record_is_valid():
    """All 4,466 records of the committed stores pass their kind's schema, with no warning."""
    files = sorted(p for root in COMMITTED for p in root.glob("*/*.json"))
    kinds = {p.parent.name for p in files}
    assert len(files) >= 4466 and kinds == {"episode", "fidelity", "trajectories", "recovery_model"} <= set(SCHEMAS)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RecordWarning)
        bad = [p for p in files if read_record(p, p.parent.name) is None]
    assert bad == []


def _stored(tmp_path) -> tuple[ResultStore, Path]:
    store = ResultStore(tmp_path)
    store.put("episode", CFG, example_result("episode"), label="grid2x2__x")
    return store, next((tmp_path / "episode").glob("*.json"))


def _edit(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


HOSTILE_RECORDS = {
    "negative att": (lambda d: d["result"].update(att=-1.0), "result.att is -1.0: expected a finite number >= 0"),
    "NaN att": (lambda d: d["result"].update(att=float("nan")), "result.att is nan"),
    "'NaN' string att": (lambda d: d["result"].update(att="NaN"), "result.att is 'NaN'"),
    "infinite att": (lambda d: d["result"].update(att=float("inf")), "result.att is inf"),
    "no result": (lambda d: d.pop("result"), "result is missing"),
    "string result": (lambda d: d.update(result="101.5"), "result is a str: expected a mapping"),
    "missing metric": (lambda d: d["result"].pop("throughput"), "result.throughput is missing"),
    "fractional count": (lambda d: d["result"].update(teleports=1.5), "result.teleports is 1.5: expected an integer"),
    "boolean seed": (lambda d: d["result"].update(seed=True), "result.seed is True"),
    "share above 1": (lambda d: d["result"].update(denoised_share=2.0), "expected a share in"),
    "negative class att": (lambda d: d["result"]["per_class"]["regular"].update(att=-3.0), "class 'regular' att is -3.0"),
    "NaN psnr": (lambda d: d["result"].update(observed_psnr=float("nan")), "result.observed_psnr is nan"),
    "no config": (lambda d: d.pop("config"), "config is missing"),
    "other format": (lambda d: d.update(format="pickle"), "format is 'pickle'"),
    "future format": (lambda d: d.update(format_version=2), "format_version is 2"),
    "bad code version": (lambda d: d.update(code_version="1"), "code_version is '1'"),
    "NaN in config": (lambda d: d["config"].update(x=float("nan")), "unreadable"),
}


@pytest.mark.parametrize("case", list(HOSTILE_RECORDS))
def test_an_invalid_record_is_reported_by_path_and_computed_again(tmp_path, case):
    change, why = HOSTILE_RECORDS[case]
    store, path = _stored(tmp_path)
    _edit(path, change)
    with pytest.warns(RecordWarning, match=rf"{path.name}: invalid episode record, not reused .*{re.escape(why)}"):
        assert store.get("episode", CFG) is None
    with pytest.warns(RecordWarning):
        again = store.get_or_compute("episode", CFG, lambda: example_result("episode", att=7.0), label="grid2x2__x")
    assert again["att"] == 7.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", RecordWarning)
        assert store.get("episode", CFG)["att"] == 7.0  # replaced by a valid record


BAD_FILES = {
    "truncated JSON": b'{"format": "mdrc_rl.record", "res',
    "not UTF-8": b"\xff\xfe\x00garbage",
    "a JSON list": b"[1, 2, 3]",
    "a JSON string": b'"record"',
    "deeply nested": b"[" * 200_000 + b"]" * 200_000,
    "empty": b"",
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_an_unreadable_record_file_never_crashes(tmp_path, case):
    store, path = _stored(tmp_path)
    path.write_bytes(BAD_FILES[case])
    with pytest.warns(RecordWarning, match=f"{path.name}: invalid episode record"):
        assert store.get("episode", CFG) is None and store.record("episode", CFG) is None


def test_an_oversized_record_is_not_read(tmp_path, monkeypatch):
    import mdrc_rl.runs.store as store_module

    store, path = _stored(tmp_path)
    monkeypatch.setattr(store_module, "MAX_RECORD_BYTES", 100)
    with pytest.warns(RecordWarning, match="the file is over 100 bytes"):
        assert store.get("episode", CFG) is None


def test_a_record_whose_key_is_not_its_config_is_refused(tmp_path):
    store, path = _stored(tmp_path)
    _edit(path, lambda d: d.update(key="f" * 64))
    with pytest.warns(RecordWarning, match="is not the key of its config"):
        assert store.get("episode", CFG) is None


def test_an_undefined_mean_may_be_nan_only_when_its_count_is_zero():
    """``att`` is NaN in an episode that planned no vehicle: that record is right, and reused."""
    empty = example_result("episode", att=float("nan"), vehicles_planned=0, per_class={"regular": {"att": float("nan"), "n": 0,
                                                                                                   "awt": float("nan")}})  # fmt: skip
    record = {"format": "mdrc_rl.record", "format_version": 1, "key": "0" * 64, "config": {}, "result": empty}
    assert record_problems("episode", record) == []
    assert record_problems("episode", {**record, "result": {**empty, "vehicles_planned": 3}})[0].startswith("result.att is nan")


def test_put_refuses_a_result_that_could_never_be_reused(tmp_path):
    store = ResultStore(tmp_path)
    with pytest.raises(ValueError, match=r"refusing to store an invalid episode record 'x': result.att is -1.0"):
        store.put("episode", CFG, example_result("episode", att=-1.0), label="x")
    with pytest.raises(ValueError, match="result.train_seconds is nan"):
        store.put_artefact("recovery_model", CFG, lambda p: p.write_bytes(b"m"), "m", {"train_seconds": float("nan")})
    assert not (tmp_path / "episode").exists()


def test_a_record_of_another_code_version_is_reported_and_computed_again(tmp_path):
    store, path = _stored(tmp_path)
    assert "code_version" in json.loads(path.read_text())
    _edit(path, lambda d: d.pop("code_version"))  # a record made before code versions: version 1
    assert store.get("episode", CFG, code_version=1) is not None
    with pytest.warns(RecordWarning, match=rf"{path.name}: made by episode code version 1, this code is version 2: not reused"):
        assert store.get("episode", CFG, code_version=2) is None
    with pytest.warns(RecordWarning):
        store.get_or_compute("episode", CFG, lambda: example_result("episode", att=9.0), "grid2x2__x", code_version=2)
    record = json.loads(next((tmp_path / "episode").glob("*.json")).read_text())
    assert record["code_version"] == 2 and record["result"]["att"] == 9.0
    assert store.get("episode", CFG, code_version=2)["att"] == 9.0
    with pytest.warns(RecordWarning, match="made by episode code version 2, this code is version 1"):
        assert store.get("episode", CFG) is None  # older code does not take a newer record either


def test_run_grid_recomputes_records_of_older_episode_code(tmp_path, monkeypatch):
    """Bumping ``runs.grid.CODE_VERSION`` (the change that alters results) reruns the episodes of older code."""
    runs = []
    monkeypatch.setattr(grid, "run_config", lambda cfg, progress=False: runs.append(cfg) or example_result("episode"))
    store = ResultStore(tmp_path)
    args = (store, ["grid2x2"], ["fixed_time"], [0])
    grid.run_grid(*args, progress=False)
    grid.run_grid(*args, progress=False)
    assert len(runs) == 1
    monkeypatch.setattr(grid, "CODE_VERSION", grid.CODE_VERSION + 1)
    with pytest.warns(RecordWarning, match="made by episode code version 1, this code is version 2"):
        grid.run_grid(*args, progress=False)
    assert len(runs) == 2
    grid.run_grid(*args, progress=False)
    assert len(runs) == 2


def test_the_store_says_which_commits_made_the_records_it_served(tmp_path):
    store, path = _stored(tmp_path)
    _edit(path, lambda d: d.update(git_commit="abc123+dirty"))
    other = {**CFG, "seed": 1}
    store.put("episode", other, example_result("episode"))
    _edit(store._find("episode", other), lambda d: d.update(git_commit=None))
    store.get("episode", CFG), store.get("episode", other), store.get("episode", CFG)
    assert store.commits() == {"episode": {"abc123+dirty": 1, None: 1}}


def test_file_sha256_sees_a_file_rewritten_with_its_old_mtime(tmp_path):
    """A model overwritten in place, its mtime put back, is hashed again (the cache keys on ctime and inode too)."""
    path = tmp_path / "model.pt"
    path.write_bytes(b"old weights")
    before, stat = file_sha256(path), path.stat()
    with open(path, "r+b") as fh:  # the same inode, the same size
        fh.write(b"new")
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert path.stat().st_mtime_ns == stat.st_mtime_ns and path.stat().st_size == stat.st_size
    assert file_sha256(path) != before and file_sha256(path) == file_sha256(str(path))
    replaced = tmp_path / "other.pt"  # another file moved over it, mtime restored
    replaced.write_bytes(b"old weights")
    os.replace(replaced, path)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert file_sha256(path) == before


def test_a_model_rewritten_with_its_old_mtime_gets_another_key(tmp_path):
    from test_store import small_checkpoint

    model = small_checkpoint(tmp_path / "m.pt", seed=0)
    defense = {"name": "mdrc", "model": str(model)}
    first, stat = config_key(grid.episode_config("grid2x2", "fixed_time", 0, defense=defense)), model.stat()
    small_checkpoint(model, seed=1)
    os.utime(model, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert config_key(grid.episode_config("grid2x2", "fixed_time", 0, defense=defense)) != first


def test_store_provenance_lists_code_versions_commits_and_invalid_records(tmp_path, capsys):
    from repo_scripts import load_script

    script = load_script("store_provenance")
    store, path = _stored(tmp_path)
    _edit(path, lambda d: d.update(git_commit="abc123"))
    store.put("episode", {"seed": 5}, example_result("episode"), code_version=2)
    _edit(store._find("episode", {"seed": 5}), lambda d: d.update(git_commit=None))
    (tmp_path / "episode" / "junk--0123456789abcdef.json").write_text("[]")
    with pytest.warns(RecordWarning, match="junk--0123456789abcdef.json: invalid episode record"):
        assert script.main([str(tmp_path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"{tmp_path}/episode: 3 records, 1 invalid"
    assert sorted(out[1:]) == ["       1  code version 1  commit abc123", "       1  code version 2  commit unknown"]
