"""Blind MDRC beside the oracle in the closed-loop reports (issue 12): recovery, any-city, meta.

A report's blind defense is its MDRC defense with ``noise_std=estimate``: the very spec of
``blind.md``, so both reports share records. Each report renders the blind cells in their own
column next to the oracle ones, from synthetic records keyed as the real grid keys them.
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from mdrc_rl.configs import option_from_spec
from mdrc_rl.runs.grid import defense_identity, episode_config
from mdrc_rl.runs.store import canonical
from mdrc_rl.studies.recovery_report import blind_spec, closed_loop_defenses

AMP = "advanced_max_pressure"


def _identity(spec: str) -> str:
    return canonical(defense_identity(option_from_spec("defense", spec)))


def test_the_blind_twin_is_the_blind_reports_defense_and_the_oracle_keeps_its_key():
    assert _identity(blind_spec("mdrc_paper")) == _identity("mdrc_paper:noise_std=estimate")  # blind.md's records are found
    assert closed_loop_defenses("mdrc_paper")["MDRC oracle"] == "mdrc_paper"  # the old closed-loop records keep their key
    assert blind_spec("mdrc_paper:model=jinan_2,steps=8") == "mdrc_paper:model=jinan_2,steps=8,noise_std=estimate"
    assert blind_spec("mdrc_paper:noise_std=3.5") == "mdrc_paper:noise_std=3.5,noise_std=estimate"
    assert option_from_spec("defense", blind_spec("mdrc_paper:noise_std=3.5"))["noise_std"] == "estimate"
    assert blind_spec("last_value") is None and closed_loop_defenses("kalman") == {"kalman": "kalman"}


def _episodes(cells: dict, scenario="jinan_1", controller=AMP, seeds=(0, 1)) -> list[dict]:
    """Results of ``{(attack spec | None, defense spec | None): att}``, seed s adding s seconds."""
    out = []
    for (attack, defense), att in cells.items():
        a = None if attack is None else option_from_spec("attack", attack)
        d = None if defense is None else option_from_spec("defense", defense)
        for seed in seeds:
            cfg = episode_config(scenario, controller, seed, a, d)
            out.append({"att": att + seed, "seed": seed, "scenario": scenario, "controller": controller,
                        "wall_seconds": 1.0, "config": cfg})  # fmt: skip
    return out


def test_the_recovery_report_puts_blind_beside_oracle_in_both_tables():
    from mdrc_rl.studies.recovery_report import render

    blind = "mdrc_paper:noise_std=estimate"
    closed = _episodes({(None, None): 300.0, ("gaussian:scale=3.5", None): 330.0, ("gaussian:scale=3.5", "mdrc_paper"): 309.0,
                        ("gaussian:scale=3.5", blind): 318.0, (None, "mdrc_paper"): 300.0, (None, blind): 303.0})  # fmt: skip
    attack = canonical(option_from_spec("attack", "gaussian:scale=3.5"))
    fidelity = {("jinan_1", attack, _identity("mdrc_paper")): {"observed_mae": 0.8, "observed_rmse": 1.17, "observed_psnr": 21.5},
                ("jinan_1", attack, _identity(blind)): {"observed_mae": 0.9, "observed_rmse": 1.2, "observed_psnr": 21.0}}  # fmt: skip
    text = render(fidelity, closed, ["jinan_1"], ["gaussian:scale=3.5"], ["gaussian:scale=3.5"],
                  {"MDRC oracle": "mdrc_paper", "MDRC blind": blind}, "mdrc_paper", [AMP], [0, 1], "mdrc recovery-report")  # fmt: skip
    assert "| attack | MDRC oracle | MDRC blind |" in text
    assert "| Gaussian 3.5 | 0.80 / 1.17 / 21.5 | 0.90 / 1.20 / 21.0 |" in text
    assert f"| attack | {AMP} no defense | {AMP} + MDRC oracle | {AMP} + MDRC blind |" in text
    assert "| Gaussian 3.5 | 330.5 [324.1, 336.9] (1.10×) | 309.5 [303.1, 315.9] (1.03×) | 318.5 [312.1, 324.9] (1.06×) |" in text
    assert "| clean | 300.5 [294.1, 306.9] (1.00×) | 300.5 [294.1, 306.9] (1.00×) | 303.5 [297.1, 309.9] (1.01×) |" in text
    assert "within 2% in 1 of 2 cells" in text and "jinan_1, advanced_max_pressure, Gaussian 3.5: +2.9%" in text


def test_the_any_city_report_has_an_mdrc_blind_column(tmp_path):
    from mdrc_rl.studies.any_city_report import render

    blind = "mdrc_paper:noise_std=estimate"
    results = _episodes({(None, None): 200.0, ("uniform:scale=3.5", None): 240.0, ("uniform:scale=3.5", "mdrc_paper"): 220.0,
                         ("uniform:scale=3.5", blind): 230.0, (None, "mdrc_paper"): 200.0, (None, blind): 202.0})  # fmt: skip
    info = [{"name": "jinan_1", "path": "jinan_1", "files": ["x.net.xml"], "signals": 12, "unmapped": {}, "channels": 144,
             "channel_share": 1.0, "partial": 0, "phases_missing": 0, "vehicles": 1, "random_flows": 0, "window": (0, 1),
             "build_seconds": 0.1, "open_seconds": 0.1}]  # fmt: skip
    text = render(info, [{"name": AMP}], [{"name": AMP}], [option_from_spec("attack", "uniform:scale=3.5")], [0, 1],
                  results, tmp_path / "figures", "mdrc any-city-report", "mdrc_paper")  # fmt: skip
    assert "| attack | undefended | + MDRC oracle | + MDRC blind |" in text
    assert "| uniform 3.5 | 240.5 [234.1, 246.9] (1.20×) | 220.5 [214.1, 226.9] (1.10×) | 230.5 [224.1, 236.9] (1.15×) |" in text
    assert "| clean | 200.5 [194.1, 206.9] (1.00×) | 200.5 [194.1, 206.9] (1.00×) | 202.5 [196.1, 208.9] (1.01×) |" in text
    assert "within 2% in 1 of 2 cells" in text and "jinan_1, advanced_max_pressure, uniform 3.5: +4.5%" in text
    assert (tmp_path / "figures" / "any_city_ratio.png").is_file()


def test_the_seed_check_pairs_blind_with_oracle_seed_by_seed():
    from mdrc_rl.studies.any_city_report import seed_check_table

    blind = "mdrc_paper:noise_std=estimate"
    results = _episodes({(None, None): 200.0, ("gaussian:scale=3.5", None): 240.0, ("gaussian:scale=3.5", "mdrc_paper"): 220.0},
                        seeds=(0, 1, 2))  # fmt: skip
    shifted = _episodes({("gaussian:scale=3.5", blind): 221.0}, seeds=(0, 1, 2))
    shifted[2]["att"] += 3.0  # blind - oracle: +1, +1, +4 on seeds 0, 1, 2
    check = {"city": "jinan_1", "seeds": [0, 1, 2], "attacks": ["gaussian:scale=3.5"]}
    lines = seed_check_table(check, results + shifted, [{"name": AMP}], "mdrc_paper")
    assert "| controller | attack | undefended | MDRC oracle | MDRC blind | blind - oracle, per seed |" in lines
    row = next(line for line in lines if "Gaussian 3.5" in line)
    assert "| 241.0 [238.5, 243.5] | 221.0 [218.5, 223.5] | 223.0 [216.4, 229.6] |" in row
    assert row.endswith("| +2.0 [-2.3, +6.3], median +1.0, 3 seeds |")
    assert seed_check_table({}, results, [{"name": AMP}], "mdrc_paper") == []


def test_the_meta_report_runs_only_reptile_blind_and_shows_it_beside_its_oracle_column():
    from mdrc_rl.studies import meta_report

    cfg = SimpleNamespace(closed_loop_models=["single-source", "reptile"], attacks=["gaussian:scale=3.5"],
                          controllers=[AMP])  # fmt: skip
    models = {"single-source": "jinan_2", "reptile": "runs/store/recovery_model/reptile__x--0.pt"}
    assert list(meta_report._columns(cfg, models)) == ["undefended", "single-source", "reptile", "reptile blind"]
    gaussian = option_from_spec("attack", "gaussian:scale=3.5")

    def episode(attack, defense, att, seed):
        config = {"attack": attack or {"name": "none"}, "defense": defense or {"name": "none"},
                  "controller": {"name": AMP, "checkpoint_sha256": None}}  # fmt: skip
        return {"att": att + seed, "seed": seed, "controller": AMP, "config": config}

    oracle = {"name": "mdrc", "model": models["reptile"], "noise_std": "from_attack"}
    cells = [(None, None, 300.0), (gaussian, None, 330.0), (gaussian, {"name": "mdrc", "model": "jinan_2"}, 310.0),
             (gaussian, oracle, 312.0), (gaussian, {**oracle, "noise_std": "estimate"}, 318.0)]  # fmt: skip
    run_ = {"models": models, "closed": [episode(a, d, att, s) for a, d, att, s in
                                          ((a, d, att, s) for a, d, att in cells for s in (0, 1))]}  # fmt: skip
    table = "\n".join(meta_report._closed_loop(cfg, run_, "hangzhou_1", [0, 1]))
    assert "| attack | undefended | single-source | reptile | reptile blind |" in table
    assert "| Gaussian 3.5 | 330.5 [324.1, 336.9] (1.10×) | 310.5 [304.1, 316.9] (1.03×) | 312.5 [306.1, 318.9] (1.04×) | 318.5 [312.1, 324.9] (1.06×) |" in table
    summary = "\n".join(meta_report._summary(cfg, {"hangzhou": {**run_, "held": {}}}, [0, 1]))
    assert "| hangzhou | 1.10× | 1.03× | 1.04× | 1.06× |" in summary


@pytest.mark.parametrize("command", ["recovery_report", "any_city_report", "meta_report"])
def test_the_experiments_still_load(command):
    from mdrc_rl.cli import load_command_config as load_config

    cfg = load_config(command)
    if command == "recovery_report":
        assert dict(cfg.defenses)["MDRC blind"] == "mdrc_paper:noise_std=estimate" and cfg.closed_loop_defense == "mdrc_paper"
