"""Smoke test of ``benchmarks/bench_defenses.py`` on a tiny configuration (it records jinan_1 in SUMO)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from mdrc_rl.diffusion.checkpoint import shipped_recovery

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_defenses.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_defenses", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.sumo
def test_tiny_run_writes_ratios_to_mdrc(tmp_path):
    out = tmp_path / "bench.md"
    _bench().main(["--cities", "jinan_1", "--defenses", "mdrc_paper", "hold", "dmbp:model={target}", "--attacks", "mask_25",
                   "--decisions", "2", "--slow-decisions", "1", "--target-model", f"jinan_1={shipped_recovery('jinan_2')}",
                   "--out", str(out)])  # fmt: skip
    result = json.loads(out.with_suffix(".json").read_text())
    cells = {c["defense"]: c for c in result["cities"]["jinan_1"]["cells"]}
    assert set(cells) == {"mdrc_paper", "hold", "dmbp"}
    assert cells["mdrc_paper"]["ratio_to_mdrc"] == 1.0
    assert all(c["decisions_timed"] == 2 and len(c["seconds"]) == 2 for c in cells.values())
    text = out.read_text()
    assert "| mdrc_paper | " in text and "(1.00)" in text and "mask 25% (W)" in text


@pytest.mark.sumo
def test_missing_target_model_skips_its_defenses(tmp_path):
    out = tmp_path / "bench.md"
    result = _bench().main(["--cities", "jinan_1", "--defenses", "mdrc_paper", "robustlight:model={target},repeats={repeats}",
                            "--attacks", "gaussian:scale=3.5", "--decisions", "1", "--store", str(tmp_path / "empty"),
                            "--out", str(out)])  # fmt: skip
    city = result["cities"]["jinan_1"]
    assert [c["defense"] for c in city["cells"]] == ["mdrc_paper"] and city["skipped"] == ["robustlight"]
    assert "Not timed: robustlight" in out.read_text()
    assert "mdrc train-recovery --method robustlight --scenario jinan_1" in city["missing"]


def test_labels_drop_the_per_city_model():
    bench = _bench()
    assert bench.label_of("robustlight:model={target},repeats={repeats}") == "robustlight"
    assert bench.label_of("mdrc:steps=8") == "mdrc:steps=8"
