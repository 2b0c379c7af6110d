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


def test_a_few_shot_model_is_adapted_from_the_base_file_and_runs_with_its_options(tmp_path, monkeypatch):
    import argparse

    from mdrc_rl.studies import meta_models

    script = _script()
    bases = []

    def adapted(store, base, city, data_seed, shot, train, collect):
        bases.append(base)
        return tmp_path / f"adapted_{shot['samples']}.pt"

    monkeypatch.setattr(meta_models, "few_shot_model", adapted)
    args = argparse.Namespace(rescaled=[], target=False, ks=[50], fewshot_from="cc", data_seed=100, seeds=[0])
    models = {"cc": "some/model.pt,repaint_eta=0.0,resamples=1"}
    out = script.city_models(args, "jinan_1", models, None, run=True)
    assert bases == ["some/model.pt"]  # the file, not the spec
    assert out["cc few-shot 50"] == f"{tmp_path / 'adapted_50.pt'},repaint_eta=0.0,resamples=1"
