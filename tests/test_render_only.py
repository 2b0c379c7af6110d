"""``--render-only``: a report from the records alone, refused when none is there, warned when some are not; nothing run."""

from __future__ import annotations

import pytest

from mdrc_rl.cli import main
from mdrc_rl.runs.records import example_result
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.studies.render_only import require_records

GRID = ["--scenarios", "grid2x2", "--controllers", "advanced_max_pressure", "--seeds", "0", "env.episode_seconds=300", "--quiet"]

EPISODE = example_result("episode")


def test_require_records_counts_what_is_missing(tmp_path, capsys):
    store = ResultStore(tmp_path)
    store.put("episode", {"seed": 0}, EPISODE)
    assert store.get("episode", {"seed": 0}) and store.get("episode", {"seed": 1}) is None
    require_records("mdrc x-report store=s --render-only", store)  # one of two found: rendered, with a warning
    assert "1 of the 2 records" in capsys.readouterr().err
    other = ResultStore(tmp_path / "other")
    assert other.get("episode", {"seed": 0}) is None and other.get("episode", {"seed": 1}) is None
    with pytest.raises(ValueError, match=r"all 2 of the records .*2 of 2 episode records.*`mdrc x-report store=s`"):
        require_records("mdrc x-report store=s --render-only", other)
    store.put("episode", {"seed": 1}, example_result("episode", att=2.0))  # stored since: found
    require_records("mdrc x-report", store)
    store.get("fidelity", {"seed": 2})
    require_records("mdrc x-report", store, ignore=("fidelity",))


def test_render_only_of_an_empty_store_refuses_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    report = tmp_path / "out" / "attacks.md"
    args = ["attacks-report", *GRID, "--attacks", "mask_25", "--store", str(tmp_path / "empty"), "--report", str(report)]
    assert main([*args, "--render-only"]) == 2
    err = capsys.readouterr().err
    assert "mdrc: error: render_only: all 2 of the records this report reads are missing" in err
    assert "compute them with `mdrc attacks-report`" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no page, no figures, no ./docs/results


def test_render_only_renders_a_complete_store_and_says_what_a_partial_one_lacks(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    report = tmp_path / "out" / "attacks.md"
    where = ["--store", str(tmp_path / "store"), "--report", str(report)]
    args = ["attacks-report", *GRID, "--attacks", "mask_25", *where]
    assert main(args) == 0
    # figures_dir defaults to figures/ beside the report, whatever the current folder
    assert (tmp_path / "out" / "figures" / "attacks_ratio.png").is_file() and not (tmp_path / "docs").exists()
    page = report.read_text()
    assert main([*args, "--render-only"]) == 0
    assert report.read_text().replace(" --render-only", "") == page
    capsys.readouterr()
    assert main(["attacks-report", *GRID, "--attacks", "mask_25", "mask_50", *where, "--render-only"]) == 0
    assert "warning: render_only: 1 of the 3 records" in capsys.readouterr().err
    partial = report.read_text()
    assert partial.count("–") > page.count("–")  # the cell never run shows as such


def test_a_recording_that_may_not_be_collected_is_an_error_not_a_sumo_run(tmp_path, monkeypatch):
    import importlib

    from mdrc_rl.collectors.recordings import recording, recording_config

    collect = importlib.import_module("mdrc_rl.collectors.collect")  # the module (the package exports a function of that name)

    def no_sumo(*args, **kwargs):
        raise AssertionError("collected under render_only")

    monkeypatch.setattr(collect, "collect_city", no_sumo)
    with pytest.raises(ValueError, match="holds no recording grid2x2__advanced_max_pressure__seeds0; run without render_only"):
        recording(ResultStore(tmp_path), recording_config("grid2x2", "advanced_max_pressure", [0]), collect=False)
    assert not tmp_path.joinpath("trajectories").exists()
