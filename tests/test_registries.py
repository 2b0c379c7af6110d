"""The registries: commands, attacks and defenses, each with its config dataclass as the one source."""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import re
from pathlib import Path

import pytest

from mdrc_rl.cli import all_commands, command_flags, main
from mdrc_rl.configs import ATTACK_OPTIONS, attack_config, option_class
from mdrc_rl.configs.groups import GainAttackConfig
from mdrc_rl.transforms.attacks import (
    ATTACKS,
    GainAttack,
    attack_label,
    make_attack,
    register_attack,
)
from mdrc_rl.transforms.defense_factory import noise_std_of, robustlight_depth

REPO = Path(__file__).resolve().parents[1]

#: Every flag the hand-written flag table had before the flags were made from the configs.
OLD_FLAGS = {
    "scenarios": ["--inspect"],
    "simulate": ["--scenario", "--controller", "--seed", "--out", "--quiet"],
    "compare": ["--scenario", "--controllers", "--seeds", "--out", "--quiet"],
    "baselines": ["--scenarios", "--controllers", "--seeds", "--large", "--seeds-large", "--store", "--report", "--quiet"],
    "train-controller": ["--scenario", "--controller", "--resume", "--ship", "--quiet"],
    "controllers-report": ["--seeds", "--store", "--figures-dir", "--report", "--quiet"],
    "defense-demo": ["--scenario", "--seed", "--scale", "--train-scenario", "--retrain", "--out-dir", "--quiet"],
    "train-recovery": ["--scenario", "--method", "--resume", "--ship", "--quiet"],
    "attacks-report": ["--scenarios", "--controllers", "--attacks", "--seeds", "--store", "--figures-dir", "--report",
                       "--render-only", "--quiet"],
    "recovery-report": ["--scenarios", "--attacks", "--controllers", "--seeds", "--fidelity-only", "--store", "--report", "--quiet"],
    "meta-train": ["--sources", "--held-out", "--name", "--resume", "--ship", "--quiet"],
    "finetune": ["--model", "--scenario", "--samples", "--data-seed", "--out", "--quiet"],
    "demo": ["--target", "--sources", "--out-dir", "--quiet"],
    "meta-report": ["--only", "--seeds", "--store", "--report", "--render-only", "--quiet"],
    "blind-report": ["--seeds", "--store", "--report", "--render-only", "--quiet"],
    "defenses-report": ["--cities", "--seeds", "--store", "--report", "--fidelity-only", "--render-only", "--quiet"],
    "meta-data-report": ["--seeds", "--store", "--report", "--render-only", "--quiet"],
    "any-city-report": ["--cities", "--seeds", "--store", "--figures-dir", "--report", "--render-only", "--quiet"],
    "collect": ["--scenarios", "--corpus", "--controller", "--epsilon", "--seeds", "--attack", "--workers", "--backend", "--root",
                "--quiet"],
    "corpus": ["--out", "--networks", "--seed", "--duration", "--quiet"],
    "export": ["--model", "--format", "--out"],
    "serve": ["--scenario", "--controller", "--host", "--port", "--token", "--deadline-ms", "--max-green", "--plan"],
    "field": ["--scenario", "--url", "--seed", "--token", "--rate-hz", "--timeout-ms", "--out", "--quiet"],
    "rq-index": ["--seeds", "--store", "--report", "--figures-dir", "--render-only", "--backend", "--workers", "--memory-mb",
                 "--quiet"],
}  # fmt: skip


def test_every_command_keeps_every_flag_it_had_and_each_has_help():
    commands = all_commands()
    assert set(commands) == set(OLD_FLAGS)
    for name, flags in OLD_FLAGS.items():
        made = command_flags(commands[name])
        assert set(flags) <= set(made), (name, sorted(set(flags) - set(made)))
        assert all(doc for _, _, doc in made.values()), name


def test_a_flag_sets_its_field_and_a_field_docstring_is_its_help(capsys):
    assert main(["meta-report", "--render-only", "--only", "hangzhou", "--show-config"]) == 0
    out = capsys.readouterr().out
    assert "render_only: true" in out and "- hangzhou" in out
    with pytest.raises(SystemExit):
        main(["collect", "--help"])
    text = capsys.readouterr().out
    assert "Probability that an intersection takes a random available phase" in " ".join(text.split())


def _arguments_and_defaults(entry):
    params = inspect.signature(entry.cls.__init__).parameters
    config = entry.config(name=entry.name)
    return [(a, params[a].default, getattr(config, a)) for a in entry.arguments if params[a].default is not inspect.Parameter.empty]


