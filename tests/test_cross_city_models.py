"""The cross-city study's models never trained on a network it tests or develops on (asserted from their provenance)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "docs/results/models/cross_city"
#: The test networks of docs/results/cross_city.md, by road network (a bundled city's name prefix) ...
TEST_NETWORKS = ("hangzhou", "cologne8", "grid4x4")
#: ... and the corpus seeds of the generated test (1000) and development (2000) networks.
HELD_OUT_CORPUS_SEEDS = (1000, 2000)


def _net_sha(city: str) -> str:
    from mdrc_rl.runs.config import sumo_rl_file
    from mdrc_rl.scenarios.load import load_scenario

    spec = sumo_rl_file("nets/RESCO/grid4x4/grid4x4.sumocfg") if city == "grid4x4" else city
    return hashlib.sha256(Path(load_scenario(spec).net_file).read_bytes()).hexdigest()


def _shipped_cross_city() -> Path:
    from mdrc_rl.diffusion.checkpoint import recovery_path

    return recovery_path("cross_city")


@pytest.mark.parametrize("model", ["mdrc__cc_pooled_real.pt", "mdrc__cc_pooled_heavy7.pt", "mdrc__cc_p27_small.pt",
                                   "mdrc__cc_p27_large.pt", "shipped:cross_city"])  # fmt: skip
def test_no_source_is_a_held_out_network(model):
    from mdrc_rl.diffusion.checkpoint import read_recovery

    path = _shipped_cross_city() if model == "shipped:cross_city" else MODELS / model
    networks = read_recovery(path)["extra"]["source"]["networks"]
    assert networks, "the model records its source networks"
    held_out_nets = {_net_sha(c) for c in ("hangzhou_1", "cologne8", "grid4x4")}
    for network in networks:
        assert not network["city"].startswith(TEST_NETWORKS), network["city"]
        files = network.get("scenario", {}).get("files_sha256", {})
        assert not held_out_nets & {sha for name, sha in files.items() if name.endswith(".net.xml")}, network["city"]
        assert network.get("corpus", {}).get("seed") not in HELD_OUT_CORPUS_SEEDS, network["city"]
    corpus = [n for n in networks if "corpus" in n]
    assert corpus and {n["corpus"]["seed"] for n in corpus} == {0}  # the training corpus is named: seed 0


def test_the_shipped_cross_city_model_is_the_measured_one_with_its_results():
    """``defense.model=cross_city``: the weights of the file it names, its corpus, held-out results on networks it never saw."""
    import torch

    from mdrc_rl.diffusion.checkpoint import load_recovery, read_recovery
    from mdrc_rl.runs.store import file_sha256

    shipped = read_recovery(_shipped_cross_city())
    info = shipped["extra"]["shipped"]
    origin = ROOT / info["from"]
    assert file_sha256(origin) == info["from_sha256"]
    weights = torch.load(origin, weights_only=True)["state_dict"]
    assert weights.keys() == shipped["state_dict"].keys()
    assert all(torch.equal(weights[k], shipped["state_dict"][k]) for k in weights)
    load_recovery(_shipped_cross_city(), features=("pressure", "running"))  # it builds
    sources = {n["city"] for n in shipped["extra"]["source"]["networks"]}
    held_out = info["held_out"]
    assert set(held_out["networks"]).isdisjoint(sources) and len(held_out["networks"]) == 7
    assert "oracle" in held_out["label"]
    for row in held_out["networks"].values():  # ratios to clean, as measured: every defense helps on average
        assert 1.0 < row["model"] < row["undefended"] and 1.0 < row["jinan_2"] < row["undefended"]
    corpus = {n["corpus"]["manifest_sha256"] for n in shipped["extra"]["source"]["networks"]}
    assert len(corpus) == 1
