"""``make_attack``'s ``knows_defense``: the attacker queries the defense it names, or is refused."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

from mdrc_rl import keys
from mdrc_rl.controllers.rule_based import MaxPressure
from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import LastValueHold, MDRCDefense, make_attack


def policy_of(env):
    return TensorDictModule(MaxPressure(env.phase_matrix, 0, env.phase_available), in_keys=[keys.OBSERVATION],
                            out_keys=[keys.ACTION_VALUE, keys.ACTION])  # fmt: skip


def test_knows_defense_queries_defense_then_controller():
    env = MockSignalEnv()
    policy = policy_of(env)
    torch.manual_seed(0)
    model = DiffusionRecovery(ConditionalDenoiser(embed_dim=8, hidden_dim=16, attention_dim=8, heads=2), ("pressure", "running"), diffusion_steps=20)
    defense = MDRCDefense(model, noise_std=1.0)
    attack = make_attack({"name": "minq", "scale": 2.0, "queries": 4, "knows_defense": True}, policy=policy, seed=0, defense=defense)
    assert isinstance(attack.policy, TensorDictSequential)
    assert attack.policy.module[0] is defense and attack.policy.module[1] is policy
    unaware = make_attack({"name": "minq", "scale": 2.0, "queries": 4}, policy=policy, seed=0, defense=defense)
    assert unaware.policy is policy
    assert keys.OBSERVATION_CLEAN in attack(env.reset()).keys(True)


def test_knows_defense_without_a_defense_or_on_a_blind_attack_is_refused():
    env = MockSignalEnv()
    with pytest.raises(ValueError, match="no defense was given"):
        make_attack({"name": "mad", "scale": 2.0, "knows_defense": True}, policy=policy_of(env), seed=0)
    with pytest.raises(ValueError, match="policy-aware"):
        make_attack({"name": "gaussian", "scale": 2.0, "knows_defense": True}, defense=LastValueHold())