@pytest.mark.parametrize("name", sorted(ATTACKS))
def test_an_attack_takes_exactly_its_configs_fields_with_the_same_defaults(name):
    entry = ATTACKS[name]
    params = inspect.signature(entry.cls.__init__).parameters
    assert set(entry.arguments) <= set(params), sorted(set(entry.arguments) - set(params))
    for argument, class_default, config_default in _arguments_and_defaults(entry):
        expected = tuple(config_default) if isinstance(class_default, tuple) and config_default is not None else config_default
        assert class_default == expected, (name, argument)


def test_every_attack_option_builds_its_registered_class():
    for option, make in ATTACK_OPTIONS.items():
        cfg = dataclasses.asdict(make())
        if cfg["name"] == "none":
            assert make_attack(cfg) is None
            continue
        entry = ATTACKS[cfg["name"]]
        if entry.queries_policy or "defense" in entry.given:
            continue  # built with a controller and a defense in test_attack_factory
        built = make_attack(cfg, seed=0)
        built = built[0] if type(built).__name__ == "Compose" else built
        assert isinstance(built, entry.cls), option
        assert re.fullmatch(r"[A-Za-z0-9_.]+", attack_label(cfg)), option


def test_each_attack_config_says_what_noise_it_implies():
    assert noise_std_of({"name": "gaussian", "scale": 3.5}) == 3.5
    assert math.isclose(noise_std_of({"name": "uniform", "scale": 3.5}), 3.5 / math.sqrt(3))
    for name in ("mad", "minq", "pgd", "bias", "phase_aware", "history_poison"):
        assert noise_std_of({"name": name, "scale": 4.0}) == 4.0, name
    for name in ("sensor_failure", "intersection_failure", "random_missing", "gain", "none"):
        assert noise_std_of({"name": name}) == 0.0, name
    assert noise_std_of(None) == 0.0
    # RobustLight's depth rule, from each config's divisor: the figures of the paper's rule
    assert [robustlight_depth({"name": n, "scale": s}) for n, s in [("gaussian", 3.5), ("uniform", 4.0), ("mad", 3.5),
            ("minq", 4.0)]] + [robustlight_depth({"name": "sensor_failure"})] == [88, 100, 70, 80, 0]  # fmt: skip
    assert option_class("attack", "minq") is type(attack_config({"name": "minq"}))


def test_registering_an_attack_twice_or_without_a_name_field_is_refused():
    with pytest.raises(ValueError, match="registered already"):
        register_attack("gain", GainAttackConfig)(type("Other", (GainAttack,), {}))

    @dataclasses.dataclass
    class Nameless:
        gain: float = 1.0

    with pytest.raises(ValueError, match="needs a 'name' field"):
        register_attack("nameless", Nameless)(GainAttack)


def test_the_new_attack_of_the_contributing_guide_is_what_the_guide_shows():
    guide = (REPO / "docs" / "contributing.md").read_text()
    module = (REPO / "mdrc_rl" / "transforms" / "attacks" / "gain.py").read_text()
    config = inspect.getsource(GainAttackConfig)
    assert config in guide
    start = module.index("@register_attack(")
    assert module[start : module.index("    def __repr__")].strip() in guide


@pytest.mark.sumo
def test_the_new_attack_runs_in_a_closed_loop_from_the_command_line(tmp_path):
    out = {g: tmp_path / f"{g}.json" for g in ("1", "2")}
    for gain, path in out.items():
        assert main(["simulate", "--scenario", "grid2x2", "--controller", "max_pressure", "attack=gain", f"attack.gain={gain}",
                     "env.episode_seconds=300", "--out", str(path), "--quiet"]) == 0  # fmt: skip
    one, two = (json.loads(p.read_text()) for p in out.values())
    assert one["attack"] == "gain_1" and two["attack"] == "gain_2"
    assert two["observed_mae"] > 0 == one["observed_mae"]  # the doubled readings reached the controller


def test_every_defense_option_is_registered_and_old_records_keep_their_identity():
    from mdrc_rl.configs import DEFENSE_OPTIONS
    from mdrc_rl.transforms.defense_factory import DEFENSES, IDENTITY_DEFAULTS

    assert {make().name for make in DEFENSE_OPTIONS.values()} - {"none"} <= set(DEFENSES)
    # the defaults at which an option is left out of a record's key: what they were when the options were added
    assert IDENTITY_DEFAULTS == {"sanity": True, "quiet": "auto", "noise_window": "auto", "bound": "training", "stuck_zero": 0.0,
                                 "consistency": 0.0, "trust_radius": 0.0, "warm_start": "received", "sampler": "ddim",
                                 "start_step": None, "inconsistent": "boxed", "consistency_share": 0.0, "conservation": 0.0,
                                 "silent_window": 0, "floor": 0.0, "quiet_tail": 0.0, "phase_test": 0.0,
                                 "offset_test": 0.0, "phase_level": "pooled", "conservation_spread": False}  # fmt: skip
    assert DEFENSES["robustlight"].per_city and not DEFENSES["mdrc"].per_city and not DEFENSES["hold"].needs_model
