"""The mdrc command line, run in-process on the synthetic grid (and once as an installed script)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mdrc_rl.cli import main, split_overrides

pytestmark = pytest.mark.sumo


def test_scenarios_lists_every_registered_name(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("jinan_1", "hangzhou_2", "newyork_1", "cologne8", "grid2x2"):
        assert name in out


def test_simulate_prints_and_writes_metrics(tmp_path, capsys):
    out = tmp_path / "m.json"
    # Overrides may stand anywhere on the line, before and between flags.
    code = main(["simulate", "env.episode_seconds=150", "--scenario", "grid2x2", "--controller", "max_pressure",
                 "seed=1", "--out", str(out), "--quiet"])  # fmt: skip
    assert code == 0
    result = json.loads(out.read_text())
    assert result["decisions"] == 10 and result["seed"] == 1
    assert result["controller"] == "max_pressure" and result["att"] > 0
    assert "ATT (s)" in capsys.readouterr().out


def test_simulate_runs_the_defense_group(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["simulate", "--scenario", "grid2x2", "attack=mask_50", "defense=mdrc", "env.episode_seconds=60",
                 "--quiet", "--out", str(out)]) == 0  # fmt: skip
    result = json.loads(out.read_text())
    assert result["defense"] == "mdrc_jinan_2_T150_estimate_trust4_conserve2_spread_silent6_floor3_tail2.5_phase2_offset1_phaseown_eta1_warmempty" and result["attack"] == "sensor_failure_WE"
    assert result["defense_seconds_per_decision"] > 0
    header, row = capsys.readouterr().out.splitlines()[:2]  # the table says what the ATT was measured under
    assert header.split()[:5] == ["scenario", "controller", "attack", "defense", "seed"]
    assert row.split()[:5] == ["grid2x2", "advanced_max_pressure", "sensor_failure_WE", "mdrc_jinan_2_T150_estimate_trust4_conserve2_spread_silent6_floor3_tail2.5_phase2_offset1_phaseown_eta1_warmempty", "0"]


def test_compare_table_has_a_row_per_controller_with_its_attack(capsys):
    assert main(["compare", "--scenario", "grid2x2", "--controllers", "fixed_time", "max_pressure", "--seeds", "0", "1",
                 "attack=gaussian", "env.episode_seconds=60", "--quiet"]) == 0  # fmt: skip
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:5] == ["scenario", "controller", "attack", "defense", "seed"]
    assert [line.split()[1:4] for line in lines[1:3]] == [["fixed_time", "gaussian_3.5", "none"], ["max_pressure", "gaussian_3.5", "none"]]


def test_unknown_names_and_bad_values_are_clear_errors(capsys, tmp_path, monkeypatch):
    from mdrc_rl.runs import grid

    monkeypatch.setattr(grid, "run_config", lambda *a, **k: pytest.fail("ran before checking its input"))
    cases = [
        (["simulate", "--scenario", "atlantis"], "jinan_1"),
        (["simulate", "--controller", "colight"], "max_pressure"),
        (["simulate", "+defense=mdrc"], "defense"),
        (["simulate", "--seed", "99999999999"], "seed must be an integer"),
        (["simulate", "env.episode_seconds=0"], "episode_seconds"),
        (["simulate", "env.episode_seconds=1e12"], "episode_seconds"),
        (["simulate", "--out", str(tmp_path)], "is a directory"),
        (["simulate", "--seed", "1", "seed=2"], "both as a flag and as key=value"),
        (["simulate", "attack=mad", "attack.knows_defense=true", "--scenario", "grid2x2"], "no defense"),
        (["train-recovery", "history=0"], "history"),
        (["train-recovery", "epochs=-1"], "epochs"),
        (["train-recovery", "batch_size=0"], "batch_size"),
        (["train-recovery", "seed=abc"], "seed=abc"),
        (["train-controller", "rounds=0"], "rounds"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        assert message in capsys.readouterr().err, argv


def test_show_config_prints_the_composed_config(capsys):
    assert main(["simulate", "defense=mdrc", "defense.steps=8", "--show-config", "--seed", "4"]) == 0
    out = capsys.readouterr().out
    assert "steps: 8" in out and "seed: 4" in out and "name: mdrc" in out


def test_split_overrides_keeps_attack_specs_as_flag_values():
    rest, overrides = split_overrides(["--attacks", "mad:scale=4.0,queries=8", "mask_25", "seeds=[0]"])
    assert rest == ["--attacks", "mad:scale=4.0,queries=8", "mask_25"] and overrides == ["seeds=[0]"]


def test_train_recovery_refuses_data_of_another_city(tmp_path, capsys):
    from mdrc_rl.collectors import collect_trajectories, save_trajectories

    data = save_trajectories(collect_trajectories("grid2x2", seeds=(0,), episode_seconds=150, progress=False), tmp_path / "g.pt")
    assert main(["train-recovery", "--scenario", "jinan_2", f"data={data}", "--ship", f"out_dir={tmp_path}"]) == 2
    assert "holds trajectories of 'grid2x2', not of scenario 'jinan_2'" in capsys.readouterr().err


def test_defense_demo_smoke(tmp_path):
    out = tmp_path / "demo"
    assert main(["defense-demo", "--scenario", "grid2x2", "env.episode_seconds=90", f"out_dir={out}",
                 f"store={tmp_path / 'store'}", "--quiet"]) == 0  # fmt: skip
    text = (out / "demo.md").read_text()
    assert "| clean |" in text and "| Gaussian 3.5 |" in text and "| Gaussian 3.5 + MDRC |" in text
    assert (out / "demo_recovery.png").stat().st_size > 1000
    assert len(json.loads((out / "demo.json").read_text())) == 3
    records = [json.loads(p.read_text()) for p in (tmp_path / "store" / "episode").glob("*.json")]
    assert len(records) == 3 and all(r["machine"]["torch"] and r["machine"]["sumo"] for r in records)  # as the runner's


def test_installed_mdrc_runs_outside_the_repo(tmp_path):
    """The console script from another directory: configs come from the package, not the cwd."""
    mdrc = Path(sys.executable).parent / "mdrc"  # the console script of the interpreter running the tests
    out = tmp_path / "m.json"
    proc = subprocess.run([mdrc, "simulate", "--scenario", "grid2x2", "env.episode_seconds=60", "--quiet",
                           "--out", str(out)], cwd=tmp_path, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert json.loads(out.read_text())["decisions"] == 4


def test_scenarios_inspect_shows_every_signal_with_its_channels_and_phases(capsys):
    """Cologne8 has irregular junctions: missing approaches and phases with no movement."""
    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.envs.inspect import describe_signals

    assert main(["scenarios", "inspect", "cologne8"]) == 0
    out = capsys.readouterr().out
    env = TrafficSignalEnv("cologne8", episode_seconds=30)
    try:
        rows = describe_signals(env)
        valid = env.valid
    finally:
        env.close()
    assert [r["tls"] for r in rows] == list(env.tls_ids) and out.count("signal ") == len(rows) == 8
    for row, mask in zip(rows, valid, strict=True):
        assert len(row["channels"]) == int(mask.sum())
        assert f"signal {row['tls']}: {int(mask.sum())} of 12 channels" in out
    assert any(len(r["channels"]) < 12 for r in rows) and "(unavailable)" in out
    assert main(["scenarios", "inspect", "atlantis"]) == 2
