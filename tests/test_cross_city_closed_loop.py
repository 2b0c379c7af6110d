"""The closed-loop contest script (``scripts/cross_city_closed_loop.py``): its arguments are checked before any episode runs."""

from __future__ import annotations

from pathlib import Path

import pytest
from repo_scripts import load_script

ROOT = Path(__file__).resolve().parents[1]


def _script():
    return load_script("cross_city_closed_loop")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--rescaled", "nope"], "are not labels of --models"),
        (["--rescaled", "j2"], "must name model files"),
        (["--rescaled", "pc", "--rescale-samples", "0"], "positive count"),
        (["--seeds", "0", "100"], "is an evaluation seed"),
    ],
)
def test_bad_arguments_are_refused_before_anything_runs(tmp_path, capsys, extra, message):
    argv = ["--cities", "jinan_1", "--models", "j2=jinan_2", "pc=some/model.pt,repaint_eta=0.0",
            "--store", str(tmp_path / "store"), "--model-store", str(tmp_path / "models"), *extra]  # fmt: skip
    with pytest.raises(SystemExit):
        _script().main(argv)
    assert message in capsys.readouterr().err
    assert not (tmp_path / "store").exists()


def test_rescaled_spec_keeps_the_defense_options_and_renders_without_the_artefact(tmp_path, capsys):
    script = _script()
    model = ROOT / "docs/results/models/cross_city/mdrc__cc_pooled27.pt"
    argv = ["--cities", "jinan_1", "--models", f"pc={model},repaint_eta=0.0", "--rescaled", "pc", "--seeds", "0",
            "--store", str(tmp_path / "store"), "--model-store", str(tmp_path / "models"), "--render-only",
            "--out", str(tmp_path / "page.md")]  # fmt: skip
    assert script.main(argv) == 0
    err = capsys.readouterr().err
    assert "jinan_1" in err and "holds no recording" in err  # render-only: reported, nothing collected or trained
    page = (tmp_path / "page.md").read_text()
    assert "Rescaled in each network from 100 clean decisions" in page and ": pc." in page
    assert "| pc oracle" not in page  # left out, never run or shown un-rescaled
