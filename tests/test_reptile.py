"""Reptile meta-training: the update rule, city separation, exact resume after kill -9."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from mdrc_rl.collectors.trajectories import FORMAT, save_trajectories
from mdrc_rl.trainers.checkpointing import load_training_state
from mdrc_rl.trainers.reptile import ReptileConfig, ReptileTrainer, reptile_update

TINY = {"embed_dim": 8, "hidden_dim": 16, "attention_dim": 8, "heads": 2, "diffusion_steps": 10,
        "buffer_per_intersection": 40, "logger": "none", "progress": False}  # fmt: skip


def city(path, name: str, level: float, seed: int):
    """A synthetic city: 2 episodes x 30 decisions x 3 intersections, counts around ``level``."""
    g = torch.Generator().manual_seed(seed)
    states = torch.poisson(torch.full((2, 30, 3, 12, 2), level), generator=g)
    phases = torch.nn.functional.one_hot(torch.randint(4, (2, 30, 3), generator=g), 8).float()
    valid = torch.ones(3, 12, dtype=torch.bool)
    valid[0, :3] = False
    states = states * valid.view(1, 1, 3, 12, 1)
    data = {"format": FORMAT, "scenario": name, "controller": "synthetic", "seeds": [0, 1],
            "features": ["pressure", "running"], "states": states, "phases": phases, "valid": valid}  # fmt: skip
    return str(save_trajectories(data, path / f"{name}.pt"))


@pytest.fixture
def sources(tmp_path):
    return [city(tmp_path, "a", 2.0, 0), city(tmp_path, "b", 6.0, 1), city(tmp_path, "c", 12.0, 2)]


def test_reptile_update_moves_theta_mu_toward_the_mean():
    theta = {"w": torch.tensor([0.0, 1.0]), "n": torch.tensor(3)}
    phis = [{"w": torch.tensor([2.0, 1.0]), "n": torch.tensor(9)}, {"w": torch.tensor([4.0, 5.0]), "n": torch.tensor(9)}]
    new = reptile_update(theta, phis, 0.1)
    assert torch.allclose(new["w"], torch.tensor([0.3, 1.2])) and int(new["n"]) == 3


def test_a_meta_step_is_exactly_mu_times_the_mean_adaptation(sources, tmp_path):
    trainer = ReptileTrainer(ReptileConfig(data=sources, inner_steps=3, meta_step=0.1, out_dir=str(tmp_path), **TINY))
    theta = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    phis = [trainer.inner_loop(i, theta)[0] for i in range(3)]  # what the meta-step will compute
    trainer.model.load_state_dict(theta)
    row = trainer.meta_step()
    after = trainer.model.state_dict()
    for key, value in theta.items():
        if value.is_floating_point():
            expected = value + 0.1 * torch.stack([p[key] - value for p in phis]).mean(0)
            assert torch.allclose(after[key], expected, atol=1e-7), key
    assert row["meta_step_norm"] > 0 and set(row) >= {"inner_loss/a", "inner_loss/b", "inner_loss/c"}


def test_each_city_adapts_on_its_own_windows_only(sources, tmp_path):
    trainer = ReptileTrainer(ReptileConfig(data=sources, inner_steps=1, out_dir=str(tmp_path), **TINY))
    assert trainer.cities == ["a", "b", "c"]
    # One shared scaling; each city's windows keep their own level (a's ~2, c's ~12).
    levels = [float((s * trainer.model.scale + trainer.model.feature_mean)[v.view(-1, 1, 12).expand_as(s[..., 0])].mean())
              for s, v in ((w["states"], w["valid"]) for w in trainer._scaled)]  # fmt: skip
    assert levels[0] < levels[1] < levels[2]
    with pytest.raises(ValueError, match="another city"):
        ReptileTrainer(ReptileConfig(data=[sources[0], sources[0]], out_dir=str(tmp_path), **TINY))


def test_held_out_fidelity_is_logged_and_the_model_loads(sources, tmp_path):
    from mdrc_rl.diffusion.checkpoint import load_recovery, save_recovery

    cfg = ReptileConfig(data=sources[:2], held_out=sources[2], meta_epochs=2, inner_steps=2, out_dir=str(tmp_path), **TINY)
    trainer = ReptileTrainer(cfg)
    rows = trainer.train()
    assert len(rows) == 2 and rows[-1]["held_out/city"] == "c" and rows[-1]["held_out/recovered_mae"] > 0
    path = save_recovery(trainer.trained_model(), tmp_path / "meta.pt", trainer.provenance())
    model = load_recovery(path)
    assert torch.equal(model.state_dict()["scale"], trainer.model.state_dict()["scale"])
    with pytest.raises(ValueError, match="also a source"):
        ReptileTrainer(ReptileConfig(data=sources, held_out=sources[2], out_dir=str(tmp_path), **TINY))


_CHILD = """
import sys
from mdrc_rl.trainers.reptile import ReptileConfig, ReptileTrainer
cfg = ReptileConfig(data=sys.argv[1].split(","), meta_epochs=10_000, inner_steps=2, out_dir=sys.argv[2], **eval(sys.argv[3]))
ReptileTrainer(cfg).train(resume=True)
"""


def run_until_killed(code: str, args: list[str], state, rounds: int) -> int:
    """Run ``code`` in a child; kill -9 it once its checkpoint ``state`` holds ``rounds`` rounds; the rounds it saved.

    The child computes with this process's number of threads (the commands set 1), as a
    float sum over other threads may round otherwise and the runs compared would differ.
    """
    code = f"import torch\ntorch.set_num_threads({torch.get_num_threads()})\n{code}"
    child = subprocess.Popen([sys.executable, "-c", code, *args], env={**os.environ, "PYTHONHASHSEED": "0"})
    deadline = time.time() + 120
    while time.time() < deadline and not (state.exists() and load_training_state(state)["round"] >= rounds):
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait()
    done = load_training_state(state)["round"]
    assert done >= rounds
    return done


def test_resume_after_kill_9_equals_an_uninterrupted_run(sources, tmp_path):
    run, straight = tmp_path / "killed", tmp_path / "straight"
    done = run_until_killed(_CHILD, [",".join(sources), str(run), repr(TINY)], run / "meta" / "training_state.pt", 2)
    target = done + 2
    resumed = ReptileTrainer(ReptileConfig(data=sources, meta_epochs=target, inner_steps=2, out_dir=str(run), **TINY))
    resumed.train(resume=True)
    plain = ReptileTrainer(ReptileConfig(data=sources, meta_epochs=target, inner_steps=2, out_dir=str(straight), **TINY))
    plain.train()
    for key, value in plain.model.state_dict().items():
        assert torch.equal(resumed.model.state_dict()[key], value), key
    assert [r["meta_step_norm"] for r in resumed.history] == [r["meta_step_norm"] for r in plain.history]


# ------------------------------------------------------------------ few-shot
def test_few_shot_uses_k_decisions_of_a_non_evaluation_seed(sources, tmp_path):
    from mdrc_rl.collectors import load_trajectories
    from mdrc_rl.trainers.fewshot import FewShotConfig, FewShotFinetuner

    meta = ReptileTrainer(ReptileConfig(data=sources[:2], meta_epochs=1, inner_steps=2, out_dir=str(tmp_path), **TINY))
    meta.train()
    theta = meta.trained_model()
    target = load_trajectories(sources[2])  # seeds [0, 1]: episode 1 is seed 1
    with pytest.raises(ValueError, match="seed 1, an evaluation seed"):
        FewShotFinetuner(theta, target, FewShotConfig(samples=20, episode=1, eval_seeds=[1, 2]))
    cfg = FewShotConfig(samples=20, start=5, episode=1, steps=5, eval_seeds=[2, 3])
    tuner = FewShotFinetuner(theta, target, cfg)
    assert tuner._scaled.shape[0] == (20 - 10 + 1) * 3 and cfg.minutes == 5.0
    assert torch.equal(tuner.samples["states"][0], target["states"][1, 5:25])
    adapted = tuner.finetune()
    changed = [k for k, v in adapted.state_dict().items() if not torch.equal(v, theta.state_dict()[k])]
    assert changed and all(k.startswith("denoiser.") for k in changed)  # the scaling stays theta's
    assert tuner.provenance()["few_shot"] == {"city": "c", "seed": 1, "decisions": [5, 25], "minutes": 5.0, "windows": 33}
    untouched = FewShotFinetuner(theta, target, FewShotConfig(samples=20, steps=0, episode=1, eval_seeds=[])).finetune()
    assert all(torch.equal(v, theta.state_dict()[k]) for k, v in untouched.state_dict().items())


def test_meta_train_and_finetune_commands(sources, tmp_path):
    from mdrc_rl.cli import main
    from mdrc_rl.diffusion.checkpoint import load_recovery, read_recovery
    from mdrc_rl.transforms import MDRCDefense

    tiny = [f"{k}={v}" for k, v in TINY.items()]
    args = ["meta-train", "--sources", *sources[:2], "--held-out", sources[2], "meta_epochs=2", "inner_steps=2",
            f"out_dir={tmp_path / 'meta'}", "--name", "ab", *tiny]  # fmt: skip
    assert main(args) == 0
    path = tmp_path / "meta" / "ab" / "mdrc__ab.pt"
    extra = read_recovery(path)["extra"]
    assert extra["source"]["cities"] == ["a", "b"] and extra["meta_epochs_trained"] == 2
    assert main(args) == 2  # a second run into the same folder needs --resume
    assert main([*args, "--resume", "meta_epochs=3"]) == 0 and read_recovery(path)["extra"]["meta_epochs_trained"] == 3
    out = tmp_path / "adapted.pt"
    with pytest.warns(UserWarning, match="few-shot on 12 decisions"):  # measured to hurt: the user is told
        assert main(["finetune", "--model", str(path), "scenario.name=c", f"data={sources[2]}", "--samples", "12",
                     "steps=3", "eval_seeds=[5]", "--out", str(out), "--quiet"]) == 0  # fmt: skip
    adapted = read_recovery(out)["extra"]
    assert adapted["few_shot"]["city"] == "c" and adapted["adapted_from"] == str(path)
    assert isinstance(MDRCDefense(load_recovery(out), noise_std=3.5), MDRCDefense)
    assert main(["finetune", "--model", str(path), "scenario.name=c", f"data={sources[2]}", "--out", str(out), "--quiet"]) == 2


def test_pooled_baseline_spends_reptiles_gradient_steps(sources, tmp_path):
    from mdrc_rl.trainers.pooled import PooledTrainer

    cfg = ReptileConfig(data=sources, meta_epochs=2, out_dir=str(tmp_path), **TINY)
    pooled, reptile = PooledTrainer(cfg), ReptileTrainer(cfg)
    assert pooled.steps_per_epoch == sum(-(-s.shape[0] // 16) for s in reptile._scaled)
    start, other = pooled.model.state_dict(), reptile.model.state_dict()
    assert all(torch.equal(v, other[k]) for k, v in start.items())  # same initial weights and scaling
    rows = pooled.train()
    assert [r["steps"] for r in rows] == [pooled.steps_per_epoch] * 2
    assert pooled.provenance()["source"]["method"] == "pooled"


def test_per_city_scaling_scales_each_source_by_its_own_statistics(sources, tmp_path):
    from mdrc_rl.trainers.windows import rescaled

    shared = ReptileTrainer(ReptileConfig(data=sources, inner_steps=1, out_dir=str(tmp_path), **TINY))
    own = ReptileTrainer(ReptileConfig(data=sources, inner_steps=1, scaling="per_city", out_dir=str(tmp_path), **TINY))
    # The stored (default) scaling is the pooled one either way.
    assert torch.equal(shared.model.feature_mean, own.model.feature_mean) and float(shared.model.scale) == float(own.model.scale)

    def centre(scaled, valid):
        mask = valid.view(-1, 1, 12, 1).expand_as(scaled)
        return float(scaled[mask].mean()), float(scaled[mask].std())

    shared_stats = [centre(w["states"], w["valid"]) for w in shared._scaled]
    own_stats = [centre(w["states"], w["valid"]) for w in own._scaled]
    assert shared_stats[0][0] < -0.5 < 0.5 < shared_stats[2][0]  # levels 2 and 12 sit apart in shared units
    assert all(abs(m) < 0.05 and abs(sd - 1.0) < 0.1 for m, sd in own_stats)  # each city centred, unit spread
    assert own._clips[0] != own._clips[2] and own._clip == max(own._clips)
    assert own.provenance()["source"]["scaling"] == "per_city"
    # Rescaling on a city's windows gives the model that city's units and leaves the original alone.
    before = float(own.model.scale)
    model = rescaled(own.model, own.windows[2])
    assert float(own.model.scale) == before and torch.allclose(model.to_model(own.windows[2]["states"])[..., 0].mean(),
                                                               torch.tensor(0.0), atol=0.3)  # fmt: skip
    with pytest.raises(ValueError, match="scaling must be one of"):
        ReptileConfig(data=sources, scaling="stream")


def test_balanced_scaling_is_not_set_by_one_jammed_source(tmp_path):
    """Two light cities and one ten times as loaded: the pooled scaling follows the jam, the balanced one the median city."""
    from mdrc_rl.trainers.recovery_trainer import data_scaling

    data = [city(tmp_path, "a", 2.0, 0), city(tmp_path, "b", 2.5, 1), city(tmp_path, "jam", 40.0, 2)]
    pooled = ReptileTrainer(ReptileConfig(data=data, inner_steps=1, out_dir=str(tmp_path), **TINY))
    balanced = ReptileTrainer(ReptileConfig(data=data, inner_steps=1, scaling="balanced", out_dir=str(tmp_path), **TINY))
    own = [data_scaling(w["states"], w["valid"]) for w in balanced.windows]
    median = sorted(s["scale"] for s in own)[1]
    assert float(balanced.model.scale) == pytest.approx(median, rel=1e-6)
    assert float(pooled.model.scale) > 3 * float(balanced.model.scale)  # the jam sets the pooled units
    assert torch.allclose(balanced.model.feature_mean, torch.stack([s["mean"] for s in own]).median(0).values)
    assert balanced.provenance()["source"]["scaling"] == "balanced"
    with pytest.raises(ValueError, match="scaling must be one of"):
        ReptileConfig(data=data, scaling="median")


def test_a_fixed_scale_sets_the_units_and_keeps_the_rule_s_means(tmp_path):
    """``scale=`` fixes the model's unit in vehicles; the means stay those of ``scaling``; the model records it."""
    data = [city(tmp_path, "a", 2.0, 0), city(tmp_path, "b", 2.5, 1), city(tmp_path, "jam", 40.0, 2)]
    measured = ReptileTrainer(ReptileConfig(data=data, inner_steps=1, scaling="balanced", out_dir=str(tmp_path), **TINY))
    fixed = ReptileTrainer(ReptileConfig(data=data, inner_steps=1, scaling="balanced", scale=0.88, out_dir=str(tmp_path),
                                         **TINY))  # fmt: skip
    assert float(fixed.model.scale) == pytest.approx(0.88)
    assert float(measured.model.scale) != pytest.approx(0.88)
    assert torch.equal(fixed.model.feature_mean, measured.model.feature_mean)
    z = fixed.model.to_model(fixed.windows[0]["states"])  # the trained-on windows are in the fixed units
    assert torch.allclose(z, (fixed.windows[0]["states"] - fixed.model.feature_mean) / 0.88, atol=1e-5)
    assert fixed.provenance()["source"]["scale"] == 0.88 and measured.provenance()["source"]["scale"] is None
    for bad in (0.0, -1.0, "1", True, float("nan")):
        with pytest.raises(ValueError, match="scale must be a number of vehicles"):
            ReptileConfig(data=data, scale=bad)
    with pytest.raises(ValueError, match="cannot be given with scaling='per_city'"):
        ReptileConfig(data=data, scale=1.0, scaling="per_city")
