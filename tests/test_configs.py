"""Configs: dataclasses registered with Hydra, shipped in the package, strict about overrides."""

from __future__ import annotations

import fnmatch
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib
from omegaconf import OmegaConf

import mdrc_rl
from mdrc_rl.cli import all_commands
from mdrc_rl.cli import load_command_config as load_config
from mdrc_rl.configs import ATTACK_OPTIONS, DEFENSE_OPTIONS, option_from_spec, resolve_option
from mdrc_rl.configs.checks import check_command

REPO = Path(__file__).resolve().parents[1]
PACKAGE = Path(mdrc_rl.__file__).resolve().parent


def command_names() -> list[str]:
    return sorted(c.config_name for c in all_commands().values())


def test_every_command_has_a_config_that_composes():
    assert set(command_names()) == {
        "scenarios", "simulate", "compare", "baselines", "train_controller", "controllers_report",
        "defense_demo", "train_recovery", "attacks_report", "recovery_report", "any_city_report",
        "collect", "corpus", "meta_train", "finetune", "meta_report", "meta_data_report", "blind_report", "demo", "defenses_report",
        "rq_index", "export", "serve", "field",
    }  # fmt: skip
    for name in command_names():
        cfg = load_config(name)
        assert OmegaConf.missing_keys(cfg) == set(), name


def test_an_experiment_sets_every_value_it_names():
    """Each key of an experiment YAML reaches the composed config (the dataclass default must not win)."""
    import yaml

    for path in sorted((PACKAGE / "configs" / "experiment").glob("*.yaml")):
        command = {"baselines": "baselines", "controllers": "controllers_report", "attacks": "attacks_report",
                   "recovery": "recovery_report", "any_city": "any_city_report",
                   "meta": "meta_report", "meta_data": "meta_data_report",
                   "blind": "blind_report", "adaptive": "blind_report", "hardening": "blind_report",
                   "reach": "blind_report", "conservation": "blind_report", "evasion": "blind_report", "defenses": "defenses_report",
                   "rq_index": "rq_index"}[path.stem]  # fmt: skip
        cfg = OmegaConf.to_container(load_config(command, [f"experiment={path.stem}"]), resolve=True)
        expected = OmegaConf.to_container(OmegaConf.create(yaml.safe_load(path.read_text())), resolve=True)  # ${sumo_rl:...}
        for key, value in expected.items():
            assert cfg[key] == value, (path.name, key)
    assert load_config("baselines", ["large=[]"]).large == []


def test_sumo_rl_files_resolve_to_the_installed_package():
    cities = load_config("any_city_report").cities
    assert [Path(c).name for c in cities] == ["grid4x4.sumocfg", "ingolstadt7.sumocfg"]
    assert all(Path(c).is_file() for c in cities)
    with pytest.raises(ValueError, match="the installed sumo-rl has no"):
        load_config("any_city_report", ["cities=[${sumo_rl:nets/nowhere.sumocfg}]"])


def test_configs_ship_inside_the_package_not_the_repo_root():
    assert not (REPO / "configs").exists(), "configs live in mdrc_rl/configs (package data), not the repo root"
    experiments = sorted(p.name for p in (PACKAGE / "configs" / "experiment").glob("*.yaml"))
    assert experiments == ["adaptive.yaml", "any_city.yaml", "attacks.yaml", "baselines.yaml", "blind.yaml", "conservation.yaml", "controllers.yaml", "defenses.yaml", "evasion.yaml", "hardening.yaml", "meta.yaml", "meta_data.yaml", "reach.yaml", "recovery.yaml", "rq_index.yaml"]
    # Every non-Python file under mdrc_rl/configs is declared package data, so a wheel has it.
    patterns = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["mdrc_rl"]
    for path in (PACKAGE / "configs").rglob("*"):
        if path.is_file() and path.suffix not in (".py", ".pyc"):
            rel = path.relative_to(PACKAGE).as_posix()
            assert any(fnmatch.fnmatch(rel, p) for p in patterns), f"{rel} is not package data"


