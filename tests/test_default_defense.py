"""``defense=mdrc`` is the deployable defense; ``defense=mdrc_paper`` the paper's MDRC, whose records keep their keys."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mdrc_rl.configs import option_from_spec, resolve_option
from mdrc_rl.configs.groups import (
    DEFAULT_BEFORE_OFFSET_TEST,
    DEFAULT_BEFORE_OWN_LEVEL,
    DEFAULT_BEFORE_PHASE_TEST,
    DEFAULT_BEFORE_RANDOMIZED,
    DEPLOYED_MDRC,
    MDRCConfig,
)
from mdrc_rl.runs.config import load_config
from mdrc_rl.runs.episode import defense_label, run_episode
from mdrc_rl.runs.grid import defense_identity, episode_config, run_config
from mdrc_rl.runs.store import config_key

ROOT = Path(__file__).resolve().parents[1]
PAPER_STORED = "jinan_1__advanced_max_pressure__gaussian_3.5__mdrc_jinan_2__seed0--46f9b37789a3d1b5.json"


def test_the_default_resolves_to_the_deployable_defense():
    default = resolve_option("defense", "mdrc")
    paper = resolve_option("defense", "mdrc_paper")
    # blind, hardened, anchored: what docs/hardening.md chose, and nothing else changed from the paper's
    assert default == {**paper, **DEPLOYED_MDRC}
    assert default["noise_std"] == "estimate" and paper["noise_std"] == "from_attack"
    assert (default["trust_radius"], default["warm_start"], default["conservation"], default["silent_window"], default["floor"],
            default["quiet_tail"], default["eta"], default["phase_test"], default["offset_test"]) == (
                4.0, "empty", 2.0, 6, 3.0, 2.5, 1.0, 2.0, 1.0)  # fmt: skip
    assert paper["phase_test"] == paper["offset_test"] == 0.0
    # JiNan's data with the schedule to T = 150: the cross-city model loses on held-out networks (docs/meta_learning.md)
    assert default["model"] == "jinan_2_T150"
    # the command line, a spec and a Python string name the same defense
    cfg = load_config("simulate", ["defense=mdrc"])
    assert resolve_option("defense", cfg.defense) == default
    assert load_config("simulate", ["defense=mdrc_paper"]).defense.noise_std == "from_attack"
    assert defense_label(defense_identity("mdrc")) == (
        "mdrc_jinan_2_T150_estimate_trust4_conserve2_spread_silent6_floor3_tail2.5_phase2_offset1_phaseown_eta1_warmempty")
    # the defaults before the own level and the box spread, before the offset test, the phase test, the randomized recovery and the tail test keep their records' keys
    assert defense_label(defense_identity(DEFAULT_BEFORE_OWN_LEVEL)) == (
        "mdrc_jinan_2_T150_estimate_trust4_conserve2_silent6_floor3_tail2.5_phase2_offset1_eta1_warmempty")
    assert not {"phase_level", "conservation_spread"} & set(defense_identity(DEFAULT_BEFORE_OWN_LEVEL))
    assert defense_label(defense_identity(DEFAULT_BEFORE_OFFSET_TEST)) == (
        "mdrc_jinan_2_T150_estimate_trust4_conserve2_silent6_floor3_tail2.5_phase2_eta1_warmempty")
    assert "offset_test" not in defense_identity(DEFAULT_BEFORE_OFFSET_TEST)
    assert defense_label(defense_identity(DEFAULT_BEFORE_PHASE_TEST)) == (
        "mdrc_jinan_2_T150_estimate_trust4_conserve2_silent6_floor3_tail2.5_eta1_warmempty")
    assert "phase_test" not in defense_identity(DEFAULT_BEFORE_PHASE_TEST)  # off: left out of the key, as before it existed
    assert defense_label(defense_identity(DEFAULT_BEFORE_RANDOMIZED)) == "mdrc_jinan_2_estimate_trust4_conserve2_silent6_floor3_tail2.5_warmempty"
    assert defense_label(defense_identity(f"{DEFAULT_BEFORE_RANDOMIZED},quiet_tail=0.0")) == (
        "mdrc_jinan_2_estimate_trust4_conserve2_silent6_floor3_warmempty")
    # one defense, one record, however it is named
    explicit = option_from_spec("defense", "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0,conservation=2.0,"
                                                "silent_window=6,floor=3.0,quiet_tail=2.5,model=jinan_2_T150,eta=1.0,phase_test=2.0,"
                                                "offset_test=1.0,phase_level=own,conservation_spread=true")
    assert defense_identity("mdrc") == defense_identity(explicit) == defense_identity(cfg.defense)


def test_a_config_mapping_is_read_as_a_record_is():
    # a stored config leaves the options at the paper's values out: named mdrc, they are the paper's
    assert resolve_option("defense", {"name": "mdrc"}) == resolve_option("defense", "mdrc_paper")
    assert MDRCConfig().noise_std == "from_attack"
    with pytest.raises(ValueError, match="unknown defense 'mdrc_deployed'"):
        option_from_spec("defense", "mdrc_deployed")


def test_the_paper_preset_finds_the_stored_records():
    record = json.loads((ROOT / "docs/results/store/episode" / PAPER_STORED).read_text())
    cfg = record["config"]
    for spec in ("mdrc_paper", {"name": "mdrc"}):
        again = episode_config(cfg["scenario"]["name"], cfg["controller"]["name"], cfg["seed"], cfg["attack"],
                               option_from_spec("defense", spec) if isinstance(spec, str) else spec)  # fmt: skip
        assert config_key(again) == record["key"]
    deployed = episode_config(cfg["scenario"]["name"], cfg["controller"]["name"], cfg["seed"], cfg["attack"], "mdrc")
    assert config_key(deployed) != record["key"]


def test_the_paper_preset_runs_what_a_stored_config_runs(grid2x2):
    """The preset and the record form of its config (options at the paper's values left out) are one run, bit for bit."""
    env = {"episode_seconds": 120}
    attack = {"name": "gaussian", "scale": 3.5}
    stored = episode_config("grid2x2", "advanced_max_pressure", 0, attack, "mdrc_paper", env)
    assert "trust_radius" not in stored["defense"] and "silent_window" not in stored["defense"]
    a = run_config(stored)
    b = run_episode("grid2x2", "advanced_max_pressure", 0, attack=attack, defense="mdrc_paper", progress=False, **env)
    keys = ("att", "throughput", "observed_mae", "denoised_share", "decisions_changed")
    assert [a[k] for k in keys] == [b[k] for k in keys]
    assert a["observed_mae"] < a["received_mae"]  # it recovered something: the comparison is not of two no-ops


def test_an_oracle_setting_says_so_where_it_is_printed():
    from mdrc_rl.cli import _oracle_line
    from mdrc_rl.transforms.defense_factory import oracle_knowledge

    assert oracle_knowledge("mdrc") == [] and oracle_knowledge("none") == []
    assert oracle_knowledge("mdrc:noise_std=from_attack") == ["the attack's noise level (noise_std: from_attack)"]
    assert "oracle setting, told the attack's noise level" in _oracle_line(load_config("simulate", ["defense=mdrc_paper"]).defense)
    assert _oracle_line(load_config("simulate", ["defense=mdrc"]).defense) == ""
    assert "type and scale" in _oracle_line(load_config("simulate", ["defense=robustlight"]).defense)


def test_the_default_defense_page_renders_from_any_store(tmp_path):
    from repo_scripts import load_script

    from mdrc_rl.runs.store import ResultStore

    page = load_script("default_defense").render(ResultStore(tmp_path / "empty"))
    assert ("| attack | city | target | undefended | paper MDRC (oracle) | default without the floor | default before the tail test "
            "| default before randomization | default on the cross-city model | randomized on jinan_2 | default before the phase test "
            "| default before the offset test | default before the own level | default without the box spread "
            "| default (`defense=mdrc`) | candidate: quiet level 1.0 |") in page
    assert "default (`defense=mdrc`): 0 of 0" in page
    assert "| clean | grid4x4 (by file) | ≤ 1.01× | – | – | – | – | – | – | – | – | – |" in page
    assert "| constant bias 1.0 | grid4x4 (by file) | ≤ 1.15× |" in page  # the bias at the offset test's threshold


def test_a_randomized_column_is_attacked_with_eot():
    from repo_scripts import load_script

    script = load_script("default_defense")
    assert script.attack_against("pgd", "mdrc:eta=1.0") == f"pgd:eot={script.EOT}"
    assert script.attack_against("history_lookahead", "mdrc:model=jinan_2_T150,eta=1.0") == f"history_lookahead:eot={script.EOT}"
    assert script.attack_against("evade", "mdrc:eta=1.0") == f"evade:eot={script.EOT}"
    # A deterministic defense, an attack that follows no gradient, no defense: the row's attack as it is.
    assert script.attack_against("pgd", "mdrc:eta=0.0") == "pgd"
    assert script.attack_against("evade:method=hold", "mdrc:eta=1.0") == "evade:method=hold"
    assert script.attack_against("pgd", "none") == "pgd"
    cell = script._cells("jinan_1", "advanced_mplight", "pgd", "mdrc:eta=1.0")[0]
    assert cell.config["attack"]["eot"] == script.EOT
