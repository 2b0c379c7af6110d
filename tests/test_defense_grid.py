"""Every controller behind every defense (issue 24, item 11), and the features a model was not trained on.

MaxPressure reads ``raw_pressure``, which the shipped recovery models were not trained on: the
defense recovers the model's features and passes ``raw_pressure`` through (``ModelFeatures``),
where it used to refuse the run. The grid runs each pair for a 60 s episode (4 decisions) of
grid2x2 under ``mask_50`` (jinan_1 for Advanced-CoLight, which needs 5 neighbours; the DDPM
defenses on clean traffic), with the DDIM defenses on few steps; the learned controllers on grid2x2 run jinan_1's weights zero-shot.
"""

from __future__ import annotations

import pytest
import torch

from mdrc_rl import keys
from mdrc_rl.controllers import CONTROLLERS, LEARNED
from mdrc_rl.transforms.defense_factory import DEFENSES, make_defense, recovery_of
from mdrc_rl.transforms.projection import ModelFeatures

MASK_50 = {"name": "sensor_failure", "directions": ["W", "E"]}
FAST = {
    "mdrc": {"steps": 2, "repaint_steps": 4, "resamples": 1},
    "mdrc_ddpm": {"steps": 2, "repaint_steps": 4, "resamples": 1},
    "ddim_target": {"model": "jinan_2", "steps": 2, "repaint_steps": 4, "resamples": 1},
    "dmbp": {"model": "jinan_2"},
    "robustlight": {"model": "jinan_2", "repeats": 1},
}


#: Their DDPM samplers take every one of the model's T = 100 steps at each decision under a failure
#: (up to 2 minutes a cell on a loaded 2-core machine): in the grid they run clean traffic, where
#: they recover nothing and the grid checks the rest (the projection, specs, passing through).
DDPM = ("dmbp", "mdrc_ddpm", "robustlight")


def controller_config(name: str):
    return {"name": name, "transfer_from": "jinan_1"} if name in LEARNED and name != "advanced_colight" else name


def city(name: str, grid2x2):
    """grid2x2, but for Advanced-CoLight, which attends over 5 neighbours: jinan_1 (its shipped weights)."""
    return "jinan_1" if name == "advanced_colight" else grid2x2


@pytest.mark.sumo
@pytest.mark.parametrize("defense", ["none", *sorted(DEFENSES)])
@pytest.mark.parametrize("controller", sorted(CONTROLLERS))
def test_every_controller_runs_behind_every_defense(grid2x2, controller, defense):
    from mdrc_rl.runs.episode import run_episode

    cfg = {"name": defense, **FAST.get(defense, {})}
    attack = None if defense in DDPM else MASK_50
    out = run_episode(city(controller, grid2x2), controller_config(controller), 0, attack=attack, defense=cfg, episode_seconds=60, progress=False)
    assert out["decisions"] == 4 and out["att"] > 0
    reads_raw = "raw_pressure" in CONTROLLERS[controller]
    model_based = defense != "none" and DEFENSES[defense].needs_model and defense != "kalman"
    assert out.get("passed_through") == (["raw_pressure"] if reads_raw and model_based else None)


def test_a_model_of_fewer_features_recovers_those_and_passes_the_others_through():
    features = ("pressure", "running", "raw_pressure")
    defense = recovery_of(make_defense({"name": "mdrc", "steps": 2, "repaint_steps": 4, "resamples": 1}, features))
    assert isinstance(defense, ModelFeatures) and defense.passed_through == ("raw_pressure",)
    assert defense.indices == [0, 1] and defense.stats["intersection_decisions"] == 0  # reads the chain through
    same = recovery_of(make_defense({"name": "mdrc"}, ("pressure", "running")))
    assert not isinstance(same, ModelFeatures)  # the model's own features: the chain alone, as before
    assert not isinstance(recovery_of(make_defense({"name": "last_value"}, features)), ModelFeatures)  # any features


def test_a_feature_the_env_does_not_observe_is_refused_saying_what_to_do():
    with pytest.raises(ValueError, match=r"trained on features \['pressure', 'running'\].*missing \['running'\].*env.features="):
        make_defense({"name": "mdrc"}, ("pressure", "raw_pressure"))


@pytest.mark.sumo
def test_the_recovered_features_are_those_of_the_model_alone_and_the_rest_pass_through(grid2x2):
    """FixedTime reads nothing, so both runs see the same traffic: the model's features are
    recovered bit for bit as in an env of those features alone; raw_pressure is as received."""
    from mdrc_rl.runs.episode import run_episode

    seen = {}
    defense = {"name": "mdrc", "steps": 2, "repaint_steps": 4, "resamples": 1}
    for features in (("pressure", "running"), ("pressure", "running", "raw_pressure")):
        states = []
        run_episode(grid2x2, "fixed_time", 0, attack=MASK_50, defense=defense, episode_seconds=120, progress=False,
                    features=features, on_step=lambda td, states=states: states.append(td.clone()))  # fmt: skip
        seen[len(features)] = states
    assert len(seen[2]) == len(seen[3]) == 8
    for two, three in zip(seen[2], seen[3], strict=True):
        assert torch.equal(two[keys.OBSERVATION], three[keys.OBSERVATION][..., :2])
        assert torch.equal(three[keys.OBSERVATION][..., 2], three[keys.OBSERVATION_RECEIVED][..., 2])
        assert torch.equal(two[keys.OBSERVATION_RECEIVED], three[keys.OBSERVATION_RECEIVED][..., :2])
        assert torch.equal(two[keys.RECOVERY_HISTORY], three[keys.RECOVERY_HISTORY])
