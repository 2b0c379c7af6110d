"""Attacks between real SUMO sensors and controllers: closed-loop runs, CLI, report."""

from __future__ import annotations

import json

import pytest
import torch
from torchrl.envs import Compose, TransformedEnv, check_env_specs

from mdrc_rl import keys
from mdrc_rl.cli import main
from mdrc_rl.controllers import make_controller
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.runs import run_episode
from mdrc_rl.transforms import FaultDetector, MADAttack, RandomChannelFailureAttack

pytestmark = pytest.mark.sumo
SHORT = {"episode_seconds": 600}


def test_sumo_env_with_attacks_passes_torchrl_checks(grid2x2):
    env = TrafficSignalEnv(grid2x2, episode_seconds=150)
    try:
        policy = make_controller("advanced_max_pressure", env)
        t_env = TransformedEnv(
            env,
            Compose(MADAttack(policy, 3.5, queries=8, seed=0), RandomChannelFailureAttack(0.25, seed=0), FaultDetector(0.8, seed=0)),
        )
        check_env_specs(t_env)
        rollout = t_env.rollout(5, policy)
        obs, clean = rollout["next", "agents", "observation"], rollout["next", "agents", "observation_clean"]
        failed = rollout["next", "agents", "sensor_failed"]
        assert obs[failed].abs().sum() == 0
        assert ((obs - clean)[~failed & rollout["next", "agents", "valid"]].abs() - 3.5).abs().max() < 1e-4
        assert torch.equal(rollout["agents", "phase"][1:], rollout["next", "agents", "phase"][:-1])
    finally:
        env.close()


def test_fixed_time_is_unaffected_and_pressure_control_suffers(grid2x2):
    clean_ft = run_episode(grid2x2, "fixed_time", 0, progress=False, **SHORT)
    attacked_ft = run_episode(grid2x2, "fixed_time", 0, attack={"name": "gaussian", "scale": 4.0}, progress=False, **SHORT)
    for metric in ("att", "throughput", "awt"):
        assert attacked_ft[metric] == clean_ft[metric]  # it never reads its sensors
    assert attacked_ft["attack"] == "gaussian_4.0" and attacked_ft["attack_seconds_per_decision"] > 0
    clean = run_episode(grid2x2, "advanced_max_pressure", 0, progress=False, **SHORT)
    masked = run_episode(grid2x2, "advanced_max_pressure", 0, attack={"name": "sensor_failure", "directions": ["W", "E"]}, progress=False, **SHORT)
    assert masked["att"] > clean["att"]


def test_simulate_takes_an_attack_override(tmp_path, capsys):
    out = tmp_path / "m.json"
    code = main(["simulate", "--scenario", "grid2x2", "--quiet", "--out", str(out),
                 "attack=minq", "attack.scale=4.0", "attack.queries=8", "env.episode_seconds=300"])  # fmt: skip
    assert code == 0
    assert json.loads(out.read_text())["attack"] == "minq_4.0_q8r4"
    assert main(["simulate", "--scenario", "grid2x2", "--quiet", "attack=fgsm"]) != 0


def test_attacks_report_runs_resumes_and_plots(tmp_path, capsys):
    store = tmp_path / "store"
    args = ["attacks-report", "--scenarios", "grid2x2", "--controllers", "advanced_max_pressure",
            "--attacks", "uniform:scale=4.0", "mask_25", "--seeds", "0", "--store", str(store),
            f"figures_dir={tmp_path / 'f'}", "--report", str(tmp_path / "attacks.md"), "--quiet",
            "env.episode_seconds=300"]  # fmt: skip
    assert main(args) == 0
    report = (tmp_path / "attacks.md").read_text()
    assert "| uniform 4.0 |" in report and "| mask 25% (W) |" in report
    assert (tmp_path / "f" / "attacks_ratio.png").stat().st_size > 1000
    files = sorted(p.name.split("--")[0] for p in (store / "episode").iterdir())
    assert files == ["grid2x2__advanced_max_pressure__seed0",
                     "grid2x2__advanced_max_pressure__sensor_failure_W__seed0",
                     "grid2x2__advanced_max_pressure__uniform_4.0__seed0"]  # fmt: skip
    stamps = {p: p.stat().st_mtime_ns for p in (store / "episode").iterdir()}
    assert main(args) == 0  # resumes: nothing is run again
    assert {p: p.stat().st_mtime_ns for p in (store / "episode").iterdir()} == stamps
    assert main([*args[:6], "gaussian:sigma=2", *args[8:]]) == 2
    assert "bad change 'sigma=2'" in capsys.readouterr().err


def test_a_learned_controller_can_be_attacked(grid2x2):
    """MAD queries a Q-network policy (its action values come from QValueModule)."""
    from mdrc_rl.controllers.learned import q_network_for_env, q_policy

    env = TrafficSignalEnv(grid2x2, episode_seconds=60)
    try:
        policy = q_policy(q_network_for_env("advanced_mplight", env), env.n_agents, 4)
        t_env = TransformedEnv(env, MADAttack(policy, 3.5, queries=8, seed=0))
        td = t_env.reset()
        assert keys.OBSERVATION_CLEAN in td.keys(True)
        assert t_env.transform._uses_q_network(policy(td.clone()))
        t_env.rollout(3, policy)
    finally:
        env.close()
