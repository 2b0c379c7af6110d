"""``scripts/reading_fallback.py``: the controller keeps its decision on the reading only where the evidence is ambiguous."""

from __future__ import annotations

import torch
from repo_scripts import load_script
from tensordict.nn import TensorDictModule

from mdrc_rl import keys
from mdrc_rl.controllers.rule_based import MaxPressure
from mdrc_rl.testing import MockSignalEnv


def _policy(env) -> TensorDictModule:
    return TensorDictModule(MaxPressure(env.phase_matrix, 0, env.phase_available), in_keys=[keys.OBSERVATION],
                            out_keys=[keys.ACTION_VALUE, keys.ACTION])  # fmt: skip


def test_the_reading_is_kept_where_the_readings_are_smooth_and_the_recovery_cannot_rule_it_out():
    script = load_script("reading_fallback")
    env = MockSignalEnv(n_agents=3)
    rule = script.ReadingFallback(_policy(env))
    td = env.reset()
    first, second = (env.phase_matrix[p].nonzero().squeeze(-1) for p in (0, 1))
    reading = torch.zeros(3, 12, 2)
    reading[:, first, 0] = 1.0  # the reading says phase 0 everywhere
    recovered = reading.clone()
    recovered[1, second, 0] = 1.2  # a near tie: a state within 0.5 of it chooses phase 0 again
    recovered[2, second, 0] = 5.0  # the recovery rules phase 0 out
    td.set(keys.OBSERVATION_RECEIVED, reading).set(keys.OBSERVATION, recovered)
    assert rule(td.clone())[keys.ACTION].tolist() == [0, 1, 1]  # the first decision: no earlier reading to judge by
    later = td.clone().set(keys.SIM_TIME, td[keys.SIM_TIME] + 15.0)
    assert rule(later.clone())[keys.ACTION].tolist() == [0, 0, 1]
    # Readings that jump: every element 3.0 up, which leaves the reading's decision where it was (a common offset)
    # but takes the readings' own change over the quiet level: not ambiguous, the recovery decides.
    jumped = later.clone().set(keys.SIM_TIME, later[keys.SIM_TIME] + 15.0).set(keys.OBSERVATION_RECEIVED, reading + 3.0)
    on_reading = jumped.clone().set(keys.OBSERVATION, reading + 3.0)
    assert rule.policy(on_reading)[keys.ACTION][1].item() == 0  # the reading still says phase 0 at intersection 1
    assert rule(jumped.clone())[keys.ACTION].tolist() == [0, 1, 1]
    assert rule.decisions == 9 and rule.kept == 1
