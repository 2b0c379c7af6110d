"""The result store: a record is reused only under exactly the config that made it."""

from __future__ import annotations

import json

import pytest

from mdrc_rl.runs import grid
from mdrc_rl.runs.grid import episode_config, run_grid
from mdrc_rl.runs.records import example_result
from mdrc_rl.runs.store import ResultStore, canonical, config_key

SHORT = {"episode_seconds": 30}

EPISODE = example_result("episode")
TRAJECTORIES = example_result("trajectories")


@pytest.fixture
def counted(monkeypatch):
    """Counts the episodes that really run (they still run)."""
    calls = []
    real = grid.run_config

    def run(cfg, progress=False):
        calls.append(cfg)
        return real(cfg, progress)

    monkeypatch.setattr(grid, "run_config", run)
    return calls


def small_checkpoint(path, seed):
    import torch

    from mdrc_rl.diffusion import ConditionalDenoiser
    from mdrc_rl.diffusion.checkpoint import save_recovery
    from mdrc_rl.diffusion.recovery import DiffusionRecovery

    torch.manual_seed(seed)
    den = ConditionalDenoiser(embed_dim=8, hidden_dim=16, attention_dim=8, heads=2)
    return save_recovery(DiffusionRecovery(den, ("pressure", "running"), diffusion_steps=20), path)


def test_canonical_form_and_key_ignore_order_not_values():
    a = {"attack": {"name": "gaussian", "scale": 3.5}, "seed": 0}
    b = {"seed": 0, "attack": {"scale": 3.5, "name": "gaussian"}}
    assert canonical(a) == canonical(b) and config_key(a) == config_key(b)
    assert config_key(a) != config_key({**a, "attack": {"name": "gaussian", "scale": 3.504}})
    with pytest.raises(ValueError, match="finite"):
        canonical({"x": float("nan")})
    with pytest.raises(TypeError, match="plain values"):
        canonical({"x": object()})


def test_record_holds_config_version_commit_and_is_refused_if_edited(tmp_path):
    store = ResultStore(tmp_path)
    cfg = {"scenario": "grid2x2", "seed": 1}
    record = store.put("episode", cfg, EPISODE, label="x")
    assert record["config"] == cfg and record["mdrc_rl_version"] and "git_commit" in record
    path = next((tmp_path / "episode").iterdir())
    assert path.name.startswith("x--") and store.get("episode", cfg) == EPISODE
    # A record whose stored config is not the requested one is never reused.
    data = json.loads(path.read_text())
    data["config"]["seed"] = 2
    path.write_text(json.dumps(data))
    assert store.get("episode", cfg) is None
    path.write_text("{ truncated")
    assert store.get("episode", cfg) is None


def test_artefact_is_refused_when_its_bytes_change(tmp_path):
    store = ResultStore(tmp_path)
    cfg = {"kind": "trajectories", "seeds": [0]}
    path = store.put_artefact("trajectories", cfg, lambda p: p.write_bytes(b"abc") and p, label="t",
                              summary=example_result("trajectories"))  # fmt: skip
    assert store.artefact("trajectories", cfg) == path
    path.write_bytes(b"abd")
    assert store.artefact("trajectories", cfg) is None


def test_labels_do_not_key_results():
    a = episode_config("grid2x2", "fixed_time", 0, attack={"name": "gaussian", "scale": 3.5})
    b = episode_config("grid2x2", "fixed_time", 0, attack={"name": "gaussian", "scale": 3.504})
    assert grid.episode_label(a) != grid.episode_label(b) and config_key(a) != config_key(b)
    # Defaults are filled in: a partial and a full config of the same run are one record.
    full = episode_config("grid2x2", "fixed_time", 0, attack={"name": "mad", "scale": 4.0, "queries": 32, "rounds": 4})
    assert config_key(full) == config_key(episode_config("grid2x2", "fixed_time", 0, attack={"name": "mad", "scale": 4.0}))


@pytest.mark.sumo
def test_every_kind_of_setting_change_recomputes(tmp_path, counted):
    """Attack scale (third decimal), an MDRC option, the checkpoint's content, an env setting."""
    store = ResultStore(tmp_path / "store")
    model = small_checkpoint(tmp_path / "m.pt", seed=0)
    base = dict(scenarios=["grid2x2"], controllers=["advanced_max_pressure"], seeds=[0], progress=False)
    attack = {"name": "gaussian", "scale": 3.5}
    mdrc = {"name": "mdrc", "model": str(model), "noise_std": 3.5}

    run_grid(store, attacks=[attack], defenses=[mdrc], env=SHORT, **base)
    assert len(counted) == 1
    run_grid(store, attacks=[attack], defenses=[mdrc], env=SHORT, **base)
    assert len(counted) == 1  # same settings: reused
    run_grid(store, attacks=[{**attack, "scale": 3.504}], defenses=[mdrc], env=SHORT, **base)
    assert len(counted) == 2  # attack scale in the third decimal
    run_grid(store, attacks=[attack], defenses=[{**mdrc, "steps": 3}], env=SHORT, **base)
    assert len(counted) == 3  # an MDRC option
    small_checkpoint(model, seed=1)  # same path, other weights
    run_grid(store, attacks=[attack], defenses=[mdrc], env=SHORT, **base)
    assert len(counted) == 4  # another checkpoint file content
    run_grid(store, attacks=[attack], defenses=[mdrc], env={**SHORT, "time_to_teleport": 120}, **base)
    assert len(counted) == 5  # an env setting
    results = run_grid(store, attacks=[attack], defenses=[mdrc], env={**SHORT, "time_to_teleport": 120}, **base)
    assert len(counted) == 5 and results[0]["config"]["env"]["time_to_teleport"] == 120.0
    assert len(list((tmp_path / "store" / "episode").glob("*.json"))) == 5


