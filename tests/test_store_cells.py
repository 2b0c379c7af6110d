"""mdrc_rl.runs.stored_cells and scripts/store_cells.py: a table from the committed episode records, without their model or network files."""

from __future__ import annotations

from pathlib import Path

import pytest
from repo_scripts import load_script

from mdrc_rl.runs import stored_cells

STORE = Path(__file__).resolve().parents[1] / "docs" / "results" / "store"
GRID = "corpus2000_000_grid"
JINAN_2 = "jinan_2=model=jinan_2,noise_std=from_attack,steps=4,repaint_steps=10,repaint_eta=1.0,resamples=2,ensemble=1"


@pytest.fixture(scope="module")
def script():
    return load_script("store_cells")


def test_page_from_the_committed_records(script, tmp_path):
    out = tmp_path / "page.md"
    argv = ["--store", str(STORE), "--scenarios", GRID, "--attacks", "gaussian_3.5", "--defense", JINAN_2,
            "--seeds", "0", "1", "--out", str(out)]  # fmt: skip
    assert script.main(argv) == 0
    page = out.read_text()
    # clean 105.3 s (seeds 0-1): undefended Gaussian 3.5 145.2 s, jinan_2 123.6 s (cross_city_dev_size.md)
    assert f"| {GRID} | 1.379 | 1.173 |" in page
    assert f"| {GRID} | gaussian_3.5 | undefended | 145.2 [144.7, 145.6] | 1.379 | 2 |" in page


def test_a_selection_that_matches_two_runs_is_refused(script):
    # without noise_std, the jinan_2 label also matches the records told noise 5.25
    loose = "jinan_2=model=jinan_2,steps=4,repaint_eta=1.0,resamples=2"
    cells = {"g": "gaussian_3.5"}
    with pytest.raises(ValueError, match="second record"):
        stored_cells.collect(STORE, [GRID], "advanced_max_pressure", cells, dict([stored_cells.parse_defense(loose)]), [0, 1])


@pytest.mark.parametrize("bad", ["jinan_2", "jinan_2=model", "=model=x", "a=model=x,steps"])
def test_bad_defense_specs_say_what_is_expected(script, bad):
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        stored_cells.parse_defense(bad)


def test_undefended_is_not_a_defense_label(script, capsys):
    with pytest.raises(SystemExit):
        script.main(["--store", str(STORE), "--scenarios", GRID, "--attacks", "g", "--defense", "undefended=model=x"])
    assert "undefended" in capsys.readouterr().err
