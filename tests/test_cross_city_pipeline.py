"""The cross-city recipe in one command (``scripts/cross_city_pipeline.py``): corpus, episodes, pooled model, resumable."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from repo_scripts import load_script

ROOT = Path(__file__).resolve().parents[1]


def _script():
    return load_script("cross_city_pipeline")


def test_one_command_makes_a_model_that_names_its_corpus_and_resumes(tmp_path):
    from mdrc_rl.collectors import CityBuffer
    from mdrc_rl.diffusion.checkpoint import read_recovery

    script = _script()
    out = tmp_path / "cc"
    argv = ["--out", str(out), "--networks", "2", "--seed", "3", "--duration", "300", "--name", "t", "--min-arrived", "0",
            "--train", "meta_epochs=1", "inner_steps=1", "buffer_per_intersection=40", "val_fraction=0",
            f"out_dir={tmp_path / 'meta'}", "logger=none"]  # fmt: skip
    assert script.main(argv) == 0
    log = json.loads((out / "pipeline.json").read_text())
    assert [s["step"].split()[0] for s in log["runs"][0]["steps"]] == ["corpus", *["collect"] * 4, "meta-train"]
    model = read_recovery(tmp_path / "meta" / "t" / "mdrc__t.pt")
    networks = model["extra"]["source"]["networks"]
    assert len(networks) == 2 and {n["corpus"]["seed"] for n in networks} == {3}
    network = networks[0]
    assert network["corpus"]["folder"] == str(out / "corpus")
    city = out / "buffers" / network["city"]
    assert len(CityBuffer.open(city).episodes()) == 4
    assert script.main(argv) == 0  # again: the corpus is kept, no episode is collected twice, training resumes
    assert len(CityBuffer.open(city).episodes()) == 4
    assert [s["step"] for s in json.loads((out / "pipeline.json").read_text())["runs"][1]["steps"]][0].startswith("collect")
    with pytest.raises(SystemExit):
        script.main([*argv[:2], "--networks", "3", *argv[4:]])  # another corpus in the same folder is refused


def test_cities_without_a_probe_or_a_bad_share_are_refused():
    script = _script()
    with pytest.raises(ValueError, match="no probe episode"):
        script.trained_cities({"cities": [{"name": "a"}]}, 0.8)
    with pytest.raises(SystemExit):
        script.main(["--out", "x", "--min-arrived", "1.5"])
