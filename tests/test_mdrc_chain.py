"""MDRC as composed transforms (issue 23, item 5): history, checks, recovery, trust box, recorder.

The defense config builds the chain; the same stages composed by hand give the same outputs;
each stage does its one thing (the checks write the sensor mask and what the box holds, the
box projects, the recorder alone changes the history); the recovery alone refuses to run in
an env without a history to condition on.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import Compose, TransformedEnv

from mdrc_rl import keys
from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import (
    ConsistencyCheck,
    GaussianNoiseAttack,
    MDRCDefense,
    MDRCRecovery,
    RecordRecovered,
    RecoveryHistory,
    SensorSanityCheck,
    StuckZeroCheck,
    TrustBox,
)
from mdrc_rl.transforms.defense_factory import make_defense, recovery_of, sanity_check_of

FEATURES = ("pressure", "running")


def tiny_model() -> DiffusionRecovery:
    torch.manual_seed(0)
    net = ConditionalDenoiser(n_features=2, embed_dim=16, hidden_dim=32, attention_dim=16, heads=2)
    return DiffusionRecovery(net, FEATURES, scale=3.0).eval()


def run(transform, decisions: int = 4) -> list[torch.Tensor]:
    env = TransformedEnv(MockSignalEnv(n_agents=3, seed=1), Compose(GaussianNoiseAttack(2.0, seed=0), transform))
    td, seen = env.reset(), []
    for _ in range(decisions):
        seen.append(td[keys.OBSERVATION].clone())
        td[keys.ACTION] = torch.zeros(3, dtype=torch.int64)
        td = env.step(td)[keys.NEXT]
    return seen


def test_the_defense_config_builds_the_chain_in_order(tmp_path):
    from mdrc_rl.transforms import save_recovery

    path = save_recovery(tiny_model(), tmp_path / "m.pt")
    cfg = {"name": "mdrc", "model": str(path), "noise_std": "estimate", "stuck_zero": 1.0, "consistency": 3.0,
           "trust_radius": 4.0, "warm_start": "empty"}  # fmt: skip
    defense = make_defense(cfg, FEATURES)
    assert isinstance(sanity_check_of(defense), SensorSanityCheck)
    chain = recovery_of(defense)
    assert [type(t) for t in chain] == [RecoveryHistory, StuckZeroCheck, ConsistencyCheck, MDRCRecovery, TrustBox, RecordRecovered]
    assert (chain.stuck_zero, chain.consistency, chain.trust_radius, chain.warm_start) == (1.0, 3.0, 4.0, "empty")
    assert chain[2].generator is chain.recovery.generator  # the forecast continues the recovery's stream
    plain = recovery_of(make_defense({"name": "mdrc", "model": str(path), "sanity": False}, FEATURES))
    assert [type(t) for t in plain] == [RecoveryHistory, MDRCRecovery, RecordRecovered]  # off options add no stage


def test_the_same_stages_composed_by_hand_give_the_same_outputs():
    model = tiny_model()
    built = run(MDRCDefense(model, noise_std=2.0, steps=2, consistency=2.5, trust_radius=2.0, warm_start="empty", seed=3))
    core = MDRCRecovery(model, noise_std=2.0, steps=2, seed=3)
    history = RecoveryHistory(model.history, "empty")
    by_hand = Compose(history, ConsistencyCheck(model, 2.5, core.generator, repaint_steps=core.repaint_steps,
                                                resamples=core.resamples), core, TrustBox(2.0), history.recorder())  # fmt: skip
    assert all(torch.equal(a, b) for a, b in zip(built, run(by_hand), strict=True))


def test_the_recovery_alone_in_an_env_asks_for_its_history():
    env = TransformedEnv(MockSignalEnv(), MDRCRecovery(tiny_model(), noise_std=1.0))
    with pytest.raises(KeyError, match="MDRCDefense"):
        env.reset()


def test_the_checks_write_the_mask_and_what_the_box_holds():
    model = tiny_model()
    td = MockSignalEnv(n_agents=2).reset()
    history = torch.full((2, model.history, 12, 2), 2.0)
    obs = history[:, -1].clone()
    obs[0, 4] = 0.0  # a busy channel gone to 0
    obs[1, 6] += 50.0  # a reading no forecast agrees with
    td.set(keys.OBSERVATION, obs).set(keys.RECOVERY_HISTORY, history)
    out = StuckZeroCheck(1.0)(td.clone())
    assert not bool(out[keys.SENSOR_MASK][0, 4]) and int((~out[keys.SENSOR_MASK]).sum()) == 1
    boxed = ConsistencyCheck(model, 10.0, torch.Generator().manual_seed(0))(td.clone())
    assert not bool(boxed[keys.SENSOR_MASK][1, 6]) and bool(boxed[keys.HELD_TO_READING][1, 6])  # inpainted, still held
    dropped = ConsistencyCheck(model, 10.0, torch.Generator().manual_seed(0), inconsistent="dropped")(td.clone())
    assert not bool(dropped[keys.SENSOR_MASK][1, 6]) and not bool(dropped[keys.HELD_TO_READING][1, 6])


def test_the_box_projects_only_what_it_holds_and_counts_only_in_an_env():
    td = MockSignalEnv(n_agents=1).reset()
    reading = torch.zeros(1, 12, 2)
    held = torch.ones(1, 12, dtype=torch.bool)
    held[0, 0] = False
    td.set(keys.OBSERVATION, torch.full((1, 12, 2), 9.0)).set(keys.OBSERVATION_RECEIVED, reading).set(keys.HELD_TO_READING, held)
    box = TrustBox(1.5)
    out = box(td)[keys.OBSERVATION]
    assert float(out[0, 0].min()) == 9.0 and float(out[0, 1:].max()) == 1.5
    assert box.stats == {"trust_clamped": 0}  # a direct call counts nothing
    with pytest.raises(ValueError, match="trust_radius must be a number > 0"):
        TrustBox(0.0)


def test_only_the_recorder_changes_the_history_and_direct_calls_never_do():
    model = tiny_model()
    defense = MDRCDefense(model, noise_std=1.0, steps=2, trust_radius=0.5)
    env = TransformedEnv(MockSignalEnv(n_agents=2), defense)
    td = env.rollout(3)[-1][keys.NEXT]
    fifo = defense._fifo.clone()
    assert torch.equal(fifo[:, -1], td[keys.OBSERVATION])  # the boxed output is what the history keeps
    defense(td.clone().exclude(keys.RECOVERY_HISTORY))
    assert torch.equal(defense._fifo, fifo)
    with pytest.raises(TypeError, match="RecoveryHistory"):
        RecordRecovered(model)


def test_the_classes_defaults_are_the_configs():
    """``defense=mdrc`` at its defaults and ``MDRCDefense(model)`` are the same defense."""
    import dataclasses
    import inspect

    from mdrc_rl.configs.groups import MDRCConfig

    params = {**inspect.signature(MDRCRecovery.__init__).parameters, **inspect.signature(MDRCDefense.__init__).parameters}
    factory_decides = {"name", "model", "noise_std", "quiet", "noise_window", "sanity"}  # sentinels the factory resolves
    for field in dataclasses.fields(MDRCConfig):
        if field.name not in factory_decides:
            assert params[field.name].default == field.default, field.name


def test_a_partial_defense_config_gets_its_dataclass_defaults(tmp_path):
    """``{"name": "mdrc_ddpm"}`` from Python is MDRC with the DDPM sampler, as ``defense=mdrc_ddpm`` is."""
    from mdrc_rl.transforms import save_recovery

    path = str(save_recovery(tiny_model(), tmp_path / "m.pt"))
    assert recovery_of(make_defense({"name": "mdrc_ddpm", "model": path}, FEATURES)).sampler == "ddpm"
    assert recovery_of(make_defense({"name": "mdrc", "model": path}, FEATURES)).sampler == "ddim"
    assert recovery_of(make_defense({"name": "robustlight", "model": path}, FEATURES, attack={"name": "gaussian", "scale": 1.0})).ensemble == 50
