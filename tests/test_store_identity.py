"""A record is keyed on the content of the files it read, not on where they lay (issue 23, item 9)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from repo_scripts import load_script
from test_store import small_checkpoint

from mdrc_rl.runs.grid import defense_identity, episode_config
from mdrc_rl.runs.records import example_result
from mdrc_rl.runs.store import ResultStore, canonical, config_key, identity

ROOT = Path(__file__).resolve().parents[1]
SUMOCFG = ('<configuration><input><net-file value="city.net.xml"/><route-files value="vehicles.rou.xml"/></input>'
           '<time><begin value="0"/><end value="{end}"/></time></configuration>')  # fmt: skip

EPISODE = example_result("episode")


def city_folder(folder: Path, grid2x2, end: int = 300) -> Path:
    """A city given by files: grid2x2's network and routes and a .sumocfg naming them; its .sumocfg."""
    folder.mkdir(parents=True)
    shutil.copy(grid2x2.net_file, folder / "city.net.xml")
    shutil.copy(grid2x2.route_file, folder / "vehicles.rou.xml")
    (folder / "city.sumocfg").write_text(SUMOCFG.format(end=end))
    return folder / "city.sumocfg"


def test_the_same_city_files_from_another_path_or_folder_are_one_record(tmp_path, grid2x2, monkeypatch):
    here = city_folder(tmp_path / "venv_a" / "nets", grid2x2)
    there = shutil.copytree(here.parent, tmp_path / "elsewhere" / "nets") / "city.sumocfg"
    a, b = episode_config(str(here), "fixed_time", 0), episode_config(str(there), "fixed_time", 0)
    assert a["scenario"]["name"] != b["scenario"]["name"]  # the path stays in the record, as typed
    assert set(a["scenario"]["files_sha256"]) == {"city.sumocfg", "city.net.xml", "vehicles.rou.xml"}
    assert config_key(a) == config_key(b)
    store = ResultStore(tmp_path / "store")
    store.put("episode", a, EPISODE, label="city")
    assert store.get("episode", b) == EPISODE
    monkeypatch.chdir(there.parent)  # a relative path from another working directory
    assert store.get("episode", episode_config("city.sumocfg", "fixed_time", 0)) == EPISODE


def test_an_edited_city_file_is_another_record(tmp_path, grid2x2):
    base = config_key(episode_config(str(city_folder(tmp_path / "a", grid2x2)), "fixed_time", 0))
    window = city_folder(tmp_path / "b", grid2x2, end=200)  # only the .sumocfg differs
    assert config_key(episode_config(str(window), "fixed_time", 0)) != base
    demand = city_folder(tmp_path / "c", grid2x2)
    routes = demand.parent / "vehicles.rou.xml"
    routes.write_text(routes.read_text().replace("</routes>", "<!-- edited --></routes>"))
    assert config_key(episode_config(str(demand), "fixed_time", 0)) != base


def test_a_model_copied_elsewhere_is_the_same_defense(tmp_path):
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    model = small_checkpoint(tmp_path / "a" / "m--0123.pt", seed=0)
    copy = shutil.copy(model, tmp_path / "b" / "renamed.pt")
    a = defense_identity({"name": "mdrc", "model": str(model)})
    b = defense_identity({"name": "mdrc", "model": str(copy)})
    assert a["model"] != b["model"] and identity(a) == identity(b) and "model" not in identity(a)
    cfg = dict(attack={"name": "gaussian", "scale": 3.5})
    assert config_key(episode_config("grid2x2", "fixed_time", 0, defense={"name": "mdrc", "model": str(model)}, **cfg)) == \
        config_key(episode_config("grid2x2", "fixed_time", 0, defense={"name": "mdrc", "model": str(copy)}, **cfg))
    small_checkpoint(tmp_path / "c.pt", seed=1)
    assert identity(defense_identity({"name": "mdrc", "model": str(tmp_path / "c.pt")})) != identity(a)
    # A shipped model is named, and its name stays part of the key.
    shipped = defense_identity({"name": "mdrc", "model": "jinan_2"})
    assert identity(shipped) == shipped and shipped["model"] == "jinan_2"


def test_a_controller_checkpoint_path_is_not_part_of_the_key():
    a = {"name": "advanced_mplight", "checkpoint_sha256": "ab", "checkpoint": "runs/x.pt", "transfer_from": "jinan_1"}
    b = {**a, "checkpoint": "/elsewhere/y.pt"}
    assert config_key({"controller": a}) == config_key({"controller": b})
    assert identity(a) == {"name": "advanced_mplight", "checkpoint_sha256": "ab", "transfer_from": "jinan_1"}


def test_committed_records_that_name_no_file_keep_their_key():
    checked = 0
    for path in sorted((ROOT / "docs" / "results" / "store").glob("*/*.json"))[::50]:
        record = json.loads(path.read_text())
        if identity(record["config"]) == record["config"]:
            assert config_key(record["config"]) == record["key"] == hashlib.sha256(canonical(record["config"]).encode()).hexdigest()
            checked += 1
    assert checked > 10


