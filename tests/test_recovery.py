"""MDRCRecovery as a transform, its checkpoints, and the single-city trainer."""

from __future__ import annotations

import argparse

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, SerialEnv, TransformedEnv, check_env_specs

from mdrc_rl import keys
from mdrc_rl.collectors import load_training_data, load_trajectories, save_trajectories
from mdrc_rl.collectors.trajectories import FORMAT
from mdrc_rl.controllers.rule_based import MaxPressure
from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.trainers.recovery_trainer import RecoveryTrainConfig, RecoveryTrainer
from mdrc_rl.transforms import (
    GaussianNoiseAttack,
    MADAttack,
    MDRCDefense,
    MDRCRecovery,
    SensorFailureAttack,
    load_recovery,
    save_recovery,
)

SMALL = {"embed_dim": 16, "hidden_dim": 32, "attention_dim": 16, "heads": 2}


def small_model(features=("pressure", "running")) -> DiffusionRecovery:
    torch.manual_seed(0)
    return DiffusionRecovery(ConditionalDenoiser(n_features=len(features), **SMALL), features, scale=3.0)


def controller(env):
    return TensorDictModule(
        MaxPressure(env.phase_matrix, 0, env.phase_available), in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION_VALUE, keys.ACTION]
    )


# ------------------------------------------------------------------ the transform contract
@pytest.mark.parametrize("mode", ["auto", "denoise", "inpaint", "both"])
def test_recovery_in_env_compose_serial_and_replay_buffer(mode):
    make = lambda: MDRCDefense(small_model(), mode=mode, noise_std=3.5)  # noqa: E731
    attacks = lambda: Compose(GaussianNoiseAttack(3.5, seed=0), SensorFailureAttack(("W",)))  # noqa: E731
    env = TransformedEnv(MockSignalEnv(), Compose(attacks(), make()))
    check_env_specs(env)
    rollout = env.rollout(6)
    for key in (keys.OBSERVATION_RECEIVED, keys.RECOVERY_HISTORY):
        assert key in rollout.keys(True)
    assert rollout["agents", "recovery_history"].shape == (6, 4, 4, 12, 2)
    serial = TransformedEnv(SerialEnv(2, MockSignalEnv), Compose(attacks(), make()))
    check_env_specs(serial)
    assert serial.rollout(3)["agents", "observation"].shape == (2, 3, 4, 12, 2)
    # Replay buffer: recovery of stored transitions uses their stored histories.
    data = env.rollout(8)
    recovery = make()
    buffer = ReplayBuffer(storage=LazyTensorStorage(20), transform=recovery, batch_size=5)
    buffer.extend(data)
    sample = buffer.sample()
    assert sample["agents", "observation"].shape == (5, 4, 12, 2)
    assert recovery._fifo is None  # direct calls never touch the FIFO


def test_recovery_never_touches_phase_and_keeps_trusted_and_missing_channels():
    env = TransformedEnv(MockSignalEnv(), Compose(SensorFailureAttack(("W", "E")), MDRCDefense(small_model(), mode="inpaint")))
    td = env.rollout(5)
    obs, received = td["agents", "observation"], td["agents", "observation_received"]
    trusted = td["agents", "sensor_mask"]
    assert torch.equal(obs[trusted], received[trusted])
    assert not torch.equal(obs[~trusted & td["agents", "valid"]], received[~trusted & td["agents", "valid"]])
    assert obs[~td["agents", "valid"]].abs().sum() == 0  # missing approaches stay zero
    assert (obs[..., 1] >= 0).all()  # running vehicles are counts
    # The phase bits are the env's: the one-hot of the action taken before.
    expected = torch.nn.functional.one_hot(td["agents", "action"][:-1], 8).float()
    assert torch.equal(td["agents", "phase"][1:], expected)


