"""The mdrc command line, run in-process on the synthetic grid."""

from __future__ import annotations

import json

import pytest

from mdrc_rl.cli import main
from mdrc_rl.evaluation.grid import result_path, run_grid

pytestmark = pytest.mark.sumo


def test_scenarios_lists_every_registered_name(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("jinan_1", "hangzhou_2", "newyork_1", "cologne8", "grid2x2"):
        assert name in out


def test_simulate_prints_and_writes_metrics(tmp_path, capsys):
    out = tmp_path / "m.json"
    code = main([
        "simulate", "--scenario", "grid2x2", "--controller", "max_pressure", "--seed", "1",
        "--out", str(out), "--quiet", "env.episode_seconds=150",
    ])  # fmt: skip
    assert code == 0
    result = json.loads(out.read_text())
    assert result["decisions"] == 10 and result["seed"] == 1
    assert result["controller"] == "max_pressure" and result["att"] > 0
    assert "ATT (s)" in capsys.readouterr().out


def test_unknown_names_are_clear_errors(capsys):
    assert main(["simulate", "--scenario", "atlantis"]) == 2
    assert "jinan_1" in capsys.readouterr().err
    assert main(["simulate", "--scenario", "grid2x2", "--controller", "colight"]) == 2
    assert "max_pressure" in capsys.readouterr().err


def test_grid_resumes_without_rerunning(tmp_path):
    run_grid(["grid2x2"], ["fixed_time"], [0], tmp_path, progress=False, episode_seconds=60)
    path = result_path(tmp_path, "grid2x2", "fixed_time", 0)
    first = path.stat().st_mtime_ns
    results = run_grid(["grid2x2"], ["fixed_time"], [0], tmp_path, progress=False, episode_seconds=60)
    assert path.stat().st_mtime_ns == first
    assert results[0]["decisions"] == 4
