"""Learned controllers on a city given by files: trained there, run from its checkpoint, or transferred."""

from __future__ import annotations

import shutil

import pytest
import torch

from mdrc_rl.controllers.learned import read_checkpoint
from mdrc_rl.runs.grid import episode_config, run_config
from mdrc_rl.trainers.controller_run import train_controller


def test_train_controller_on_a_city_file_then_run_it(grid2x2, tmp_path):
    shutil.copy(grid2x2.net_file, tmp_path / "town.net.xml")
    shutil.copy(grid2x2.route_file, tmp_path / "town.rou.xml")
    (tmp_path / "town.sumocfg").write_text('<configuration><input><net-file value="town.net.xml"/>'
                                          '<route-files value="town.rou.xml"/></input></configuration>')  # fmt: skip
    cfg = str(tmp_path / "town.sumocfg")
    summary = train_controller([f"scenario={cfg}", "rounds=1", "updates_per_round=2", "episode_seconds=60",
                                f"out_dir={tmp_path / 'runs'}", "progress=false", "logger=none"])  # fmt: skip
    checkpoint = tmp_path / "runs" / "town" / "advanced_mplight" / "advanced_mplight__town.pt"
    assert summary["checkpoint"] == str(checkpoint) and read_checkpoint(checkpoint)["scenario"] == "town"
    controller = {"name": "advanced_mplight", "checkpoint": str(checkpoint)}
    config = episode_config(cfg, controller, 0, env={"episode_seconds": 60})
    assert config["controller"]["checkpoint_sha256"] and config["scenario"]["files_sha256"]
    result = run_config(config)
    assert result["scenario"] == "town" and result["decisions"] == 4
    # The same city run zero-shot with another city's checkpoint: its own record, its own weights.
    transferred = episode_config(cfg, {"name": "advanced_mplight", "transfer_from": "hangzhou_1"}, 0, env={"episode_seconds": 60})
    assert transferred["controller"]["checkpoint_sha256"] != config["controller"]["checkpoint_sha256"]
    assert torch.isfinite(torch.tensor(run_config(transferred)["att"]))


def test_train_recovery_on_a_city_file(grid2x2, tmp_path):
    from mdrc_rl.trainers.recovery_run import train_recovery

    shutil.copy(grid2x2.net_file, tmp_path / "town.net.xml")
    shutil.copy(grid2x2.route_file, tmp_path / "town.rou.xml")
    net = str(tmp_path / "town.net.xml")
    summary = train_recovery([f"scenario={net}", f"scenario.routes=[{tmp_path / 'town.rou.xml'}]", "scenario.duration=300",
                              "epochs=1", "buffer_per_intersection=20", "val_fraction=0", f"out_dir={tmp_path / 'runs'}",
                              f"store={tmp_path / 'store'}", "progress=false", "logger=none"])  # fmt: skip
    assert summary["checkpoint"].endswith("mdrc__town.pt") and summary["epochs"] == 1
    with pytest.raises(ValueError, match="replaces a bundled scenario's shipped model"):
        train_recovery([f"scenario={net}", f"scenario.routes=[{tmp_path / 'town.rou.xml'}]", "ship=true"])
