"""Advanced-MPLight / Advanced-CoLight networks, DQN training, resume and checkpoints."""

from __future__ import annotations

import pytest
import torch

from mdrc_rl import keys
from mdrc_rl.controllers import CoLightQNet, FRAPQNet, load_controller, make_controller
from mdrc_rl.controllers.colight import nearest_neighbours
from mdrc_rl.controllers.learned import read_checkpoint
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.envs.topology import APPROACHES, PHASES_4
from mdrc_rl.trainers import ControllerTrainConfig, ControllerTrainer
from mdrc_rl.trainers.checkpointing import torch_save_atomic


def rotate_channels(x: torch.Tensor) -> torch.Tensor:
    """Relabel approaches W->N, N->E, E->S, S->W on the channel dim (-2)."""
    new_of = {"W": "N", "N": "E", "E": "S", "S": "W"}
    out = torch.empty_like(x)
    for a, approach in enumerate(APPROACHES):
        b = APPROACHES.index(new_of[approach])
        out[..., 3 * b : 3 * b + 3, :] = x[..., 3 * a : 3 * a + 3, :]
    return out


def test_frap_is_equivariant_to_turning_the_junction():
    torch.manual_seed(0)
    net = FRAPQNet(PHASES_4, n_features=2)
    obs = torch.randn(6, 12, 2) * 5
    phase = torch.eye(8)[torch.tensor([0, 1, 2, 3, 0, 2])]
    # Turning the labels maps WT_ET <-> NT_ST and WL_EL <-> NL_SL.
    perm = torch.tensor([1, 0, 3, 2])
    q = net(obs, phase)
    q_turned = net(rotate_channels(obs), phase[:, list(perm) + [4, 5, 6, 7]])
    assert torch.allclose(q_turned[:, perm], q, atol=1e-5)
    # Right-turn channels do not enter the phase competition at all.
    obs_right = obs.clone()
    obs_right[:, 2::3] += 100.0
    assert torch.allclose(net(obs_right, phase), q)


def test_colight_attends_to_its_neighbours_only():
    torch.manual_seed(0)
    positions = torch.tensor([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [5000.0, 0.0]])
    neighbours = nearest_neighbours(positions, k=2)
    assert neighbours.tolist() == [[0, 1], [1, 0], [2, 1], [3, 2]]
    net = CoLightQNet(neighbours, n_phases=4, n_features=2)
    obs, phase = torch.randn(4, 12, 2), torch.zeros(4, 8)
    q = net(obs, phase)
    far = obs.clone()
    far[3] += 10.0  # intersection 3 is nobody's neighbour but its own
    q_far = net(far, phase)
    assert torch.allclose(q_far[:3], q[:3]) and not torch.allclose(q_far[3], q[3])
    near = obs.clone()
    near[1] += 10.0  # a neighbour of 0, 1 and 2
    assert not torch.allclose(net(near, phase)[0], q[0])
    weights = net.attention(obs, phase)
    assert weights.shape == (4, 5, 2) and torch.allclose(weights.sum(-1), torch.ones(4, 5))
    with pytest.raises(ValueError, match="built for 4 intersections"):
        net(torch.randn(3, 12, 2), torch.zeros(3, 8))


def small_config(tmp_path, controller="advanced_mplight", **kw):
    base = dict(
        scenario="grid2x2", controller=controller, rounds=2, episode_seconds=150,
        updates_per_round=10, out_dir=str(tmp_path), logger="none", progress=False,
    )  # fmt: skip
    base.update(kw)
    return ControllerTrainConfig(**base)


@pytest.mark.sumo
def test_dqn_update_lowers_td_error_on_a_fixed_batch(tmp_path):
    trainer = ControllerTrainer(small_config(tmp_path, rounds=1, updates_per_round=0))
    try:
        trainer.train()
        batch = trainer.buffer.sample().clone()
        before = float(trainer.loss(batch)["loss"].detach())
        for _ in range(150):
            loss = trainer.loss(batch)["loss"]
            trainer.optimizer.zero_grad()
            loss.backward()
            trainer.optimizer.step()
        after = float(trainer.loss(batch)["loss"].detach())
    finally:
        trainer.close()
    # The target network is frozen within a round, so this is plain regression.
    assert after < 0.6 * before


@pytest.mark.sumo
@pytest.mark.parametrize("controller", ["advanced_mplight", "advanced_colight"])
def test_short_training_end_to_end_and_checkpoint_round_trip(tmp_path, controller):
    trainer = ControllerTrainer(small_config(tmp_path, controller, logger="csv"))
    try:
        history = trainer.train()
        assert [row["round"] for row in history] == [0, 1]
        assert history[1]["epsilon"] == pytest.approx(0.8 * 0.95)
        path = torch_save_atomic(trainer.controller_checkpoint(), tmp_path / "ctl.pt")
    finally:
        trainer.close()
    assert (tmp_path / "grid2x2" / controller / "history.json").exists()
    env = TrafficSignalEnv("grid2x2", episode_seconds=60)
    try:
        policy = load_controller(controller, path=path, env=env)
        td = env.rollout(10, policy)
        assert td[keys.ACTION].shape == (4, 4) and td[keys.ACTION_VALUE].shape == (4, 4, 4)
    finally:
        env.close()