def test_fifo_warm_start_and_reset():
    recovery = MDRCDefense(small_model(), mode="denoise", noise_std=1.0)
    env = TransformedEnv(MockSignalEnv(), recovery)
    td = env.reset()
    hist = td["agents", "recovery_history"]
    assert torch.equal(hist, td["agents", "observation_received"].unsqueeze(-3).expand_as(hist))  # warm start
    td = env.rollout(3, auto_reset=False, tensordict=td)
    assert recovery._fifo is not None
    last = td["next", "agents", "observation"][-1]
    assert torch.equal(recovery._fifo[:, -1], last)
    again = env.reset()  # the FIFO is cleared: a warm start again
    hist = again["agents", "recovery_history"]
    assert torch.equal(hist, again["agents", "observation_received"].unsqueeze(-3).expand_as(hist))
    assert torch.equal(recovery._fifo[:, -1], again["agents", "observation"])


def test_flagged_mode_passes_unflagged_intersections_through():
    from mdrc_rl.transforms import IntersectionFailureAttack

    env = TransformedEnv(
        MockSignalEnv(n_agents=8),
        Compose(GaussianNoiseAttack(2.0, seed=0), IntersectionFailureAttack(0.25, seed=0), MDRCDefense(small_model(), noise_std=2.0, when="flagged")),
    )
    td = env.rollout(3)
    flagged = (~td["agents", "sensor_mask"]).any(-1)
    same = (td["agents", "observation"] == td["agents", "observation_received"]).flatten(-2).all(-1)
    assert same[~flagged].all() and not same[flagged].any()


def test_attacking_through_the_defense_does_not_disturb_its_state():
    base = MockSignalEnv()
    recovery = MDRCDefense(small_model(), noise_std=3.5)
    pipeline = TensorDictSequential(MDRCDefense(small_model(), noise_std=3.5), controller(base))
    pipeline[0]._fifo = None
    env = TransformedEnv(base, Compose(MADAttack(pipeline, 3.5, queries=8, seed=0), recovery))
    env.rollout(4, controller(base))
    assert recovery._fifo.shape == (4, 4, 12, 2)
    assert pipeline[0]._fifo is None


def test_recovery_errors():
    with pytest.raises(TypeError, match="DiffusionRecovery"):
        MDRCDefense(ConditionalDenoiser())
    with pytest.raises(ValueError, match="unknown mode"):
        MDRCDefense(small_model(), mode="magic")
    with pytest.raises(ValueError, match="when must be"):
        MDRCDefense(small_model(), when="sometimes")
    with pytest.raises(ValueError, match="noise_std"):
        MDRCDefense(small_model(), noise_std=-1.0)
    env = TransformedEnv(MockSignalEnv(n_features=3), MDRCDefense(small_model()))
    with pytest.raises(ValueError, match="trained on 2"):
        env.reset()