def test_configs_resolve_from_the_package_location_in_another_directory(tmp_path):
    code = ("import mdrc_rl.cli as c, pathlib; cfg = c.load_command_config('attacks_report'); "
            "print(len(cfg.attacks), pathlib.Path(c.__file__).parent)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    count, where = out.stdout.split()
    assert int(count) == 12 and Path(where) == PACKAGE


def test_group_options_and_specs():
    assert sorted(ATTACK_OPTIONS) == ["bias", "evade", "gain", "gaussian", "history_lookahead", "history_poison", "kriging", "loop_tamper", "mad", "mask_25",
                                      "mask_50", "minq", "none", "pgd", "phase_aware", "random_missing", "uniform"]  # fmt: skip
    assert sorted(DEFENSE_OPTIONS) == ["ddim_target", "dmbp", "hold", "interp", "kalman", "last_value", "mdrc", "mdrc_ddpm", "mdrc_paper",
                                       "none", "robustlight", "zero_fill"]  # fmt: skip
    assert option_from_spec("attack", "gaussian:scale=3.54")["scale"] == 3.54
    assert option_from_spec("defense", "mdrc_paper:noise_std=estimate,steps=8") == {**resolve_option("defense", {"name": "mdrc"}),
                                                                                   "noise_std": "estimate", "steps": 8}  # fmt: skip
    with pytest.raises(ValueError, match="unknown attack 'fgsm'"):
        option_from_spec("attack", "fgsm")
    with pytest.raises(ValueError, match="bad value in 'queries=many'"):
        option_from_spec("attack", "mad:queries=many")
    with pytest.raises(ValueError, match="got unknown \\['sigma'\\]"):
        resolve_option("attack", {"name": "gaussian", "sigma": 2})


def test_defense_is_a_group_of_every_episode_command():
    cfg = load_config("simulate", ["attack=mask_50", "defense=mdrc", "defense.noise_std=estimate"])
    assert cfg.defense.name == "mdrc" and cfg.defense.noise_std == "estimate" and cfg.attack.directions == ["W", "E"]
    for command in ("compare", "defense_demo"):
        assert load_config(command, ["defense=kalman"]).defense.name == "kalman"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["+defense=mdrc"], "Multiple values for defense"),
        (["defense.steps=3"], "defense.steps"),  # an option of a defense that is not selected
        (["defence=mdrc"], "defence"),
        (["seed=abc"], "seed=abc"),
        (["attack=fgsm"], "attack/fgsm"),
        (["attack.scale=big", "attack=gaussian"], "attack.scale=big"),
    ],
)
def test_unknown_or_unused_overrides_are_errors(overrides, message):
    with pytest.raises(ValueError, match=message.replace("[", "\\[").replace(".", "\\.")):
        load_config("simulate", overrides)


def test_training_settings_name_the_key():
    with pytest.raises(ValueError, match="epochs=abc"):
        load_config("train_recovery", ["epochs=abc"])
    from mdrc_rl.trainers.recovery_trainer import RecoveryTrainConfig

    for key, value in (("epochs", -1), ("batch_size", 0), ("history", 0), ("hidden_dim", 999_999_999)):
        with pytest.raises(ValueError, match=key):
            RecoveryTrainConfig(**{key: value})


@pytest.mark.parametrize(
    ("command", "overrides", "message"),
    [
        ("simulate", ["env.episode_seconds=0"], "episode_seconds"),
        ("simulate", ["env.episode_seconds=1e12"], "episode_seconds"),
        ("simulate", ["seed=99999999999"], "seed must be an integer"),
        ("compare", ["seeds=[]"], "at least one seed"),
        ("simulate", ["env.yellow=15"], "env.yellow"),
    ],
)
def test_checks_before_any_work(command, overrides, message):
    with pytest.raises(ValueError, match=message):
        check_command(command, load_config(command, overrides))


def test_unwritable_output_is_refused_before_the_run(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    for out in (blocker / "m.json", tmp_path):
        with pytest.raises(ValueError, match="out="):
            check_command("simulate", load_config("simulate", [f"out={out}"]))
    check_command("simulate", load_config("simulate", [f"out={tmp_path / 'new' / 'm.json'}"]))
