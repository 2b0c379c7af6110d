"""Training to convergence: the held-out split, the weight average, early stopping, exact resume, learning curves."""

from __future__ import annotations

import pytest
import torch

from mdrc_rl.collectors.trajectories import FORMAT, save_trajectories
from mdrc_rl.configs.training import FewShotConfig, RecoveryTrainConfig, ReptileConfig
from mdrc_rl.trainers.convergence import EarlyStopping, Validation, split_seed, validation_split
from mdrc_rl.trainers.fewshot import FewShotFinetuner
from mdrc_rl.trainers.pooled import PooledTrainer
from mdrc_rl.trainers.recovery_trainer import RecoveryTrainer
from mdrc_rl.trainers.reptile import ReptileTrainer

TINY = {"embed_dim": 8, "hidden_dim": 16, "attention_dim": 8, "heads": 2, "diffusion_steps": 10,
        "buffer_per_intersection": 60, "logger": "none", "progress": False}  # fmt: skip


def city_data(name: str, level: float, seed: int, episodes: int = 2, steps: int = 30) -> dict:
    """A synthetic city of 3 intersections; channel 0 of feature 1 encodes (episode, decision) as 1000 e + t."""
    g = torch.Generator().manual_seed(seed)
    states = torch.poisson(torch.full((episodes, steps, 3, 12, 2), level), generator=g)
    stamp = 1000.0 * torch.arange(episodes).view(-1, 1, 1) + torch.arange(steps).view(1, -1, 1)
    states[..., 0, 1] = stamp.expand(episodes, steps, 3)
    phases = torch.nn.functional.one_hot(torch.randint(4, (episodes, steps, 3), generator=g), 8).float()
    valid = torch.ones(3, 12, dtype=torch.bool)
    valid[0, 3:6] = False
    return {"format": FORMAT, "scenario": name, "controller": "synthetic", "seeds": list(range(episodes)),
            "features": ["pressure", "running"], "states": states * valid.view(1, 1, 3, 12, 1), "phases": phases,
            "valid": valid}  # fmt: skip


