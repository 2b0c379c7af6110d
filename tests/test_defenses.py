"""The defenses MDRC is compared with (issue 13): RobustLight, DMBP, the ablations and the classical
estimators, as configs of the ``defense`` group; their depth rule; recovery of a real window."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mdrc_rl.configs import DEFENSE_OPTIONS, option_from_spec
from mdrc_rl.diffusion.checkpoint import shipped_recovery
from mdrc_rl.runs.grid import defense_identity
from mdrc_rl.transforms import MDRCDefense
from mdrc_rl.transforms.defense_factory import make_defense, recovery_of, robustlight_depth
from mdrc_rl.transforms.recovery_baselines import LastValueHold, UpstreamInterpolation, ZeroFill

FEATURES = ("pressure", "running")
WINDOW = Path(__file__).parent / "data" / "jinan1_window.pt"
MODEL = str(shipped_recovery("jinan_2"))


@pytest.mark.parametrize("name, divisor", [("gaussian", 0.04), ("uniform", 0.04), ("mad", 0.05), ("minq", 0.05)])
@pytest.mark.parametrize("scale", [0.5, 1.0, 2.0, 3.5, 3.9])
def test_robustlight_depth_is_the_published_rule(name, divisor, scale):
    assert robustlight_depth({"name": name, "scale": scale}) == int((scale + 0.02) / divisor)


def test_robustlight_depth_is_capped_at_T_and_zero_without_noise():
    assert robustlight_depth({"name": "gaussian", "scale": 4.0}) == 100  # int(4.02 / 0.04) = 100 = T
    assert robustlight_depth({"name": "gaussian", "scale": 4.0}, steps=50) == 50
    assert robustlight_depth({"name": "sensor_failure", "directions": ["W"]}) == 0
    assert robustlight_depth(None) == robustlight_depth({"name": "none"}) == 0


def test_every_defense_name_of_the_issue_is_an_option():
    for name in ("none", "mdrc", "mdrc_paper", "robustlight", "dmbp", "ddim_target", "mdrc_ddpm", "kalman", "hold", "interp", "zero_fill"):
        assert name in DEFENSE_OPTIONS
    # hold is last_value by another name: the same config, so the same records
    assert defense_identity(option_from_spec("defense", "hold")) == defense_identity(option_from_spec("defense", "last_value"))


def test_robustlight_is_ddpm_from_its_depth_averaged_over_repeats():
    gaussian = {"name": "gaussian", "scale": 3.5}
    rl = recovery_of(make_defense({"name": "robustlight", "model": MODEL}, FEATURES, attack=gaussian))
    assert isinstance(rl, MDRCDefense)
    assert (rl.sampler, rl.start_step, rl.ensemble, rl.repaint_steps) == ("ddpm", 88, 50, 100)
    few = recovery_of(make_defense({"name": "robustlight", "model": MODEL, "repeats": 4, "depth": 10}, FEATURES, attack=gaussian))
    assert (few.start_step, few.ensemble) == (10, 4)
    masked = recovery_of(make_defense({"name": "robustlight", "model": MODEL}, FEATURES, attack={"name": "sensor_failure", "directions": ["W"]}))
    assert masked.start_step == 0 and masked.noise_std == 0.0  # RePaint only
    for bad, match in [({"repeats": 0}, "repeats must be >= 1"), ({"depth": 101}, "depth must be"), ({"depth": "deep"}, "depth must be"),
                       ({"steps": 4}, "got unknown")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            make_defense({"name": "robustlight", "model": MODEL, **bad}, FEATURES, attack=gaussian)


def test_dmbp_ddim_target_and_mdrc_ddpm_are_mdrc_configurations():
    gaussian = {"name": "gaussian", "scale": 2.0}
    dmbp = recovery_of(make_defense({"name": "dmbp", "model": MODEL}, FEATURES, attack=gaussian))
    assert (dmbp.sampler, dmbp.start_step, dmbp.ensemble, dmbp.noise_std, dmbp.repaint_steps) == ("ddpm", None, 1, 2.0, 100)
    target = recovery_of(make_defense({"name": "ddim_target", "model": MODEL}, FEATURES, attack=gaussian))
    assert (target.sampler, target.steps, target.noise_std) == ("ddim", 4, 2.0)
    slow = recovery_of(make_defense(option_from_spec("defense", "mdrc_ddpm"), FEATURES, attack=gaussian))
    assert slow.sampler == "ddpm" and slow.noise_std == 2.0
    for name in ("robustlight", "dmbp", "ddim_target"):  # trained on the target city: no default model
        with pytest.raises(ValueError, match=f"--method {name} --scenario"):
            make_defense(option_from_spec("defense", name), FEATURES, attack=gaussian)


def test_classical_estimators_by_name():
    assert isinstance(recovery_of(make_defense({"name": "hold"}, FEATURES)), LastValueHold)
    assert isinstance(recovery_of(make_defense({"name": "zero_fill"}, FEATURES)), ZeroFill)
    assert isinstance(recovery_of(make_defense({"name": "interp"}, FEATURES)), UpstreamInterpolation)


def _window() -> dict:
    w = torch.load(WINDOW, weights_only=True)
    return {"states": w["states"][None], "phases": w["phases"][None], "valid": w["valid"], "features": w["features"]}


# RobustLight at its published 50 copies from k = 50 is minutes on 2 cores: the test takes 3 copies
# from k = 20 (its configurable settings); the rule itself is tested above.
@pytest.mark.parametrize("spec", ["robustlight:repeats=3,depth=20", "dmbp", "ddim_target", "mdrc_ddpm", "mdrc_paper", "kalman:model=jinan_2"])
def test_each_diffusion_defense_recovers_noise_better_than_the_corrupted_input(spec):
    from mdrc_rl.studies.recovery_report import fidelity_run

    defense = option_from_spec("defense", spec)
    if "model" in defense and defense["model"] is None:
        defense["model"] = MODEL  # the shipped model stands in for a target-trained one
    r = fidelity_run(_window(), {"name": "gaussian", "scale": 2.0}, defense)
    assert r["observed_mae"] < 0.8 * r["received_mae"], r


@pytest.mark.parametrize("spec", ["robustlight:repeats=2", "dmbp", "mdrc_ddpm", "mdrc_paper"])
def test_each_diffusion_defense_fills_failed_sensors_better_than_the_zeros_they_read(spec):
    """RMSE on the failed channels: zero-fill has a low MAE here (many of W / E's channels are near 0),
    the inpainting wins on the large values that matter to a controller."""
    from mdrc_rl.studies.recovery_report import fidelity_run

    defense = option_from_spec("defense", spec)
    if "model" in defense and defense["model"] is None:
        defense["model"] = MODEL
    mask = {"name": "sensor_failure", "directions": ["W", "E"]}
    zero = fidelity_run(_window(), mask, {"name": "zero_fill"})
    r = fidelity_run(_window(), mask, defense)
    assert r["masked_rmse"] < 0.97 * zero["masked_rmse"], (r, zero)


def test_hold_and_interp_read_zero_under_a_failure_from_the_first_decision():
    """A sensor failed from the reset never delivered a value to hold: hold and interp are zero-fill there."""
    from mdrc_rl.studies.recovery_report import fidelity_run

    mask = {"name": "sensor_failure", "directions": ["W", "E"]}
    zero = fidelity_run(_window(), mask, {"name": "zero_fill"})
    for name in ("hold", "interp"):
        assert fidelity_run(_window(), mask, {"name": name})["masked_mae"] == pytest.approx(zero["masked_mae"])


def test_train_recovery_method_names_the_checkpoint_and_records_it(tmp_path):
    from mdrc_rl.collectors import load_trajectories, save_trajectories
    from mdrc_rl.diffusion.checkpoint import read_recovery
    from mdrc_rl.testing import MockSignalEnv
    from mdrc_rl.trainers.recovery_run import train_recovery

    env = MockSignalEnv(n_agents=3, episode_decisions=30)
    r = env.rollout(30, break_when_any_done=False)
    from mdrc_rl.collectors.trajectories import FORMAT

    data = {"format": FORMAT, "scenario": "jinan_1", "controller": "random", "seeds": [100],
            "features": ["pressure", "running"], "states": r["agents", "observation"][None], "phases": r["agents", "phase"][None],
            "valid": env.valid.clone()}  # fmt: skip
    save_trajectories(data, tmp_path / "t.pt")
    assert load_trajectories(tmp_path / "t.pt")["scenario"] == "jinan_1"
    overrides = ["scenario=jinan_1", f"data={tmp_path / 't.pt'}", "epochs=1", f"out_dir={tmp_path}", "logger=none",
                 "progress=false", "buffer_per_intersection=20", "val_fraction=0", "embed_dim=16", "hidden_dim=32", "attention_dim=16", "heads=2"]  # fmt: skip
    with pytest.raises(ValueError, match="unknown method"):
        train_recovery([*overrides, "method=magic"])
    with pytest.raises(ValueError, match="--ship replaces the shipped MDRC model"):
        train_recovery([*overrides, "method=robustlight", "ship=true"])
    out = train_recovery([*overrides, "method=robustlight"])
    assert out["method"] == "robustlight" and Path(out["checkpoint"]).name == "robustlight__jinan_1.pt"
    assert read_recovery(out["checkpoint"])["extra"]["method"] == "robustlight"


def test_defenses_report_renders_from_what_the_store_has(tmp_path):
    from mdrc_rl.cli import load_command_config as load_config
    from mdrc_rl.studies.defenses_report import city_defenses, mean_gain, render

    cfg = load_config("defenses_report", [f"bench={tmp_path / 'none.md'}"])
    specs = city_defenses(cfg, {"target": MODEL})  # no meta model: its rows are left out
    assert "mdrc reptile" not in specs and specs["robustlight"] == f"robustlight:model={MODEL}"
    runs = {"jinan_1": {"models": {"target": MODEL}, "defenses": specs, "fidelity": {}, "closed": []}}
    text = render(cfg, runs, "mdrc defenses-report")
    assert "## jinan_1" in text and "not measured yet" in text and "bench_defenses.py" in text
    assert mean_gain([(95.0, 100.0)]) == pytest.approx(5.0)


def test_the_default_is_set_against_the_paper_and_no_defense_paired_by_seed():
    from mdrc_rl.runs.intervals import paired_by_seed
    from mdrc_rl.studies.defenses_report import _default_line

    def pair(a, b):
        return paired_by_seed(dict(enumerate(a)), dict(enumerate(b)))

    paper, default, none = [300.0, 310.0, 320.0], [306.0, 317.0, 327.0], [301.0, 309.0, 321.0]
    cells = [("Gaussian 3.5", 310.0, 316.6666, pair(default, paper), pair(default, none)),  # behind the paper, worse than none
             ("MinQ 4.0", 330.0, 300.0, pair([300.0, 301.0, 299.0], [330.0, 331.0, 329.0]), None)]  # fmt: skip
    (line,) = [x for x in _default_line(cells, "jinan_1", "advanced_max_pressure") if x]
    assert "per attack: Gaussian +2.2%, MinQ -9.1% over 2 cells" in line
    assert "higher beyond the paired-by-seed 95% t interval in 1, lower in 1" in line
    assert "worse than no defense beyond it in 1 of 2 (Gaussian 3.5)" in line
    assert _default_line([], "jinan_1", "advanced_max_pressure") == []


def test_the_store_keys_every_setting_of_a_defense_and_its_model():
    base = defense_identity(option_from_spec("defense", f"robustlight:model={MODEL}"))
    assert base["repeats"] == 50 and base["depth"] == "rule" and len(base["checkpoint_sha256"]) == 64
    assert defense_identity(option_from_spec("defense", f"robustlight:model={MODEL},repeats=5")) != base
    assert defense_identity(option_from_spec("defense", f"dmbp:model={MODEL}")) != defense_identity(
        option_from_spec("defense", f"ddim_target:model={MODEL}"))
    # MDRC's new options are left out at their defaults, so every older record keeps its key
    assert "sampler" not in defense_identity(option_from_spec("defense", "mdrc_paper"))
    assert defense_identity(option_from_spec("defense", "mdrc_ddpm"))["sampler"] == "ddpm"


def test_a_policy_aware_attack_replayed_offline_queries_the_recordings_controller():
    from mdrc_rl.studies.recovery_report import fidelity_run

    window = {**_window(), "controller": "advanced_max_pressure"}
    minq = {"name": "minq", "scale": 4.0, "queries": 8}
    none = fidelity_run(window, minq, {"name": "none"})
    assert none["received_mae"] == pytest.approx(4.0, rel=0.05)  # MinQ sits on the ball's vertices
    assert fidelity_run(window, minq, {"name": "mdrc", "model": MODEL})["observed_mae"] < 0.5 * none["received_mae"]
    with pytest.raises(ValueError, match="only recordings of advanced_max_pressure or max_pressure"):
        fidelity_run({**window, "controller": "advanced_colight"}, minq, {"name": "none"})


def test_kalman_matches_the_closed_form_scalar_filter():
    """Two decisions by hand: x0 = z0, p0 = r; then p = p0 + q, k = p / (p + r), x = x0 + k (z1 - x0), p = (1 - k) p."""
    from tensordict import TensorDict

    from mdrc_rl.transforms.recovery_baselines import KalmanRecovery

    q, r = 0.5, 4.0
    kalman = KalmanRecovery(process_var=q, noise_var=r)
    z0, z1 = torch.full((1, 12, 2), 2.0), torch.full((1, 12, 2), 5.0)
    first = kalman.recover(TensorDict({"agents": {"observation": z0}}, batch_size=()), update=True)
    second = kalman.recover(TensorDict({"agents": {"observation": z1}}, batch_size=()), update=True)
    gain = (r + q) / (r + q + r)
    assert torch.allclose(first["agents", "observation"], z0)
    assert torch.allclose(second["agents", "observation"], z0 + gain * (z1 - z0))
    assert torch.allclose(kalman._episode["p"], torch.full_like(z0, (1 - gain) * (r + q)))
