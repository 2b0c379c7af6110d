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


@pytest.mark.parametrize("model", ["mdrc__cc_pooled_real.pt", "mdrc__cc_pooled_heavy7.pt", "mdrc__cc_p27_small.pt", "mdrc__cc_p27_large.pt"])
def test_no_source_is_a_held_out_network(model):
    from mdrc_rl.diffusion.checkpoint import read_recovery

    networks = read_recovery(MODELS / model)["extra"]["source"]["networks"]
    assert networks, "the model records its source networks"
    held_out_nets = {_net_sha(c) for c in ("hangzhou_1", "cologne8", "grid4x4")}
    for network in networks:
        assert not network["city"].startswith(TEST_NETWORKS), network["city"]
        files = network.get("scenario", {}).get("files_sha256", {})
        assert not held_out_nets & {sha for name, sha in files.items() if name.endswith(".net.xml")}, network["city"]
        assert network.get("corpus", {}).get("seed") not in HELD_OUT_CORPUS_SEEDS, network["city"]
    corpus = [n for n in networks if "corpus" in n]
    assert corpus and {n["corpus"]["seed"] for n in corpus} == {0}  # the training corpus is named: seed 0