@pytest.mark.sumo
def test_resume_reproduces_the_uninterrupted_parameters(tmp_path):
    full = ControllerTrainer(small_config(tmp_path / "a", rounds=3))
    try:
        full.train()
        expected = {k: v.clone() for k, v in full.q_net.state_dict().items()}
    finally:
        full.close()
    first = ControllerTrainer(small_config(tmp_path / "b", rounds=1))
    try:
        first.train()  # "killed" after round 1
    finally:
        first.close()
    resumed = ControllerTrainer(small_config(tmp_path / "b", rounds=3))
    try:
        with pytest.raises(ValueError, match="pass resume=True"):
            resumed.train()
        resumed.train(resume=True)
        got = resumed.q_net.state_dict()
    finally:
        resumed.close()
    assert resumed.round == 3
    for key, value in expected.items():
        assert torch.equal(got[key], value), key


@pytest.mark.sumo
def test_resume_refuses_other_settings(tmp_path):
    trainer = ControllerTrainer(small_config(tmp_path, rounds=1))
    try:
        trainer.train()
    finally:
        trainer.close()
    other = ControllerTrainer(small_config(tmp_path, rounds=2, lr=0.01))
    try:
        with pytest.raises(ValueError, match="other settings"):
            other.train(resume=True)
    finally:
        other.close()


class NotPlainData:
    """Pickling this runs constructor code on load: weights_only must refuse it."""

    def __reduce__(self):
        return (print, ("executed!",))


@pytest.mark.sumo
def test_checkpoint_error_paths(tmp_path, monkeypatch):
    from mdrc_rl.controllers import learned

    trainer = ControllerTrainer(small_config(tmp_path, rounds=1, updates_per_round=1))
    try:
        trainer.train()
        good = trainer.controller_checkpoint()
    finally:
        trainer.close()
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="not a loadable controller checkpoint"):
        read_checkpoint(corrupt)
    unsafe = tmp_path / "unsafe.pt"
    torch.save({"format": "mdrc_rl.controller", "payload": NotPlainData()}, unsafe)
    with pytest.raises(ValueError, match="not a loadable"):
        read_checkpoint(unsafe)
    foreign = torch_save_atomic({"weights": torch.ones(3)}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not an mdrc_rl controller checkpoint"):
        read_checkpoint(foreign)
    with pytest.raises(ValueError, match="no controller checkpoint at"):
        read_checkpoint(tmp_path / "missing.pt")
    path = torch_save_atomic(good, tmp_path / "good.pt")
    with pytest.raises(ValueError, match="holds a advanced_mplight"):
        load_controller("advanced_colight", path=path)
    with pytest.raises(ValueError, match="trained on 'grid2x2'"):
        load_controller("advanced_mplight", "jinan_1", path=path)
    env = TrafficSignalEnv("cologne8", episode_seconds=30)
    try:
        with pytest.raises(ValueError, match="does not fit this env"):
            load_controller("advanced_mplight", path=path, env=env)
        monkeypatch.setattr(learned, "CHECKPOINT_DIR", tmp_path / "nothing_shipped")
        with pytest.raises(ValueError, match="no shipped advanced_mplight checkpoint"):
            make_controller("advanced_mplight", env)
    finally:
        env.close()
    env = TrafficSignalEnv("grid2x2", episode_seconds=30, features=("queue", "running"))
    try:
        with pytest.raises(ValueError, match="layout"):
            load_controller("advanced_mplight", path=path, env=env)
    finally:
        env.close()


@pytest.mark.sumo
def test_train_ship_and_report(tmp_path, monkeypatch):
    from mdrc_rl.controllers import learned
    from mdrc_rl.runs.store import ResultStore
    from mdrc_rl.studies.controllers_report import render
    from mdrc_rl.trainers.controller_run import train_controller

    monkeypatch.setattr(learned, "CHECKPOINT_DIR", tmp_path / "shipped")
    summary = train_controller(
        ["scenario=grid2x2", "controller=advanced_colight", "rounds=2", "episode_seconds=150",
         "updates_per_round=5", f"out_dir={tmp_path / 'runs'}", "logger=wandb", "progress=false"],
        ship=True,
    )  # fmt: skip
    assert summary["rounds"] == 2 and summary["shipped"].endswith("advanced_colight__grid2x2.pt")
    runs = list((tmp_path / "runs").rglob("offline-run-*"))
    assert runs, "W&B should log offline"
    # the run logged its settings and stored the model as an artifact (offline: in the run's .wandb log)
    log = b"".join(p.read_bytes() for p in runs[0].glob("*.wandb"))
    assert b"eps_decay" in log and b"advanced_colight__grid2x2.pt" in log
    store = ResultStore(tmp_path / "store")
    report = render(store, [0], ["advanced_max_pressure"], tmp_path / "figures", "cmd", env={"episode_seconds": 150}, progress=False)
    assert "| advanced_colight |" in report and "| advanced_max_pressure |" in report
    assert (tmp_path / "figures" / "learning_grid2x2.png").stat().st_size > 1000


@pytest.mark.sumo
def test_shipped_checkpoints_load_into_their_scenario():
    from mdrc_rl.studies.controllers_report import shipped_runs

    runs = shipped_runs()
    assert {(s, c) for s, c, _ in runs} >= {("jinan_1", "advanced_mplight"), ("hangzhou_1", "advanced_colight")}
    env = TrafficSignalEnv("cologne8", episode_seconds=30)
    try:
        for controller in ("advanced_mplight", "advanced_colight"):
            td = env.rollout(2, make_controller(controller, env))
            assert td[keys.ACTION].shape == (2, 8)
    finally:
        env.close()