@pytest.mark.sumo
def test_run_false_reads_only(tmp_path, counted):
    store = ResultStore(tmp_path)
    assert run_grid(store, ["grid2x2"], ["fixed_time"], [0], env=SHORT, progress=False, run=False) == []
    assert not counted


def _git(*args, cwd):
    import subprocess

    return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=cwd, check=True,
                          capture_output=True, text=True).stdout.strip()  # fmt: skip


@pytest.fixture
def checkout(tmp_path):
    """A git checkout holding a package file and a results page, one commit."""
    repo = tmp_path / "repo"
    (repo / "pkg").mkdir(parents=True)
    (repo / "docs" / "results").mkdir(parents=True)
    (repo / "pkg" / "store.py").write_text("x = 1\n")
    (repo / "docs" / "results" / "page.md").write_text("a\n")
    _git("init", "-q", cwd=repo)
    _git("add", ".", cwd=repo)
    _git("commit", "-q", "-m", "one", cwd=repo)
    return repo


def test_git_commit_from_anywhere_and_dirty_only_for_changed_tracked_code(checkout, tmp_path, monkeypatch):
    from mdrc_rl.runs.store import git_commit

    head = _git("rev-parse", "HEAD", cwd=checkout)
    monkeypatch.chdir(tmp_path)  # the current folder is no checkout
    monkeypatch.setenv("GIT_DIR", str(tmp_path / "elsewhere"))  # nor does a stray setting mislead it
    assert git_commit(checkout / "pkg" / "store.py") == head
    (checkout / "new.py").write_text("untracked\n")
    (checkout / "docs" / "results" / "page.md").write_text("re-rendered\n")  # output the runs write
    assert git_commit(checkout / "pkg" / "store.py") == head
    (checkout / "pkg" / "store.py").write_text("x = 2\n")
    assert git_commit(checkout / "pkg" / "store.py") == head + "+dirty"


def test_git_commit_of_a_worktree_and_none_for_an_untracked_copy(checkout, tmp_path):
    from mdrc_rl.runs.store import git_commit

    _git("worktree", "add", "-q", "--detach", str(tmp_path / "wt"), cwd=checkout)
    assert (tmp_path / "wt" / ".git").is_file()
    assert git_commit(tmp_path / "wt" / "pkg" / "store.py") == _git("rev-parse", "HEAD", cwd=checkout)
    copy = checkout / ".venv" / "site-packages" / "pkg"  # an installed copy inside the checkout: not its code
    copy.mkdir(parents=True)
    (copy / "store.py").write_text("x = 1\n")
    assert git_commit(copy / "store.py") is None
    assert git_commit(tmp_path / "nowhere.py") is None


def test_a_failed_commit_lookup_is_not_kept_for_the_whole_process(monkeypatch):
    from mdrc_rl.runs import store

    answers = iter([None, "abc"])
    monkeypatch.setattr(store, "git_commit", lambda: next(answers))
    store._provenance.cache_clear()
    try:
        assert store.provenance()["git_commit"] is None
        assert store.provenance()["git_commit"] == "abc"
        assert store.provenance()["git_commit"] == "abc"  # found: kept
    finally:
        store._provenance.cache_clear()


def test_a_folder_artefact_appears_whole_is_checked_file_by_file_and_replaces_a_file_artefact(tmp_path):
    store = ResultStore(tmp_path)
    cfg = {"kind": "trajectories", "seeds": [0]}
    old = store.put_artefact("trajectories", cfg, lambda p: p.write_bytes(b"abc") and p, label="t", summary=TRAJECTORIES)

    def write(folder):
        (folder / "episode").mkdir()
        (folder / "episode" / "rows.memmap").write_bytes(b"123")

    path = store.put_artefact("trajectories", cfg, write, label="t", folder=True, summary=TRAJECTORIES)
    assert path.is_dir() and path.name == old.stem and not old.exists()  # the file artefact gave way
    assert store.artefact("trajectories", cfg) == path
    assert sorted(p.name for p in (tmp_path / "trajectories").iterdir()) == sorted([path.name, old.with_suffix(".json").name])
    (path / "episode" / "rows.memmap").write_bytes(b"124")
    assert store.artefact("trajectories", cfg) is None

    def fail(folder):
        (folder / "half").write_bytes(b"x")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        store.put_artefact("trajectories", {"seeds": [1]}, fail, label="u", folder=True, summary=TRAJECTORIES)
    assert not any(p.name.startswith("u--") for p in (tmp_path / "trajectories").iterdir())  # nothing half-written