@pytest.fixture(autouse=True)
def _one_thread():
    """One thread, as the commands train: tiny models on a busy machine run many times faster so."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def sources(tmp_path):
    return [str(save_trajectories(city_data(n, lvl, s), tmp_path / f"{n}.pt")) for n, lvl, s in (("a", 2.0, 0), ("b", 6.0, 1))]


def decisions(windows) -> set[tuple[int, int]]:
    """(episode, decision) of every state of every window (from the stamp)."""
    stamps = windows["states"][:, :, 0, 1].long().flatten().tolist()
    return {(s // 1000, s % 1000) for s in stamps}


# ------------------------------------------------------------------ the split
def test_the_split_is_deterministic_disjoint_and_shares_no_decision():
    data = city_data("a", 3.0, 0, episodes=3, steps=40)
    train, val, info = validation_split(data, length=10, buffer=100, fraction=0.2, seed=split_seed(0, "a"))
    again = validation_split(data, length=10, buffer=100, fraction=0.2, seed=split_seed(0, "a"))
    assert torch.equal(train["states"], again[0]["states"]) and torch.equal(val["states"], again[1]["states"]) and info == again[2]
    assert not decisions(train) & decisions(val)  # no decision of a validation window is in a training window
    # one block per episode part of the buffer (40 + 40 + 20 decisions), ceil(0.2 * n) but at least one window long
    assert [[e, high - low] for e, low, high in info["val_decisions"]] == [[2, 10], [1, 10], [0, 10]]
    for e, low, high in info["val_decisions"]:
        assert {d for ep, d in decisions(val) if ep == e} == set(range(low, high))
    total = validation_split(data, 10, 100, 0.0, 0)[0].shape[0]
    assert sum(info["windows"].values()) == total and info["windows"]["val"] == val.shape[0]
    other = validation_split(data, 10, 100, 0.2, split_seed(1, "a"))[2]["val_decisions"]
    assert other != info["val_decisions"]  # another seed, another block
    with pytest.raises(ValueError, match="leaves 0 training"):
        validation_split(city_data("a", 3.0, 0, episodes=1, steps=12), 10, 12, 0.1, 0)


def test_trainers_hold_the_same_blocks_out_of_a_city_and_never_train_on_them(sources, tmp_path):
    single = RecoveryTrainer(RecoveryTrainConfig(data=sources[0], name="a", epochs=1, val_fraction=0.2, out_dir=str(tmp_path), **TINY))
    meta = ReptileTrainer(ReptileConfig(data=sources, val_fraction=0.2, out_dir=str(tmp_path), **TINY))
    flipped = ReptileTrainer(ReptileConfig(data=sources[::-1], val_fraction=0.2, out_dir=str(tmp_path), **TINY))
    assert single.convergence.splits["a"] == meta.convergence.splits["a"] == flipped.convergence.splits["a"]
    held = meta.convergence.validation.windows
    for train, val in zip(meta.windows, held, strict=True):
        assert not decisions(train) & decisions(val)
    assert decisions(single.windows) == decisions(meta.windows[0])
    own = ReptileTrainer(ReptileConfig(data=sources, meta_epochs=1, inner_steps=1, scaling="per_city", val_fraction=0.2,
                                       out_dir=str(tmp_path / "own"), **TINY))  # fmt: skip
    assert own.train()[0]["val/b/recovered_mae"] > 0  # scored in each city's own units
    off = ReptileTrainer(ReptileConfig(data=sources, val_fraction=0.0, out_dir=str(tmp_path), **TINY))
    assert off.convergence.validation is None and sum(w.shape[0] for w in off.windows) > sum(w.shape[0] for w in meta.windows)


# ------------------------------------------------------------------ the average
def test_reptiles_average_moves_one_minus_decay_to_the_k_toward_theta(sources, tmp_path):
    trainer = ReptileTrainer(ReptileConfig(data=sources, inner_steps=3, ema_decay=0.9, val_fraction=0.0, out_dir=str(tmp_path), **TINY))
    before = {k: v.clone() for k, v in trainer.ema.items()}
    row = trainer.meta_step()
    theta = trainer.model.state_dict()
    weight = 1 - 0.9 ** row["steps"]
    assert row["steps"] == 6
    for k, v in before.items():
        if v.is_floating_point():
            assert torch.allclose(trainer.ema[k], v + weight * (theta[k] - v), atol=1e-7), k
    exact = ReptileTrainer(ReptileConfig(data=sources, inner_steps=3, ema_decay=0.0, val_fraction=0.0, out_dir=str(tmp_path), **TINY))
    exact.meta_step()
    assert all(torch.equal(v, exact.model.state_dict()[k]) for k, v in exact.trained_model().state_dict().items())


def test_pooled_and_few_shot_average_every_step(sources, tmp_path):
    pooled = PooledTrainer(ReptileConfig(data=sources, inner_steps=2, ema_decay=0.5, val_fraction=0.0, out_dir=str(tmp_path), **TINY))
    start = {k: v.clone() for k, v in pooled.ema.items()}
    pooled.meta_step()
    moved = [k for k, v in pooled.ema.items() if v.is_floating_point() and not torch.equal(v, start[k])]
    lagging = [k for k in moved if not torch.equal(pooled.ema[k], pooled.model.state_dict()[k])]
    assert moved and lagging  # it moved, and it is not the trained weights
    data = city_data("c", 4.0, 3)
    base = pooled.trained_model()
    tuner = FewShotFinetuner(base, data, FewShotConfig(samples=20, steps=4, ema_decay=0.5, eval_seeds=[5]))
    adapted = tuner.finetune()
    plain = FewShotFinetuner(base, data, FewShotConfig(samples=20, steps=4, eval_seeds=[5])).finetune()
    assert tuner.losses and not all(torch.equal(v, plain.state_dict()[k]) for k, v in adapted.state_dict().items())


# ------------------------------------------------------------------ early stopping
def test_early_stopping_stops_at_the_right_validation_of_a_scripted_sequence():
    stop = EarlyStopping(patience=3, min_delta=0.1)
    script = [5.0, 4.0, 3.95, 3.0, 3.5, 2.95, 3.1]  # 3.95 and 2.95 are within min_delta of the best
    flags = [stop.update(m, r, {"w": torch.tensor(m)}) for r, m in enumerate(script, 1)]
    assert flags == [False, False, False, False, False, False, True] and stop.best_round == 4 and stop.bad == 3
    never = EarlyStopping(patience=None, min_delta=0.0)
    assert not any(never.update(m, r, {}) for r, m in enumerate([1.0, 2.0, 3.0, 4.0], 1)) and never.best_round == 1


def test_the_trainer_stops_on_patience_and_saves_the_best_average(sources, tmp_path, monkeypatch):
    script = iter([3.0, 2.0, 2.5, 2.4, 9.9])  # best at epoch 4 (val_every 2), then two without improvement
    seen = {}

    def scripted(self, model):
        seen[len(seen) + 1] = {k: v.clone() for k, v in model.state_dict().items()}
        return {"val/loss": 0.0, "val/noisy_mae": 0.0, "val/recovered_mae": next(script)}

    monkeypatch.setattr(Validation, "metrics", scripted)
    cfg = RecoveryTrainConfig(data=sources[0], name="a", epochs=40, val_every=2, patience=2, out_dir=str(tmp_path), **TINY)
    trainer = RecoveryTrainer(cfg)
    rows = trainer.train()
    assert trainer.epoch == 8 and [r["epoch"] for r in rows if "val/recovered_mae" in r] == [2, 4, 6, 8]
    assert all(torch.equal(v, seen[2][k]) for k, v in trainer.trained_model().state_dict().items())  # epoch 4's average
    prov = trainer.provenance()["convergence"]
    assert prov["best_round"] == 4 and prov["best"] == 2.0 and prov["stopped"].startswith("patience: 2 validations")
    assert rows[-1]["grad_steps"] == 8 * -(-trainer._scaled.shape[0] // 16)  # 8 epochs of ceil(windows / batch) steps
    # a resumed run that had stopped trains no more
    again = RecoveryTrainer(cfg)
    again.train(resume=True)
    assert again.epoch == 8 and again.convergence.stopping.best_round == 4


# ------------------------------------------------------------------ exact resume
_CHILD = """
import sys
from mdrc_rl.trainers.reptile import ReptileConfig, ReptileTrainer
cfg = ReptileConfig(data=sys.argv[1].split(","), meta_epochs=10_000, inner_steps=2, val_fraction=0.2, patience=10_000,
                    ema_decay=0.9, out_dir=sys.argv[2], **eval(sys.argv[3]))