# ------------------------------------------------------------------ checkpoints
def test_checkpoint_round_trip_and_refusals(tmp_path):
    model = small_model()
    path = save_recovery(model, tmp_path / "m.pt", {"note": "test"})
    loaded = load_recovery(path, features=("pressure", "running"))
    x, h, p = torch.rand(3, 12, 2), torch.rand(3, 4, 12, 2), torch.zeros(3, 8)
    assert torch.equal(loaded.denoise(x, h, p, noise_std=2.0), model.denoise(x, h, p, noise_std=2.0))
    with pytest.raises(ValueError, match="trained on features"):
        load_recovery(path, features=("queue",))
    (tmp_path / "bad.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a loadable recovery checkpoint"):
        load_recovery(tmp_path / "bad.pt")
    torch.save({"format": "something else"}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not an mdrc_rl recovery checkpoint"):
        load_recovery(tmp_path / "foreign.pt")
    torch.save({"format": "mdrc_rl.recovery", "obj": argparse.Namespace(code="x")}, tmp_path / "pickled.pt")
    with pytest.raises(ValueError, match="not a loadable"):
        load_recovery(tmp_path / "pickled.pt")
    with pytest.raises(ValueError, match="no recovery checkpoint"):
        load_recovery(tmp_path / "missing.pt")


# ------------------------------------------------------------------ trainer
def mock_trajectories(path, episodes=1, steps=40):
    env = MockSignalEnv(n_agents=3, episode_decisions=steps)
    states, phases = [], []
    for e in range(episodes):
        env.set_seed(e)
        r = env.rollout(steps, break_when_any_done=False)
        states.append(r["agents", "observation"])
        phases.append(r["agents", "phase"])
    data = {"format": FORMAT, "scenario": "mock", "controller": "random", "seeds": list(range(episodes)),
            "features": ["pressure", "running"], "states": torch.stack(states), "phases": torch.stack(phases),
            "valid": env.valid.clone()}  # fmt: skip
    save_trajectories(data, path)
    return path


def test_trainer_resume_reproduces_the_uninterrupted_run(tmp_path):
    data = mock_trajectories(tmp_path / "traj.pt")
    common = {"data": str(data), "logger": "none", "progress": False, "buffer_per_intersection": 40, **SMALL}
    full = RecoveryTrainer(RecoveryTrainConfig(epochs=3, out_dir=str(tmp_path / "a"), **common))
    full.train()
    first = RecoveryTrainer(RecoveryTrainConfig(epochs=1, out_dir=str(tmp_path / "b"), **common))
    first.train()
    resumed = RecoveryTrainer(RecoveryTrainConfig(epochs=3, out_dir=str(tmp_path / "b"), **common))
    resumed.train(resume=True)
    for k, v in full.ema.items():
        assert torch.equal(v, resumed.ema[k]), k
    assert [r["epoch"] for r in resumed.history] == [1, 2, 3]
    with pytest.raises(ValueError, match="exists"):
        RecoveryTrainer(RecoveryTrainConfig(epochs=3, out_dir=str(tmp_path / "b"), **common)).train()
    changed = RecoveryTrainer(RecoveryTrainConfig(epochs=4, out_dir=str(tmp_path / "b"), **{**common, "lr": 1e-2}))
    with pytest.raises(ValueError, match="settings changed"):
        changed.train(resume=True)
    model = resumed.trained_model()
    assert model.scale > 0 and model.clean_change_ms > 0


def test_trajectory_files_are_checked(tmp_path):
    path = mock_trajectories(tmp_path / "t.pt", steps=12)
    data = load_trajectories(path)
    data["states"][0, 0, 0, 0, 0] = float("nan")
    save_trajectories(data, tmp_path / "nan.pt")
    with pytest.raises(ValueError, match="NaN"):
        load_trajectories(tmp_path / "nan.pt")
    data = load_trajectories(path)
    data["valid"] = data["valid"][:, :6]
    save_trajectories(data, tmp_path / "shape.pt")
    with pytest.raises(ValueError, match="inconsistent shapes"):
        load_trajectories(tmp_path / "shape.pt")


@pytest.mark.sumo
def test_train_recovery_command_end_to_end(tmp_path, capsys):
    from mdrc_rl.cli import main

    args = ["train-recovery", "--scenario", "grid2x2", "epochs=1", "logger=none", "progress=false",
            f"out_dir={tmp_path}", f"store={tmp_path / 'store'}", "embed_dim=16", "hidden_dim=32",
            "attention_dim=16", "heads=2"]  # fmt: skip
    assert main(args) == 0
    model = load_recovery(tmp_path / "grid2x2" / "mdrc__grid2x2.pt", features=("pressure", "running"))
    assert model.denoiser.embed_dim == 16
    def recordings():  # a recording is a city buffer: a folder beside its record
        return [p for p in (tmp_path / "store" / "trajectories").iterdir() if p.is_dir()]

    (recorded,) = recordings()
    assert load_training_data(recorded)["states"].shape[:3] == (1, 240, 4)
    assert recorded.name.startswith("grid2x2__advanced_max_pressure__seeds0--")
    stamp = recorded.stat().st_mtime_ns
    # The same recording settings reuse it; other seeds are another recording, never the old one.
    assert main([*args, "resume=true"]) == 0 and recorded.stat().st_mtime_ns == stamp
    assert main([*args, "collect_seeds=[1]", f"out_dir={tmp_path / 'other'}"]) == 0
    assert len(recordings()) == 2


# ------------------------------------------------------------------ defense configs and closed loop
def test_defense_factory(tmp_path):
    from mdrc_rl.transforms import SensorSanityCheck
    from mdrc_rl.transforms.defense_factory import (
        make_defense,
        noise_std_of,
        recovery_of,
        sanity_check_of,
    )

    path = save_recovery(small_model(), tmp_path / "m.pt")
    assert noise_std_of({"name": "gaussian", "scale": 3.5}) == 3.5
    assert noise_std_of({"name": "sensor_failure", "directions": ["W"]}) == 0.0
    d = make_defense({"name": "mdrc", "model": str(path), "steps": 2}, ("pressure", "running"), attack={"name": "mad", "scale": 4.0})
    assert isinstance(sanity_check_of(d), SensorSanityCheck)  # on by default, in front of the recovery
    assert recovery_of(d).noise_std == 4.0 and recovery_of(d).steps == 2
    bare = make_defense({"name": "mdrc", "model": str(path), "noise_std": "estimate", "sanity": False}, ("pressure", "running"))
    assert isinstance(bare, MDRCDefense) and bare.noise_std is None and sanity_check_of(bare) is None
    checked = make_defense({"name": "mdrc", "model": str(path), "sanity": ["negative"]}, ("pressure", "running"))
    assert sanity_check_of(checked).checks == ("negative",) and sanity_check_of(d).checks == ("absurd",)
    with pytest.raises(ValueError, match="sanity must be true, false or a list"):
        make_defense({"name": "mdrc", "model": str(path), "sanity": ["sometimes"]}, ("pressure", "running"))
    with pytest.raises(ValueError, match="sanity must be true, false or a list"):
        make_defense({"name": "mdrc", "model": str(path), "sanity": "yes"}, ("pressure", "running"))
    with pytest.raises(ValueError, match="unknown defense"):
        make_defense({"name": "magic"}, ("pressure", "running"))
    with pytest.raises(ValueError, match="got unknown"):
        make_defense({"name": "mdrc", "model": str(path), "temperature": 2}, ("pressure", "running"))
    with pytest.raises(ValueError, match="trained on features"):
        make_defense({"name": "mdrc", "model": str(path)}, ("queue",))
    kalman = make_defense({"name": "kalman", "model": str(path)}, ("pressure", "running"), attack={"name": "gaussian", "scale": 2.0})
    assert recovery_of(kalman).r == 4.0
    assert repr(recovery_of(make_defense({"name": "last_value"}, ("pressure", "running")))) == "LastValueHold()"


@pytest.mark.sumo
def test_closed_loop_with_attack_and_defense_reports_fidelity(grid2x2, tmp_path):
    from mdrc_rl.runs import run_episode

    path = save_recovery(small_model(), tmp_path / "m.pt")
    seen = []
    r = run_episode(grid2x2, "advanced_max_pressure", 0, attack={"name": "gaussian", "scale": 3.5},
                    defense={"name": "mdrc", "model": str(path)}, on_step=seen.append, progress=False,
                    episode_seconds=300)  # fmt: skip
    assert r["defense"] == "mdrc_m" and r["attack"] == "gaussian_3.5"
    assert r["received_mae"] == pytest.approx(3.5 * (2 / torch.pi) ** 0.5, rel=0.15)  # E|N(0, 3.5^2)|
    assert r["observed_mae"] > 0 and r["defense_seconds_per_decision"] > 0
    assert len(seen) == 20 and keys.RECOVERY_HISTORY in seen[0].keys(True)


# ------------------------------------------------------------------ baselines
def test_last_value_hold_and_kalman_baselines():
    from mdrc_rl.transforms.recovery_baselines import KalmanRecovery, LastValueHold

    hold = LastValueHold()
    env = TransformedEnv(MockSignalEnv(n_agents=2), hold)
    first = env.reset()
    assert torch.equal(first["agents", "observation"], first["agents", "observation_received"])
    # Mark channel 5 untrusted: it holds the value of the decision before.
    td = first.clone()
    td["agents", "sensor_mask"] = torch.ones(2, 12, dtype=torch.bool)
    td["agents", "sensor_mask"][:, 5] = False
    td["agents", "observation"] = td["agents", "observation"] + 100.0
    out = hold._call(td)
    assert torch.equal(out["agents", "observation"][:, 5], first["agents", "observation"][:, 5])
    assert torch.equal(out["agents", "observation"][:, 4], td["agents", "observation_received"][:, 4])

    # Kalman: on a constant signal with noise, the estimate converges to the constant.
    g = torch.Generator().manual_seed(0)
    kalman = KalmanRecovery(process_var=0.0, noise_var=4.0)
    truth = torch.full((3, 12, 2), 5.0)
    for _ in range(200):
        noisy = TensorDict({"agents": {"observation": truth + 2.0 * torch.randn(3, 12, 2, generator=g)}}, batch_size=())
        est = kalman._call(noisy)["agents", "observation"]
    assert (est - truth).abs().mean() < 0.3
    with pytest.raises(ValueError, match="noise_var > 0"):
        KalmanRecovery(0.1, 0.0)


def test_open_loop_fidelity_on_a_replayed_episode(tmp_path):
    from mdrc_rl.collectors import load_trajectories
    from mdrc_rl.studies.recovery_report import fidelity_run

    data = load_trajectories(mock_trajectories(tmp_path / "t.pt", steps=60))
    recovery = small_model()
    states = data["states"][0]
    change = ((states[1:] - states[:-1]) ** 2)[:, data["valid"]].mean()
    recovery.clean_change_ms.fill_(float(change) / float(recovery.scale) ** 2)  # as the trainer measures it
    model = save_recovery(recovery, tmp_path / "m.pt")
    attack = {"name": "gaussian", "scale": 2.0}
    none = fidelity_run(data, attack, {"name": "none"})
    assert none["observed_mae"] == pytest.approx(2.0 * (2 / torch.pi) ** 0.5, rel=0.1)
    kalman = fidelity_run(data, attack, {"name": "kalman", "model": str(model)})
    assert kalman["observed_mae"] < none["observed_mae"]
    assert kalman["received_mae"] == pytest.approx(none["observed_mae"])  # same recording, same noise
    masked = fidelity_run(data, {"name": "sensor_failure", "directions": ["N"]}, {"name": "last_value"})
    assert masked["observed_mae"] > 0


def test_recovery_behind_attacks_in_a_torchrl_collector():
    from torchrl.collectors import Collector

    base = MockSignalEnv(episode_decisions=6)
    recovery = MDRCDefense(small_model(), noise_std=3.5)
    env = TransformedEnv(base, Compose(GaussianNoiseAttack(3.5, seed=0), SensorFailureAttack(("S",)), recovery))
    collector = Collector(env, controller(base), frames_per_batch=8, total_frames=16, auto_register_policy_transforms=False)
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert len(batches) == 2
    batch = batches[1]
    assert batch["agents", "observation"].shape == (8, 4, 12, 2)
    for key in (keys.OBSERVATION_CLEAN, keys.OBSERVATION_RECEIVED, keys.RECOVERY_HISTORY, keys.SENSOR_MASK):
        assert key in batch.keys(True)
    assert not torch.equal(batch["agents", "observation"], batch["agents", "observation_received"])


@pytest.mark.sumo
def test_an_attacker_that_knows_the_defense_queries_it(grid2x2, tmp_path, monkeypatch):
    from mdrc_rl.runs import run_episode

    path = save_recovery(small_model(), tmp_path / "m.pt")
    calls = []
    original = MDRCRecovery.transform_state

    def spy(self, td):
        calls.append(td.batch_size)
        return original(self, td)

    monkeypatch.setattr(MDRCRecovery, "transform_state", spy)
    r = run_episode(grid2x2, "advanced_max_pressure", 0, progress=False, episode_seconds=150,
                    attack={"name": "mad", "scale": 4.0, "queries": 8, "rounds": 2, "knows_defense": True},
                    defense={"name": "mdrc", "model": str(path)})  # fmt: skip
    assert r["attack"] == "mad_4.0_q8r2_aware"
    assert torch.Size([4]) in calls  # candidate batches went through the defense
    with pytest.raises(ValueError, match="no defense was given"):
        run_episode(grid2x2, "advanced_max_pressure", 0, progress=False, episode_seconds=60,
                    attack={"name": "mad", "scale": 4.0, "knows_defense": True})  # fmt: skip


def test_fidelity_scores_the_failed_channels_on_their_own():
    from mdrc_rl.runs.episode import Fidelity

    clean = torch.ones(2, 12, 1)
    seen = clean.clone()
    seen[0, :3] = 3.0  # the failed sensors of intersection 0, filled in 2.0 off
    failed = torch.zeros(2, 12, dtype=torch.bool)
    failed[0, :3] = True
    agents = {"observation": seen, "observation_clean": clean, "valid": torch.ones(2, 12, dtype=torch.bool),
              "sensor_failed": failed}  # fmt: skip
    fidelity = Fidelity()
    fidelity.update(TensorDict({"agents": TensorDict(agents, batch_size=(2,))}, batch_size=()))
    out = fidelity.summary()
    assert out["masked_mae"] == pytest.approx(2.0) and out["observed_mae"] == pytest.approx(6.0 / 24)
    assert "masked_mae" not in Fidelity().summary()


def test_fidelity_measures_the_error_along_the_phase_in_force():
    from mdrc_rl.runs.episode import Fidelity
    from mdrc_rl.transforms import PhaseAwareAttack

    td = PhaseAwareAttack(4.0)(MockSignalEnv(n_agents=3).reset())
    fidelity = Fidelity()
    fidelity.update(td)
    out = fidelity.summary()
    assert out["received_phase_bias"] == pytest.approx(4.0)  # the hold pattern delivers its scale along the phase
    assert out["observed_mae"] == pytest.approx(4.0)
    plain = Fidelity()
    plain.update(td.exclude(("agents", "phase")))
    assert "observed_phase_bias" not in plain.summary()  # no phase bits, no phase-aligned error


def test_models_train_as_one_grid_and_a_worker_process_trains_the_weights_this_process_does(tmp_path, monkeypatch):
    """``train_models`` through the runner: two independent models at once on the local backend, each written by
    the driver as an artefact with its worker's machine; their weights equal those trained inline."""
    import json

    from mdrc_rl.diffusion.checkpoint import read_recovery
    from mdrc_rl.runs.runner import grid_settings
    from mdrc_rl.runs.store import ResultStore
    from mdrc_rl.studies import meta_models

    data = mock_trajectories(tmp_path / "traj.pt", steps=12)
    monkeypatch.setattr(meta_models, "city_recording", lambda store, city, seed, progress=True, collect=True: ({"city": city}, data))
    settings = {"epochs": 1, "buffer_per_intersection": 12, **SMALL}

    def jobs(store):
        return [meta_models.target_job(store, city, 100, settings, progress=False) for city in ("hangzhou_1", "jinan_1")]

    inline_store, local_store = ResultStore(tmp_path / "inline"), ResultStore(tmp_path / "local")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # what `mdrc` sets in its process, and the runner in each worker
    try:
        inline = meta_models.train_models(inline_store, jobs(inline_store), progress=False)
    finally:
        torch.set_num_threads(threads)
    with grid_settings("local", 2):
        local = meta_models.train_models(local_store, jobs(local_store), progress=False)
        assert meta_models.train_models(local_store, jobs(local_store), train=False) == local  # stored: nothing runs
    for a, b in zip(inline, local, strict=True):
        sa, sb = read_recovery(a)["state_dict"], read_recovery(b)["state_dict"]
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
        record = json.loads(b.with_suffix(".json").read_text())
        assert record["machine"]["torch_threads"] == 1 and record["result"]["train_seconds"] > 0
    assert local[0].name.startswith("target__hangzhou_1--") and local[1].name.startswith("target__jinan_1--")
    with pytest.raises(ValueError, match="is not in the model store"):
        meta_models.train_models(ResultStore(tmp_path / "empty"), jobs(ResultStore(tmp_path / "empty")), train=False)


def test_a_target_model_is_named_after_its_city_and_keyed_without_the_name(tmp_path, monkeypatch):
    from mdrc_rl.diffusion.checkpoint import read_recovery
    from mdrc_rl.runs.store import ResultStore
    from mdrc_rl.studies import meta_models

    data = mock_trajectories(tmp_path / "traj.pt", steps=12)
    monkeypatch.setattr(meta_models, "city_recording", lambda store, city, seed, progress=True, collect=True: ({"city": city}, data))
    store = ResultStore(tmp_path / "models")
    settings = {"epochs": 1, "buffer_per_intersection": 12, **SMALL}
    path = meta_models.target_model(store, "hangzhou_1", 100, settings, progress=False)
    assert read_recovery(path)["extra"]["config"]["name"] == "hangzhou_1"
    assert meta_models.target_model(store, "hangzhou_1", 100, settings, progress=False, train=False) == path
