"""Hardening options of MDRC against attackers who know the defense (issue 12, item 4).

The consistency check flags readings far from the model's forecast and inpaints them; the
trust radius keeps every recovered element within the defended budget of what a working
sensor delivered (so, against an attack inside that budget, never further from the truth
than the model put it); the empty warm start lets an attack from the first decision show
as a change. Each is off by default, leaves the default outputs and store keys unchanged,
and refuses bad values with a clear error.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv

from mdrc_rl import keys
from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.runs.episode import defense_label
from mdrc_rl.runs.grid import defense_identity
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import ConstantBiasAttack, MDRCDefense
from mdrc_rl.transforms.defense_factory import make_defense, recovery_of

FEATURES = ("pressure", "running")


def tiny_model() -> DiffusionRecovery:
    torch.manual_seed(0)
    net = ConditionalDenoiser(n_features=2, embed_dim=16, hidden_dim=32, attention_dim=16, heads=2)
    return DiffusionRecovery(net, FEATURES, scale=3.0).eval()


def step_input(n: int = 3, jump: float = 0.0):
    """A direct-call TensorDict: a history of constant states and an observation ``jump`` away on channel 4."""
    td = MockSignalEnv(n_agents=n).reset()
    history = torch.full((n, 4, 12, 2), 2.0)
    obs = history[:, -1].clone()
    obs[:, 4] += jump
    td.set(keys.OBSERVATION, obs).set(keys.RECOVERY_HISTORY, history).set(keys.SENSOR_MASK, torch.ones(n, 12, dtype=torch.bool))
    return td


def test_the_trust_radius_keeps_delivered_channels_within_the_budget_and_leaves_failed_ones_free():
    model = tiny_model()
    td = step_input()
    obs = td[keys.OBSERVATION].clone()
    mask = torch.ones(3, 12, dtype=torch.bool)
    mask[0, 7] = False  # a failed sensor: its reading says nothing, so no box around it
    td.set(keys.SENSOR_MASK, mask)
    free = MDRCDefense(model, noise_std=30.0, seed=0)(td.clone())[keys.OBSERVATION]
    assert float((free - obs).abs().max()) > 1.0  # from step T the model moves far from what arrived
    bounded = MDRCDefense(model, noise_std=30.0, trust_radius=1.0, seed=0)(td.clone())[keys.OBSERVATION]
    delivered = (mask & td[keys.VALID].bool()).unsqueeze(-1).expand_as(obs)  # missing channels stay 0
    assert float((bounded - obs).abs()[delivered].max()) <= 1.0 + 1e-6
    assert torch.equal(bounded[0, 7], free[0, 7])  # the failed channel is recovered as without the radius
    # inside the box, projecting can only bring an element closer to any truth in the box
    truth = obs + (torch.rand(obs.shape, generator=torch.Generator().manual_seed(0)) * 2 - 1)
    assert bool(((bounded - truth).abs() <= (free - truth).abs() + 1e-6)[delivered].all())


def test_the_consistency_check_inpaints_a_reading_far_from_the_forecast_and_counts_it():
    model = tiny_model()
    td = step_input(jump=60.0)  # channel 4 jumps by 60 sensor units in one decision
    checked = MDRCDefense(model, noise_std=0.0, consistency=25.0, repaint_steps=2, resamples=1)
    out = checked(td.clone())[keys.OBSERVATION]
    assert float(out[:, 4].abs().max()) < 30.0  # not passed on: inpainted from the others and the history
    kept = td[keys.VALID].bool().clone()
    kept[:, 4] = False
    assert torch.equal(out[kept], td[keys.OBSERVATION][kept])  # the (untrained) model's forecast is within 25 of the rest
    off = MDRCDefense(model, noise_std=0.0)(td.clone())[keys.OBSERVATION]
    assert torch.equal(off, td[keys.OBSERVATION])  # without the check, noise_std 0 passes the jump through
    env = TransformedEnv(MockSignalEnv(n_agents=3), MDRCDefense(model, noise_std=0.0, consistency=1e-3, repaint_steps=2,
                                                                 resamples=1))  # fmt: skip
    env.rollout(3)
    assert env.transform.stats["inconsistent"] > 0  # a threshold below any forecast error flags channels, counted
    with pytest.raises(ValueError, match="consistency must be a number >= 0"):
        MDRCDefense(model, consistency=-1.0)
    with pytest.raises(ValueError, match="trust_radius must be a number >= 0"):
        MDRCDefense(model, trust_radius="4")


def test_a_dropped_inconsistent_channel_is_not_held_to_the_reading_the_check_rejected():
    model = tiny_model()
    td = step_input(jump=60.0)  # channel 4 reads 62 where the history says 2
    options = {"noise_std": 0.0, "consistency": 25.0, "trust_radius": 1.0, "repaint_steps": 2, "resamples": 1}
    boxed = MDRCDefense(model, **options)(td.clone())[keys.OBSERVATION]
    dropped = MDRCDefense(model, inconsistent="dropped", **options)(td.clone())[keys.OBSERVATION]
    assert float(boxed[:, 4].min()) >= 62.0 - 1.0 - 1e-5  # boxed: the inpainted value is pulled back to the reading
    assert float(dropped[:, 4].abs().max()) < 30.0  # dropped: the forecast's value, as for a failed sensor
    kept = td[keys.VALID].bool().clone()
    kept[:, 4] = False
    assert torch.equal(dropped[kept], boxed[kept])  # the channels the check accepted are treated alike
    with pytest.raises(ValueError, match="inconsistent must be one of"):
        MDRCDefense(model, inconsistent="ignored")


def test_an_intersection_mostly_inconsistent_is_flagged_whole():
    model = tiny_model()
    td = step_input()
    obs = td[keys.OBSERVATION].clone()
    obs[2, :7] += 60.0  # 7 of intersection 2's 12 channels jump; intersection 1's channel 4 alone
    obs[1, 4] += 60.0
    td.set(keys.OBSERVATION, obs)
    options = {"noise_std": 0.0, "consistency": 25.0, "inconsistent": "dropped", "repaint_steps": 2, "resamples": 1}
    per_channel = MDRCDefense(model, **options)(td.clone())[keys.OBSERVATION]
    whole = MDRCDefense(model, consistency_share=0.5, **options)(td.clone())[keys.OBSERVATION]
    assert torch.equal(per_channel[2, 7:], obs[2, 7:])  # per channel: the 5 consistent channels pass as read
    assert not torch.equal(whole[2, 7:], obs[2, 7:])  # 7 of 12 >= 0.5: every channel of it is inpainted
    assert torch.equal(whole[1, :4], obs[1, :4]) and torch.equal(whole[1, 5:], obs[1, 5:])  # 1 of 12 < 0.5
    boxed = {**options, "inconsistent": "boxed", "trust_radius": 1.0}
    whole_boxed = MDRCDefense(model, consistency_share=0.5, **boxed)(td.clone())[keys.OBSERVATION]
    assert float((whole_boxed[2, :7] - obs[2, :7]).abs().max()) > 30.0  # a failed intersection: no box round its readings
    one = MDRCDefense(model, consistency_share=0.5, **boxed)(td.clone())[keys.OBSERVATION]
    assert float((one[1, 4] - obs[1, 4]).abs().max()) <= 1.0 + 1e-5  # a channel flagged alone stays boxed
    for bad in (1.5, -0.1, True, "half"):
        with pytest.raises(ValueError, match="consistency_share must be a share in"):
            MDRCDefense(model, consistency_share=bad)


def test_the_empty_warm_start_makes_a_bias_from_the_first_decision_visible_to_the_blind_estimate():
    model = tiny_model()
    attack = ConstantBiasAttack(4.0)
    levels = {}
    for warm in ("received", "empty"):
        recovery = MDRCDefense(model, noise_std=None, quiet=1.5, warm_start=warm, repaint_steps=2, resamples=1)
        env = TransformedEnv(MockSignalEnv(n_agents=3), attack.clone() if hasattr(attack, "clone") else attack)
        env.append_transform(recovery)
        td = env.reset()
        assert td[keys.RECOVERY_HISTORY].shape == (3, 4, 12, 2)
        if warm == "empty":
            assert float(td[keys.RECOVERY_HISTORY].abs().max()) == 0.0
        levels[warm] = recovery.stats["denoised"]
    assert levels["received"] == 0 and levels["empty"] > 0  # received: the bias is the history, nothing to see
    with pytest.raises(ValueError, match="warm_start must be one of"):
        MDRCDefense(model, warm_start="zeros")


def test_hardening_options_come_from_config_and_stay_out_of_older_records_identity():
    plain = {"name": "mdrc", "model": "jinan_2"}
    hardened = {**plain, "consistency": 3.0, "trust_radius": 4.0, "warm_start": "empty", "noise_std": "estimate"}
    recovery = recovery_of(make_defense(hardened, FEATURES))
    assert (recovery.consistency, recovery.trust_radius, recovery.warm_start) == (3.0, 4.0, "empty")
    assert "trust_radius=4.0" in repr(recovery)
    at_default = {**plain, "consistency": 0.0, "trust_radius": 0.0, "warm_start": "received"}
    assert defense_identity(at_default) == defense_identity(plain)
    assert defense_identity(hardened) != defense_identity(plain)
    assert defense_label(hardened) == "mdrc_jinan_2_estimate_consist3_trust4_warmempty"
    whole = {**hardened, "inconsistent": "dropped", "consistency_share": 0.5}
    assert defense_label(whole) == "mdrc_jinan_2_estimate_consist3_dropped_whole0.5_trust4_warmempty"
    assert defense_identity({**hardened, "inconsistent": "boxed", "consistency_share": 0.0}) == defense_identity(hardened)
    assert "consistency_share=0.5" in repr(recovery_of(make_defense(whole, FEATURES)))
    with pytest.raises(ValueError, match="warm_start must be one of"):
        make_defense({**plain, "warm_start": "cold"}, FEATURES)


def test_the_report_renders_defenses_tried_on_a_few_cells_beside_their_reference_column():
    """Synthetic records through the real grid keys; a bad ``few_cells`` item is refused by name."""
    from mdrc_rl.cli import load_command_config as load_config
    from mdrc_rl.runs.grid import episode_config
    from mdrc_rl.studies.blind_report import _attack, _defense, _few_cells, render

    cfg = load_config("blind_report", ["experiment=hardening", "controllers=[advanced_mplight]", "seeds=[0]"])
    item = _few_cells(cfg)[0]
    hardened = _defense(cfg.defenses[item["against"]])
    att = {(None, None): 300.0, (None, "few"): 318.0, ("bias", "few"): 420.0, ("bias", "ref"): 390.0, (None, "ref"): 300.0}
    results = []
    for (attack, which), value in att.items():
        a = None if attack is None else _attack(attack)
        d = None if which is None else item["defense"] if which == "few" else hardened
        config = episode_config("jinan_1", "advanced_mplight", 0, a, d)
        extra = {} if d is None else {"denoised_share": 1.0, "capped_share": 1.0, "decisions_changed": 0.5}
        results.append({"att": value, "controller": "advanced_mplight", **extra, "config": config})
    text = render(cfg, results, "mdrc blind-report experiment=hardening", calib={})
    assert f"## {item['label']}" in text and f"`{item['spec']}`. ATT (s, mean over" in text
    assert "| jinan_1, advanced_mplight | clean | 300.0 (1.000×) | 300.0 (1.000×) | 318.0 (1.060×) | 100% / 100% / 50.0% |" in text
    assert "| jinan_1, advanced_mplight | constant bias 4.0 | – | 390.0 (1.300×) | 420.0 (1.400×) |" in text
    cfg.few_cells = [{"label": "x", "defense": "mdrc", "attacks": ["none"], "against": "no such column"}]
    with pytest.raises(ValueError, match="against='no such column' is not a column of defenses"):
        _few_cells(cfg)
    cfg.few_cells = [{"label": "x", "defense": "mdrc"}]
    with pytest.raises(ValueError, match="a few_cells item is"):
        _few_cells(cfg)


def test_the_forecast_residuals_of_a_committed_recording_are_finite_ordered_and_match_the_last_value():
    from pathlib import Path

    from mdrc_rl.collectors import load_training_data
    from mdrc_rl.collectors.recordings import stored_recordings
    from mdrc_rl.runs.store import ResultStore
    from mdrc_rl.studies.blind_report import _residual_table, forecast_residuals

    store = ResultStore(Path(__file__).resolve().parents[1] / "docs/results/store")
    found = stored_recordings(store, "hangzhou_1__advanced_max_pressure__seeds0--*")
    if not found:
        pytest.skip("the committed store has no such recording")
    rows = forecast_residuals(found[:1])["hangzhou_1, advanced_max_pressure"]
    for values in rows.values():
        assert all(torch.isfinite(torch.tensor(values))) and values == sorted(values)
    data = load_training_data(found[0])
    states, valid = data["states"][0], data["valid"]
    change = (states[4:] - states[3:-1]).abs().amax(-1)[:, valid]
    assert rows["last value"][0] == pytest.approx(float(torch.quantile(change.flatten(), 0.5)))
    table = _residual_table({"hangzhou_1, advanced_max_pressure": rows})
    assert table[0] == "## What a temporal check must tell an attack from" and table[-2].startswith("| hangzhou_1, advanced_max_pressure | ")