ReptileTrainer(cfg).train(resume=True)
"""


def test_kill_9_and_resume_restore_the_average_best_state_and_patience_exactly(sources, tmp_path):
    from test_reptile import run_until_killed

    run, straight = tmp_path / "killed", tmp_path / "straight"
    done = run_until_killed(_CHILD, [",".join(sources), str(run), repr(TINY)], run / "meta" / "training_state.pt", 2)
    settings = {"inner_steps": 2, "val_fraction": 0.2, "patience": 10_000, "ema_decay": 0.9, **TINY}
    resumed = ReptileTrainer(ReptileConfig(data=sources, meta_epochs=done + 2, out_dir=str(run), **settings))
    resumed.train(resume=True)
    plain = ReptileTrainer(ReptileConfig(data=sources, meta_epochs=done + 2, out_dir=str(straight), **settings))
    plain.train()
    for got, want in ((resumed.model.state_dict(), plain.model.state_dict()), (resumed.ema, plain.ema),
                      (resumed.convergence.stopping.best_state, plain.convergence.stopping.best_state)):  # fmt: skip
        assert all(torch.equal(got[k], v) for k, v in want.items())
    a, b = resumed.convergence.stopping, plain.convergence.stopping
    assert (a.best, a.best_round, a.bad) == (b.best, b.best_round, b.bad)
    assert resumed.convergence.grad_steps == plain.convergence.grad_steps
    val = [{k: v for k, v in r.items() if k.startswith("val/") and "seconds" not in k} for r in resumed.history]
    assert val == [{k: v for k, v in r.items() if k.startswith("val/") and "seconds" not in k} for r in plain.history]
    assert set(val[-1]) >= {"val/a/recovered_mae", "val/b/loss", "val/recovered_mae", "val/loss"}


# ------------------------------------------------------------------ commands, provenance, curves
def test_the_commands_take_the_settings_and_the_model_records_the_split_and_the_stop(sources, tmp_path):
    from mdrc_rl.cli import main
    from mdrc_rl.diffusion.checkpoint import read_recovery
    from mdrc_rl.studies.learning_curves import learning_curves

    tiny = [f"{k}={v}" for k, v in TINY.items()]
    args = ["meta-train", "--sources", *sources, "meta_epochs=3", "inner_steps=2", f"out_dir={tmp_path / 'meta'}",
            "--name", "ab", "--val-fraction", "0.2", "--patience", "5", "val_metric=loss", "ema_decay=0.9", *tiny]  # fmt: skip
    assert main(args) == 0
    extra = read_recovery(tmp_path / "meta" / "ab" / "mdrc__ab.pt")["extra"]
    conv = extra["convergence"]
    assert conv["metric"] == "val/loss" and 1 <= conv["best_round"] <= 3 and conv["stopped"].startswith("meta_epochs: the budget")
    assert set(conv["split"]) == {"a", "b"} and conv["split"]["a"]["windows"]["val"] > 0 and conv["ema_decay"] == 0.9
    rows = extra["history"]
    assert all({"grad_steps", "seconds", "train_loss", "val/recovered_mae", "val/a/loss"} <= set(r) for r in rows)
    assert [r["grad_steps"] for r in rows] == [4, 8, 12]
    for method in ("pooled", "fomaml"):
        other = ["meta-train", "--sources", *sources, "--method", method, "meta_epochs=2", "inner_steps=2",
                 f"out_dir={tmp_path / 'meta'}", "--name", method, *tiny]  # fmt: skip
        assert main(other) == 0
        made = read_recovery(tmp_path / "meta" / method / f"mdrc__{method}.pt")["extra"]
        assert made["source"]["method"] == method and made["convergence"]["split"]["b"]["fraction"] == 0.1
    assert main([*other, "--method", "maml", "--name", "maml"]) == 2 and not (tmp_path / "meta" / "maml").exists()
    out = tmp_path / "adapted.pt"
    assert main(["finetune", "--model", str(tmp_path / "meta" / "ab" / "mdrc__ab.pt"), "scenario.name=a", f"data={sources[0]}",
                 "--samples", "30", "steps=4", "val_every=2", "val_fraction=0.34", "eval_seeds=[5]", "--out", str(out),
                 "--quiet"]) == 0  # fmt: skip
    adapted = read_recovery(out)["extra"]
    assert adapted["convergence"]["best_round"] in (2, 4) and [r["step"] for r in adapted["history"]] == [2, 4]
    png = learning_curves({"reptile": tmp_path / "meta" / "ab" / "mdrc__ab.pt", "rows": rows}, tmp_path / "curves.png")
    assert png.stat().st_size > 1000
    with pytest.raises(ValueError, match="no 'val/x'"):
        learning_curves({"reptile": rows}, tmp_path / "x.png", metric="val/x")



# ------------------------------------------------------------------ first-order MAML
def test_fomaml_takes_one_outer_adam_step_along_the_mean_query_gradient_and_resumes_exactly(sources, tmp_path):
    from mdrc_rl.trainers.fomaml import FOMAMLTrainer

    settings = {"inner_steps": 2, "lr": 1e-3, "val_fraction": 0.0, "ema_decay": 0.0, **TINY}
    trainer = FOMAMLTrainer(ReptileConfig(data=sources, out_dir=str(tmp_path / "f"), **settings))
    theta = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    grads = [trainer.inner_loop(i, theta)[0] for i in range(2)]  # what the meta-step will compute
    trainer.model.load_state_dict(theta)
    row = trainer.meta_step()
    after = trainer.model.state_dict()
    for name, _ in trainer.model.denoiser.named_parameters():
        g = torch.stack([q[name] for q in grads]).mean(0)
        expected = theta[f"denoiser.{name}"] - 1e-3 * g / (g.abs() + 1e-8)  # Adam's first step: lr * m / (sqrt(v) + eps)
        assert torch.allclose(after[f"denoiser.{name}"], expected, atol=1e-6), name
    assert row["steps"] == 2 * (2 + 1) and trainer.provenance()["source"]["method"] == "fomaml"
    cfg = ReptileConfig(data=sources, meta_epochs=3, out_dir=str(tmp_path / "g"), **{**settings, "val_fraction": 0.2})
    FOMAMLTrainer(ReptileConfig(**{**cfg.__dict__, "meta_epochs": 2})).train()
    resumed, plain = FOMAMLTrainer(cfg), FOMAMLTrainer(ReptileConfig(**{**cfg.__dict__, "out_dir": str(tmp_path / "h")}))
    resumed.train(resume=True)
    plain.train()
    assert all(torch.equal(v, plain.model.state_dict()[k]) for k, v in resumed.model.state_dict().items())
    assert resumed.convergence.stopping.best_round == plain.convergence.stopping.best_round
