"""The source corpus (``mdrc corpus``): deterministic from its seed, a full manifest, cities that load and map."""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import pytest

import mdrc_rl
from mdrc_rl.cli import main
from mdrc_rl.scenarios.corpus import (
    KINDS,
    MANIFEST,
    corpus_sumocfgs,
    draw_recipe,
    generate_corpus,
    sumo_version,
)
from mdrc_rl.scenarios.files import read_sumocfg

#: Short episodes keep the demand (and so the test) small; the networks are the corpus's own draws.
SECONDS = 300.0


def _hashes(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}  # fmt: skip


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("corpus") / "a"
    generate_corpus(out, 3, seed=7, duration=SECONDS)
    return out


def test_the_same_seed_gives_the_same_files(corpus, tmp_path):
    generate_corpus(tmp_path / "b", 3, seed=7, duration=SECONDS)
    first, second = _hashes(corpus), _hashes(tmp_path / "b")
    assert first == second
    assert len(first) == 3 * 3 + 1  # net, routes, sumocfg per city, and the manifest
    assert draw_recipe(8, 0) != draw_recipe(7, 0) and draw_recipe(7, 0, attempt=1) != draw_recipe(7, 0)


def test_the_manifest_names_every_parameter_and_file(corpus):
    manifest = json.loads((corpus / MANIFEST).read_text())
    assert (manifest["seed"], manifest["networks"], manifest["sumo_version"]) == (7, 3, sumo_version())
    assert manifest["episode"] == {"begin": 0.0, "end": SECONDS} and manifest["dropped"] == []
    assert [c["kind"] for c in manifest["cities"]] == list(KINDS)
    for city in manifest["cities"]:
        recipe = draw_recipe(7, city["index"], city["attempt"])
        assert {k: city[k] for k in recipe if k != "demand"} == {k: v for k, v in recipe.items() if k != "demand"}
        assert recipe["demand"].items() <= city["demand"].items() and city["demand"]["vehicles"] > 0
        folder = corpus / city["name"]
        assert city["files"] == {name: hashlib.sha256((folder / name).read_bytes()).hexdigest() for name in city["files"]}
        assert city["signals"]["count"] > 0 and sum(city["signals"]["arms"].values()) == city["signals"]["count"]
        cfg = read_sumocfg(corpus / city["sumocfg"])
        assert (cfg["begin"], cfg["end"], cfg["ignored"]) == (0.0, SECONDS, [])
        assert b"generated on" not in (folder / f"{city['name']}.net.xml").read_bytes()  # no timestamp
    assert corpus_sumocfgs(corpus) == [corpus / c["sumocfg"] for c in manifest["cities"]]


def test_a_generated_city_runs_an_episode(corpus):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # signals skipped as unmappable are named in a warning
        env = mdrc_rl.make_env(str(corpus_sumocfgs(corpus)[2]), episode_seconds=60, unmappable="skip")
    try:
        td = env.rollout(10)
        assert td["agents", "observation"].shape[1:3] == (env.n_agents, 12) and bool(td["agents", "valid"].any())
    finally:
        env.close()


def test_refused_cities_are_drawn_again_then_dropped(tmp_path):
    calls = []

    def refuse_first(path: Path) -> dict:
        calls.append(path.name)
        if len(calls) == 1:
            raise ValueError("refused")
        return {"mapped": 1}

    manifest = generate_corpus(tmp_path / "again", 2, seed=1, duration=SECONDS, check=refuse_first)
    assert [(c["index"], c["attempt"]) for c in manifest["cities"]] == [(0, 1), (1, 0)]
    assert manifest["cities"][0]["rejected_attempts"] == [{"attempt": 0, "reason": "refused"}]
    none_map = generate_corpus(tmp_path / "drop", 1, seed=1, duration=SECONDS, check=lambda path: {"mapped": 0})
    assert none_map["cities"] == [] and [len(d["attempts"]) for d in none_map["dropped"]] == [3]
    assert not any(p.is_dir() for p in (tmp_path / "drop").iterdir())  # the refused folders are gone


def test_corpus_command_checks_the_mapping_in_a_worker(tmp_path, capsys):
    out = tmp_path / "cmd"
    assert main(["corpus", "--out", str(out), "--networks", "1", "--seed", "3", f"duration={SECONDS}", "--quiet",
                 "probe=max_pressure"]) == 0  # fmt: skip
    manifest = json.loads((out / MANIFEST).read_text())
    mapping, probe = manifest["cities"][0]["mapping"], manifest["cities"][0]["probe"]
    assert manifest["checked"] and mapping["mapped"] + len(mapping["skipped"]) == mapping["signals"] >= 1
    assert sum(mapping["channels"].values()) == mapping["mapped"]
    assert probe["controller"] == "max_pressure" and 0 < probe["arrived"] <= 1 and probe["att"] > 0
    assert "corpus3_000_grid" in capsys.readouterr().out
    with pytest.raises(ValueError, match="networks must be an integer >= 1"):
        generate_corpus(out, 0)
    for bad in ("networks=0", "duration=0", f"out={tmp_path / 'cmd' / MANIFEST}", "probe=advanced_mplight"):  # refused first
        assert main(["corpus", f"out={out}", bad] if not bad.startswith("out=") else ["corpus", bad]) == 2
    assert "must be" in capsys.readouterr().err


def test_collect_takes_every_city_of_a_corpus(corpus, tmp_path, monkeypatch):
    import mdrc_rl.collectors

    got = []
    monkeypatch.setattr(mdrc_rl.collectors, "collect", lambda cities, *a, **k: got.extend(cities) or {})
    assert main(["collect", "--corpus", str(corpus), "--scenarios", "grid2x2", f"root={tmp_path / 'b'}", "--quiet"]) == 0
    assert [Path(c["name"]).name for c in got] == ["grid2x2", *(p.name for p in corpus_sumocfgs(corpus))]
    assert [c["unmappable"] for c in got] == ["error", "skip", "skip", "skip"]
    with pytest.raises(ValueError, match="holds no corpus.json"):
        corpus_sumocfgs(tmp_path)
    for manifest in ("{", '{"cities": [{"name": "../../elsewhere"}]}', '{"cities": [{"name": "gone"}]}'):
        (tmp_path / MANIFEST).write_text(manifest)
        with pytest.raises(ValueError, match="not a corpus manifest|is missing"):
            corpus_sumocfgs(tmp_path)


def test_a_model_s_sources_name_their_corpus(corpus, tmp_path):
    """A source buffer of a corpus city names the corpus (folder, seed, manifest sha256) in a model's provenance."""
    from mdrc_rl.collectors.buffers import source_network

    city = corpus_sumocfgs(corpus)[0]
    root = tmp_path / "buffers"
    assert main(["collect", "--scenarios", f"{city}:unmappable=skip", "--seeds", "0", f"root={root}", "--quiet"]) == 0
    network = source_network(root / city.stem)
    assert network["city"] == city.stem
    assert network["corpus"] == {"folder": str(corpus), "seed": 7,
                                 "manifest_sha256": hashlib.sha256((corpus / MANIFEST).read_bytes()).hexdigest()}  # fmt: skip
    assert network["scenario"]["files_sha256"][f"{city.stem}.net.xml"] == hashlib.sha256(
        city.with_name(f"{city.stem}.net.xml").read_bytes()).hexdigest()  # fmt: skip
