"""The trainers sample their windows through TorchRL replay buffers and draw what they drew before.

Every trained model depends on the order of the draws from one generator (the batches, then
the loss's steps and noise), so the replay buffers must draw ``torch.randint`` per batch (with
replacement) or ``torch.randperm`` per pass (an epoch) and nothing else; and the four trainers
must train what they trained before they sampled through TorchRL (the reference numbers below
were taken from that code, commit 91822f0).
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from mdrc_rl import keys
from mdrc_rl.collectors.trajectories import FORMAT, save_trajectories
from mdrc_rl.collectors.windows import decision_windows
from mdrc_rl.trainers.fit import epoch_batches, random_batches

SIZES = [(10, 3), (12, 4), (5, 16), (1, 16)]  # a smaller last batch, an exact multiple, batch_size > n, one window


def indexed(n: int) -> TensorDict:
    return TensorDict({"i": torch.arange(n)}, batch_size=[n])


@pytest.mark.parametrize(("n", "batch_size"), SIZES)
def test_batches_with_replacement_are_torch_randint_from_the_shared_generator(n, batch_size):
    g, reference = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    for batch in random_batches(indexed(n), batch_size, 6, g):
        assert torch.equal(batch["i"], torch.randint(n, (min(batch_size, n),), generator=reference))
        assert torch.equal(torch.rand(3, generator=g), torch.rand(3, generator=reference))  # the loss's draws between batches
    assert torch.equal(torch.rand(3, generator=g), torch.rand(3, generator=reference))


@pytest.mark.parametrize(("n", "batch_size"), SIZES)
def test_an_epoch_is_one_torch_randperm_in_slices_and_nothing_more(n, batch_size):
    g, reference = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    got = []
    for batch in epoch_batches(indexed(n), batch_size, g):
        got.append(batch["i"])
        torch.rand(3, generator=g)  # the loss's draws between batches
    order = torch.randperm(n, generator=reference)
    expected = [order[i : i + batch_size] for i in range(0, n, batch_size)]
    for _ in expected:
        torch.rand(3, generator=reference)
    assert len(got) == math.ceil(n / batch_size) and all(torch.equal(a, b) for a, b in zip(got, expected, strict=True))
    # no permutation drawn ahead for a next pass: the generator is where the reference is
    assert torch.equal(torch.rand(3, generator=g), torch.rand(3, generator=reference))


def test_windows_never_cross_episodes_and_come_last_episode_first():
    e, t, n, length = 2, 7, 3, 4
    states = torch.arange(e * t * n * 12 * 1.0).view(e, t, n, 12, 1)
    phases = torch.nn.functional.one_hot(torch.arange(e * t * n).view(e, t, n) % 8, 8).float()
    windows = decision_windows({"states": states, "phases": phases, "valid": torch.ones(n, 12, dtype=torch.bool)}, length, 12)
    # 7 decisions of the last episode (4 starts), then 5 of the first (2 starts), intersection fastest
    starts = [(1, s) for s in range(4)] + [(0, 2 + s) for s in range(2)]
    assert windows.batch_size == (len(starts) * n,)
    for m, ((episode, start), node) in enumerate((s, node) for s in starts for node in range(n)):
        assert torch.equal(windows[keys.WINDOW_STATES][m], states[episode, start : start + length, node])
        assert torch.equal(windows[keys.WINDOW_PHASES][m], phases[episode, start : start + length, node])
    with pytest.raises(ValueError, match="no window of 8"):
        decision_windows({"states": states, "phases": phases, "valid": torch.ones(n, 12, dtype=torch.bool)}, 8, 7 + 5)


#: No validation split (every window trained on), as the trainers ran then; the meta-trainers save theta (no average).
TINY = {"embed_dim": 8, "hidden_dim": 16, "attention_dim": 8, "heads": 2, "diffusion_steps": 10,
        "buffer_per_intersection": 40, "logger": "none", "progress": False, "val_fraction": 0.0}  # fmt: skip


def city(path, name: str, level: float, seed: int) -> str:
    """2 episodes x 30 decisions x 3 intersections: 40 decisions give 66 windows (4 batches of 16 and 2)."""
    g = torch.Generator().manual_seed(seed)
    states = torch.poisson(torch.full((2, 30, 3, 12, 2), level), generator=g)
    phases = torch.nn.functional.one_hot(torch.randint(4, (2, 30, 3), generator=g), 8).float()
    valid = torch.ones(3, 12, dtype=torch.bool)
    valid[0, :3] = False
    data = {"format": FORMAT, "scenario": name, "controller": "synthetic", "seeds": [0, 1],
            "features": ["pressure", "running"], "states": states * valid.view(1, 1, 3, 12, 1), "phases": phases,
            "valid": valid}  # fmt: skip
    return str(save_trajectories(data, path / f"{name}.pt"))


def weight_sum(state: dict) -> float:
    return float(sum(v.double().abs().sum() for v in state.values() if v.is_floating_point()))


#: Taken from the trainers before they sampled through TorchRL (commit 91822f0), on this setup.
#: (the losses, the sum of |weights| of the trained model); a batch drawn otherwise changes both.
REFERENCE = {
    "recovery": ([1.0052640914916993, 1.0422961473464967], 295.6511706324545),
    "reptile": ([1.0209461212158204, 1.0308263778686524, 1.0300718069076538, 1.0148741841316222], 298.02050330835846),
    "pooled": ([1.0142602920532227, 1.0306744933128358], 298.21541763012647),
    "few_shot": ([1.015546202659607, 1.039258360862732, 0.9617475867271423, 1.018838882446289], 298.05270300649863),
}


def trained(tmp_path) -> dict:
    from mdrc_rl.configs.training import FewShotConfig, RecoveryTrainConfig, ReptileConfig
    from mdrc_rl.trainers.fewshot import FewShotFinetuner
    from mdrc_rl.trainers.pooled import PooledTrainer
    from mdrc_rl.trainers.recovery_trainer import RecoveryTrainer
    from mdrc_rl.trainers.reptile import ReptileTrainer

    a, b, c = city(tmp_path, "a", 2.0, 0), city(tmp_path, "b", 6.0, 1), city(tmp_path, "c", 12.0, 2)
    out = {}
    single = RecoveryTrainer(RecoveryTrainConfig(data=a, name="a", epochs=2, out_dir=str(tmp_path / "r"), **TINY))
    out["recovery"] = ([row["loss"] for row in single.train()], weight_sum(single.ema))
    meta = ReptileConfig(data=[a, b], meta_epochs=2, out_dir=str(tmp_path / "m"), ema_decay=0.0, **TINY)
    reptile = ReptileTrainer(meta)
    out["reptile"] = ([row[f"inner_loss/{x}"] for row in reptile.train() for x in "ab"], weight_sum(reptile.model.state_dict()))
    pooled = PooledTrainer(ReptileConfig(**{**meta.__dict__, "out_dir": str(tmp_path / "p")}))
    out["pooled"] = ([row["pooled_loss"] for row in pooled.train()], weight_sum(pooled.model.state_dict()))
    data = torch.load(c, weights_only=True)
    tuner = FewShotFinetuner(reptile.trained_model(), data, FewShotConfig(samples=12, steps=4, eval_seeds=[5]))
    adapted = tuner.finetune()  # 9 windows, batch_size 16
    out["few_shot"] = (list(tuner.losses), weight_sum(adapted.state_dict()))
    return out


def test_the_trainers_train_what_they_trained_before_torchrl_sampled_their_batches(tmp_path):
    got = trained(tmp_path)
    for name, (losses, weights) in REFERENCE.items():
        assert got[name][0] == pytest.approx(losses, rel=1e-4), name
        assert got[name][1] == pytest.approx(weights, rel=1e-5), name