def _migration():
    return load_script("migrate_store_keys")


def _old_record(root: Path, kind: str, config: dict, result, label: str, **extra) -> Path:
    """A record as the store wrote it before: keyed on the config with its paths."""
    key = hashlib.sha256(canonical(config).encode()).hexdigest()
    path = root / kind / f"{label}--{key[:16]}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"format": "mdrc_rl.record", "format_version": 1, "key": key, "label": label,
                                "config": config, **extra, "result": result}, indent=2) + "\n")  # fmt: skip
    return path


def test_migration_rekeys_moves_artefacts_and_is_idempotent(tmp_path, grid2x2, capsys):
    migrate = _migration()
    sumocfg = city_folder(tmp_path / "venv" / "nets", grid2x2)
    (tmp_path / "models").mkdir()
    model = small_checkpoint(tmp_path / "models" / "m--0123.pt", seed=0)
    cfg = episode_config(str(sumocfg), "fixed_time", 0, defense={"name": "mdrc", "model": str(model)})
    old_cfg = json.loads(json.dumps(cfg))
    del old_cfg["scenario"]["files_sha256"]["city.sumocfg"]  # what resolve_scenario used to hash
    root = tmp_path / "store"
    result = example_result("episode", att=123.456789012345, waiting=[0.1, 1e-07])
    old = _old_record(root, "episode", old_cfg, result, "city__fixed_time__seed0")
    old_text = old.read_text()
    old.with_suffix(".pt").write_bytes(b"artefact")
    folder = old.parent / old.name[: -len(".json")]
    (folder / "part").mkdir(parents=True)
    (folder / "part" / "x.bin").write_bytes(b"folder artefact")
    assert migrate.main([str(root)]) == 0
    new = ResultStore(root).path("episode", cfg, "city__fixed_time__seed0")
    assert not old.exists() and new.is_file() and new.with_suffix(".pt").read_bytes() == b"artefact"
    assert (new.parent / new.name[: -len(".json")] / "part" / "x.bin").read_bytes() == b"folder artefact"
    text = new.read_text()
    assert text[text.index('\n  "result": '):] == old_text[old_text.index('\n  "result": '):]  # byte for byte
    # Found from another layout: the city's files and the model copied elsewhere.
    there = shutil.copytree(sumocfg.parent, tmp_path / "other" / "nets") / "city.sumocfg"
    moved_model = shutil.copy(model, tmp_path / "other" / "model.pt")
    elsewhere = episode_config(str(there), "fixed_time", 0, defense={"name": "mdrc", "model": str(moved_model)})
    assert ResultStore(root).get("episode", elsewhere) == result
    before = sorted(p.name for p in (root / "episode").iterdir())
    assert migrate.main([str(root)]) == 0 and sorted(p.name for p in (root / "episode").iterdir()) == before
    assert "0 records were rekeyed" in capsys.readouterr().out
    # Another record that would land under the same new key is never overwritten.
    clash = _old_record(root, "episode", {**old_cfg, "defense": {**old_cfg["defense"], "model": "x/m.pt"}},
                        EPISODE, "city__fixed_time__seed0")  # fmt: skip
    assert migrate.main([str(root)]) == 1 and clash.exists() and ResultStore(root).get("episode", cfg) == result


def test_migration_refuses_a_city_whose_files_changed(tmp_path, grid2x2):
    sumocfg = city_folder(tmp_path / "nets", grid2x2)
    cfg = episode_config(str(sumocfg), "fixed_time", 0)
    cfg["scenario"]["files_sha256"]["city.net.xml"] = "0" * 64
    old = _old_record(tmp_path / "store", "episode", cfg, EPISODE, "city")
    assert _migration().main([str(tmp_path / "store")]) == 1 and old.exists()


def test_migration_points_configs_at_moved_models(tmp_path, grid2x2):
    migrate, kind = _migration(), "recovery_model"
    sumocfg = city_folder(tmp_path / "nets", grid2x2)
    models = tmp_path / "models"
    recording = episode_config(str(sumocfg), "fixed_time", 0)["scenario"]
    del recording["files_sha256"]["city.sumocfg"]
    model_record = _old_record(models, kind, {"method": "target", "sources": [{"scenario": recording}]}, {}, "target__city")
    small_checkpoint(model_record.with_suffix(".pt"), seed=0)
    defense = defense_identity({"name": "mdrc", "model": str(model_record.with_suffix(".pt"))})
    _old_record(tmp_path / "store", "episode", {"defense": defense, "seed": 0}, example_result("episode", att=2.0), "ep")
    assert migrate.main([str(tmp_path / "store"), str(models)]) == 0
    moved = next((models / kind).glob("*.pt"))
    assert moved.name != model_record.with_suffix(".pt").name
    episode = json.loads(next((tmp_path / "store" / "episode").glob("ep--*.json")).read_text())
    assert episode["config"]["defense"]["model"] == str(moved) and episode["key"] == config_key(episode["config"])
