"""Multi-city collectors and their on-disk buffers: rows, resume after kill -9, refusal, isolation, backends."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from mdrc_rl import keys
from mdrc_rl.collectors import (
    AvailablePhaseExploration,
    CityBuffer,
    collect,
    collect_city,
    load_trajectories,
    save_trajectories,
)
from mdrc_rl.controllers import make_controller
from mdrc_rl.envs import TrafficSignalEnv

pytestmark = pytest.mark.sumo
SECONDS = 120  # 8 decisions of grid2x2
QUIET = {"episode_seconds": SECONDS, "progress": False}


@pytest.fixture(scope="module")
def city_file(tmp_path_factory, grid2x2) -> str:
    """A second city given by files (grid2x2's network and demand), so its short name is ``city``."""
    folder = tmp_path_factory.mktemp("city")
    shutil.copy(grid2x2.net_file, folder / "city.net.xml")
    shutil.copy(grid2x2.route_file, folder / "vehicles.rou.xml")
    (folder / "city.sumocfg").write_text(
        '<configuration><input><net-file value="city.net.xml"/><route-files value="vehicles.rou.xml"/></input>'
        '<time><begin value="0"/><end value="3600"/></time></configuration>'
    )
    return str(folder / "city.sumocfg")


def rollout(seed: int, attack=None, seconds: float = SECONDS):
    """A plain TorchRL rollout of Advanced-MaxPressure (the reference the buffers must match)."""
    from torchrl.envs import TransformedEnv

    from mdrc_rl.transforms import make_attack

    base = TrafficSignalEnv("grid2x2", seed=seed, episode_seconds=seconds)
    try:
        policy = make_controller("advanced_max_pressure", base)
        env = base if attack is None else TransformedEnv(base, make_attack(attack, policy=policy, seed=seed))
        return env.rollout(1000, policy), base.phase_available.clone()
    finally:
        base.close()


def only_episode(buffer: CityBuffer):
    (name,) = buffer.episodes()
    return buffer.episode(name)


def assert_same_buffers(a: CityBuffer, b: CityBuffer) -> None:
    assert list(a.episodes()) == list(b.episodes())
    for name in a.episodes():
        ea, eb = a.episode(name), b.episode(name)
        assert sorted(map(str, ea.keys(True, True))) == sorted(map(str, eb.keys(True, True)))
        for key in ea.keys(True, True):
            assert torch.equal(ea.get(key), eb.get(key)), (name, key)
        assert a.episodes()[name]["settings"] == b.episodes()[name]["settings"]


def test_buffer_rows_match_a_plain_rollout(tmp_path):
    buffer = collect_city("grid2x2", "advanced_max_pressure", [3], root=tmp_path, **QUIET)
    rows, (ref, _) = only_episode(buffer), rollout(3)
    assert rows.batch_size == (8, 4) and buffer.transitions() == 32
    assert torch.equal(rows[keys.BUFFER_STATE], ref["agents", "observation"])
    assert torch.equal(rows[keys.BUFFER_NEXT_STATE], ref["next", "agents", "observation"])
    assert torch.equal(rows[keys.BUFFER_PHASE], ref["agents", "phase"])
    assert torch.equal(rows[keys.BUFFER_ACTION], ref["agents", "action"])
    assert torch.equal(rows[keys.BUFFER_VALID], ref["agents", "valid"])
    assert rows[keys.BUFFER_INTERSECTION][0].tolist() == [0, 1, 2, 3]
    assert rows[keys.BUFFER_DECISION][:, 0].tolist() == list(range(8))
    assert rows[keys.BUFFER_EPISODE].unique().numel() == 1 and not rows[keys.BUFFER_EXPLORED].any()
    assert rows[keys.BUFFER_NEXT_DONE].squeeze(-1)[:, 0].tolist() == [False] * 7 + [True]
    info = next(iter(buffer.episodes().values()))
    assert info["settings"]["seed"] == 3 and info["settings"]["attack"] is None and info["metrics"]["sim_seconds"] == SECONDS
    rng = buffer.state_range()
    assert set(rng) == {"pressure", "running"} and rng["running"]["min"] >= 0 and rng["running"]["max"] >= rng["running"]["p99"]


def test_an_episode_ends_at_the_first_decision_past_its_length(tmp_path):
    buffer = collect_city("grid2x2", "fixed_time", [0], root=tmp_path, episode_seconds=100, progress=False)
    assert only_episode(buffer).batch_size == (7, 4)  # decisions at 0, 15, ..., 90; the env is done at 105


KILLER = """
import os, signal, sys
import mdrc_rl.collectors.buffers as buffers
from mdrc_rl.collectors import collect_city

publish, calls = buffers._publish, []
def publish_then_die(tmp, final):
    calls.append(final)
    if len(calls) == 2:  # the second episode is written but not yet in place
        os.kill(os.getpid(), signal.SIGKILL)
    publish(tmp, final)
buffers._publish = publish_then_die
collect_city("grid2x2", "advanced_max_pressure", [0, 1, 2], epsilon=0.3, root=sys.argv[1], episode_seconds={seconds}, progress=False)
"""


def test_collection_killed_and_resumed_equals_an_uninterrupted_one(tmp_path):
    script = tmp_path / "killed.py"
    script.write_text(textwrap.dedent(KILLER.format(seconds=SECONDS)))
    proc = subprocess.run([sys.executable, script, tmp_path / "resumed"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    killed = CityBuffer.open(tmp_path / "resumed" / "grid2x2")
    assert len(killed.episodes()) == 1
    assert len(list(killed.path.glob(".tmp-*"))) == 1  # the half-published episode
    resumed = collect_city("grid2x2", "advanced_max_pressure", [0, 1, 2], epsilon=0.3, root=tmp_path / "resumed", **QUIET)
    assert not list(resumed.path.glob(".tmp-*")) and len(resumed.episodes()) == 3
    whole = collect_city("grid2x2", "advanced_max_pressure", [0, 1, 2], epsilon=0.3, root=tmp_path / "whole", **QUIET)
    assert_same_buffers(resumed, whole)
    again = collect_city("grid2x2", "advanced_max_pressure", [0, 1, 2], epsilon=0.3, root=tmp_path / "whole", **QUIET)
    assert again.transitions() == 3 * 32  # nothing collected twice


def test_a_buffer_of_other_settings_is_refused(tmp_path):
    collect_city("grid2x2", "fixed_time", [0], root=tmp_path, **QUIET)
    before = (tmp_path / "grid2x2" / "buffer.json").read_text()
    with pytest.raises(ValueError, match=r"env\.episode_seconds differ.*neither reused nor overwritten"):
        collect_city("grid2x2", "fixed_time", [1], root=tmp_path, episode_seconds=60, progress=False)
    with pytest.raises(ValueError, match=r"features differ"):
        CityBuffer.create(tmp_path, "grid2x2", features=("queue",), env={"episode_seconds": SECONDS})
    assert (tmp_path / "grid2x2" / "buffer.json").read_text() == before
    assert len(CityBuffer.open(tmp_path / "grid2x2").episodes()) == 1
    (tmp_path / "other" / "grid2x2").mkdir(parents=True)
    (tmp_path / "other" / "grid2x2" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="is not a city buffer"):
        CityBuffer.create(tmp_path / "other", "grid2x2")
    with pytest.raises(ValueError, match="epsilon must be a probability"):
        collect_city("grid2x2", "fixed_time", [0], epsilon=1.5, root=tmp_path, **QUIET)


def test_epsilon_takes_only_available_phases():
    n = 400
    greedy = make_controller_stub(n)
    available = torch.zeros(n, 4, dtype=torch.bool)
    available[:, 1] = available[:, 3] = True  # phase 0 (the stub's choice) and 2 are never available here
    available[::2, 0] = True
    policy = AvailablePhaseExploration(greedy, available, epsilon=0.5, seed=7)
    from tensordict import TensorDict

    td = TensorDict({"agents": TensorDict({"observation": torch.zeros(n, 12, 2)}, [n]), "sim_time": torch.tensor(15)})
    out = policy(td.clone())
    action, explored = out["agents", "action"], out["agents", "explored"]
    assert 0.4 < explored.float().mean() < 0.6
    assert (action[~explored] == 0).all()  # the controller's choice is kept where nothing is explored
    assert available[torch.arange(n), action][explored].all() and set(action[explored].tolist()) >= {1, 3}
    assert torch.equal(policy(td.clone())["agents", "action"], action)  # draws depend on (seed, sim_time) only
    with pytest.raises(ValueError, match="epsilon must be a probability"):
        AvailablePhaseExploration(greedy, available, epsilon=-0.1, seed=0)


def make_controller_stub(n: int):
    from tensordict.nn import TensorDictModule

    return TensorDictModule(lambda obs: torch.zeros(obs.shape[0], dtype=torch.long),
                            in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION])  # fmt: skip


def test_epsilon_in_a_city_changes_actions_to_available_phases_only(tmp_path):
    from tensordict import TensorDict

    buffer = collect_city("grid2x2", "advanced_max_pressure", [2], epsilon=0.5, root=tmp_path, **QUIET)
    rows = only_episode(buffer)
    env = TrafficSignalEnv("grid2x2", episode_seconds=SECONDS)
    try:
        available, policy = env.phase_available, make_controller("advanced_max_pressure", env)
        explored = rows[keys.BUFFER_EXPLORED]
        assert 0 < explored.sum() < explored.numel()
        assert available[rows[keys.BUFFER_INTERSECTION], rows[keys.BUFFER_ACTION]].all()
        for t in range(rows.batch_size[0]):  # unexplored intersections took the controller's own choice
            td = TensorDict({"agents": TensorDict({"observation": rows[t][keys.BUFFER_STATE],
                                                   "phase": rows[t][keys.BUFFER_PHASE]}, [4])})  # fmt: skip
            own = policy(td)["agents", "action"]
            keep = ~explored[t]
            assert torch.equal(own[keep], rows[t][keys.BUFFER_ACTION][keep]), t
    finally:
        env.close()


def test_an_attacked_run_stores_the_clean_states(tmp_path):
    attack = {"name": "gaussian", "scale": 3.5}
    buffer = collect_city("grid2x2", "advanced_max_pressure", [4], attack="gaussian:scale=3.5", root=tmp_path, **QUIET)
    rows, (ref, _) = only_episode(buffer), rollout(4, attack)
    assert torch.equal(rows[keys.BUFFER_STATE], ref["agents", "observation_clean"])
    assert torch.equal(rows[keys.BUFFER_NEXT_STATE], ref["next", "agents", "observation_clean"])
    assert not torch.equal(rows[keys.BUFFER_STATE], ref["agents", "observation"])
    assert torch.equal(rows[keys.BUFFER_ACTION], ref["agents", "action"])  # the controller saw the attacked state
    assert next(iter(buffer.episodes())).split("--")[0] == "advanced_max_pressure__eps0__gaussian_3.5__seed4"
    assert next(iter(buffer.episodes().values()))["settings"]["attack"] == attack


def test_trajectories_feed_the_recovery_trainer(tmp_path):
    from mdrc_rl.trainers.recovery_trainer import RecoveryTrainConfig, RecoveryTrainer

    buffer = collect_city("grid2x2", "fixed_time", [0, 1], root=tmp_path / "buffers", **QUIET)
    data = buffer.trajectories()
    assert data["states"].shape == (2, 8, 4, 12, 2) and data["phases"].shape == (2, 8, 4, 8)
    assert data["seeds"] == [0, 1] and data["controller"] == "fixed_time" and data["scenario"] == "grid2x2"
    legacy = load_trajectories(save_trajectories(data, tmp_path / "t.pt"))  # the legacy reader accepts it as it is
    assert sorted(legacy) == sorted(data) and torch.equal(legacy["states"], data["states"])
    config = RecoveryTrainConfig(data=str(buffer.path), epochs=1, logger="none", progress=False, buffer_per_intersection=16,
                                 val_fraction=0.0, history=2, window=2, embed_dim=8, hidden_dim=16, attention_dim=8, heads=2,
                                 out_dir=str(tmp_path / "runs"), name="g")  # fmt: skip
    trainer = RecoveryTrainer(config)
    assert trainer.source == {"scenario": "grid2x2", "controller": "fixed_time", "seeds": [0, 1]}
    history = trainer.train()
    assert len(history) == 1 and torch.isfinite(torch.tensor(history[0]["loss"]))


def test_two_cities_in_two_worker_processes_never_mix(tmp_path, city_file):
    out = collect(["grid2x2", city_file], "advanced_max_pressure", [0], root=tmp_path, workers=2,
                  episode_seconds=3600, progress=False)  # fmt: skip
    assert list(out) == ["grid2x2", "city"]
    a, b = out["grid2x2"], out["city"]
    assert a["pid"] != b["pid"] and os.getpid() not in (a["pid"], b["pid"])
    # whether the two episodes overlap in time is the scheduler's business, not asserted: on a loaded CI runner the
    # first city (0.7 s of simulation) finished 0.2 s before the second worker's task began
    assert a["started"] < a["finished"] and b["started"] < b["finished"]
    assert a["transitions"] == b["transitions"] == 240 * 4
    for city in ("grid2x2", "city"):
        buffer = CityBuffer.open(tmp_path / city)
        sample = buffer.replay_buffer(batch_size=64, generator=torch.Generator().manual_seed(0)).sample()
        assert sample[keys.BUFFER_CITY] == city and sample.batch_size == (64,)
        assert sample[keys.BUFFER_STATE].shape == (64, 12, 2)
    ids = [CityBuffer.open(tmp_path / c).rows()[keys.BUFFER_EPISODE].unique().tolist() for c in ("grid2x2", "city")]
    assert not set(ids[0]) & set(ids[1])  # same settings, different cities: different episode ids
    with pytest.raises(ValueError, match="given twice"):
        collect(["grid2x2", "grid2x2"], root=tmp_path, progress=False)


def test_ray_backend_on_a_local_instance(tmp_path):
    pytest.importorskip("ray", reason="Ray is the optional extra mdrc_rl[ray] (pip install 'mdrc_rl[ray]'), not installed here")
    out = collect(["grid2x2"], "advanced_max_pressure", [0, 1], epsilon=0.2, root=tmp_path / "ray", workers=1,
                  backend="ray", episode_seconds=SECONDS, progress=False)  # fmt: skip
    assert out["grid2x2"]["episodes"] == 2 and out["grid2x2"]["pid"] != os.getpid()
    here = collect_city("grid2x2", "advanced_max_pressure", [0, 1], epsilon=0.2, root=tmp_path / "here", **QUIET)
    assert_same_buffers(CityBuffer.open(tmp_path / "ray" / "grid2x2"), here)


def test_collect_command_prints_each_city_and_resumes(tmp_path, capsys):
    from mdrc_rl.cli import main

    argv = ["collect", "--scenarios", "grid2x2", "--seeds", "0", "1", "--controller", "fixed_time", "--epsilon", "0.1",
            "--workers", "1", "--root", str(tmp_path), f"env.episode_seconds={SECONDS}", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "grid2x2" in out and " 2 " in out and " 64 " in out and "pressure" in out and "running" in out
    names = list(CityBuffer.open(tmp_path / "grid2x2").episodes())
    assert [n.split("--")[0] for n in names] == ["fixed_time__eps0.1__seed0", "fixed_time__eps0.1__seed1"]
    assert main([*argv[:-2], "env.episode_seconds=60", "--quiet"]) == 2
    assert "env.episode_seconds differ" in capsys.readouterr().err
    assert main(["collect", "--scenarios", "grid2x2", "--backend", "spark", "--root", str(tmp_path), "--quiet"]) == 2
    assert "backend must be one of" in capsys.readouterr().err
    assert Path(tmp_path / "grid2x2" / "buffer.json").is_file()


def test_ray_backend_without_ray_says_how_to_install(tmp_path):
    import importlib.util

    if importlib.util.find_spec("ray") is not None:
        pytest.skip("Ray is installed: test_ray_backend_on_a_local_instance runs instead")
    with pytest.raises(ValueError, match=r"pip install 'mdrc_rl\[ray\]'"):
        collect(["grid2x2"], root=tmp_path, backend="ray", progress=False)
    assert not (tmp_path / "grid2x2").exists()  # refused before any buffer is made
