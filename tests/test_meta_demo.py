"""The end-to-end demo pipeline (collect, meta-train, few-shot, closed loop) on tiny cities."""

from __future__ import annotations

import json
import shutil


def test_the_demo_pipeline_end_to_end_on_tiny_cities(grid2x2, tmp_path):
    from mdrc_rl.cli import main

    for name in ("town", "village"):  # two more cities by file (grid2x2's network, other names)
        shutil.copy(grid2x2.net_file, tmp_path / f"{name}.net.xml")
        shutil.copy(grid2x2.route_file, tmp_path / f"{name}.rou.xml")
        (tmp_path / f"{name}.sumocfg").write_text(f'<configuration><input><net-file value="{name}.net.xml"/>'
                                                  f'<route-files value="{name}.rou.xml"/></input></configuration>')  # fmt: skip
    tiny = ["meta_epochs=1", "fewshot_steps=2", "samples=10", "env.episode_seconds=150", "workers=1"]
    args = ["demo", "--sources", "grid2x2", str(tmp_path / "town.sumocfg"), "--target", str(tmp_path / "village.sumocfg"),
            f"buffers={tmp_path / 'buffers'}", f"store={tmp_path / 'store'}", f"model_store={tmp_path / 'models'}",
            "--out-dir", str(tmp_path / "out"), "--quiet", *tiny]  # fmt: skip
    assert main(args) == 0
    table = (tmp_path / "out" / "meta_demo.md").read_text()
    assert "zero-shot MDRC" in table and "few-shot MDRC (K=10)" in table and (tmp_path / "out" / "meta_demo.png").is_file()
    rows = json.loads((tmp_path / "out" / "meta_demo.json").read_text())["rows"]
    assert len(rows) == 1 + 2 * 3 and all(r["att"] > 0 for r in rows)
    assert sorted(p.name for p in (tmp_path / "buffers").iterdir()) == ["grid2x2", "town", "village"]
    models = sorted(p.name for p in (tmp_path / "models" / "recovery_model").glob("*.pt"))
    assert len(models) == 2 and models[0].startswith("demo_reptile__grid2x2+town")
    # A rerun trains and collects nothing new.
    assert main(args) == 0
    assert sorted(p.name for p in (tmp_path / "models" / "recovery_model").glob("*.pt")) == models


def test_the_demos_write_into_git_ignored_folders_by_default():
    """``make demo`` in a fresh clone leaves it clean; docs/results/demo is the published copy, made on purpose."""
    from pathlib import Path

    from mdrc_rl.cli import load_command_config as load_config

    ignored = {line.strip() for line in (Path(__file__).parents[1] / ".gitignore").read_text().splitlines()}
    assert "/runs/" in ignored
    for command in ("demo", "defense_demo"):
        cfg = load_config(command, [])
        assert Path(cfg.out_dir).parts[0] == "runs" and Path(cfg.store).parts[0] == "runs", command
    assert load_config("demo", ["out_dir=docs/results/demo"]).out_dir == "docs/results/demo"
