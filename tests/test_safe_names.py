"""Names that become paths (``--name``, ``--ship``, scenario labels, store labels) never reach outside their folder."""

from __future__ import annotations

import pytest

from mdrc_rl.cli import main
from mdrc_rl.configs.training import RecoveryTrainConfig
from mdrc_rl.controllers.learned import shipped_checkpoint, transfer_checkpoint
from mdrc_rl.diffusion.checkpoint import recovery_path, shipped_recovery
from mdrc_rl.io import MAX_NAME, safe_name
from mdrc_rl.runs.records import example_result
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.scenarios.load import scenario_label
from mdrc_rl.trainers.reptile import ReptileConfig

HOSTILE = ["../../evil", "..", ".", "", "a/b", "/etc/passwd", "a\\b", "a\0b", "tab\tname", ".tmp-123", ".hidden",
           "x" * (MAX_NAME + 1)]  # fmt: skip


@pytest.mark.parametrize("name", HOSTILE)
def test_safe_name_refuses_what_could_leave_its_folder(name):
    with pytest.raises(ValueError, match=r"--name must be a plain file name \(1 to 120 characters"):
        safe_name(name, "--name")


@pytest.mark.parametrize("name", ["jinan_2", "meta", "a..b", "mdrc+pooled=1", "城市", "x" * MAX_NAME])
def test_safe_name_keeps_plain_names(name):
    assert safe_name(name, "--name") == name


@pytest.mark.parametrize("value", [None, 3, ["a"], b"a"])
def test_safe_name_refuses_what_is_not_a_string(value):
    with pytest.raises(TypeError, match="--name must be a string"):
        safe_name(value, "--name")


def _nothing_written(tmp_path, before: set) -> None:
    assert {p for p in tmp_path.rglob("*")} == before
    assert not (tmp_path.parent / "evil").exists() and not (tmp_path.parent.parent / "evil").exists()


def test_meta_train_name_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    argv = ["meta-train", "--sources", "grid2x2", "jinan_1", "--out-dir", str(out), "--name", "../../evil", "--ship"]
    assert main(argv) == 2
    assert "mdrc: error: name must be a plain file name" in capsys.readouterr().err
    _nothing_written(tmp_path, set())


def test_train_recovery_name_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["train-recovery", "--scenario", "grid2x2", "--out-dir", str(tmp_path / "out"), "--name", "../../evil"]
    assert main(argv) == 2
    assert "mdrc: error: name must be a plain file name" in capsys.readouterr().err
    _nothing_written(tmp_path, set())


def test_config_dataclasses_refuse_a_name_that_is_a_path():
    with pytest.raises(ValueError, match="name must be a plain file name"):
        RecoveryTrainConfig(data="x.pt", name="../x")
    with pytest.raises(ValueError, match="name must be a plain file name"):
        ReptileConfig(data=["a.pt", "b.pt"], name="a/b")


def test_shipped_files_stay_in_the_package():
    """``--ship`` writes ``mdrc__<name>.pt`` and ``<controller>__<scenario>.pt`` into the package's folders."""
    with pytest.raises(ValueError, match="the shipped model name must be a plain file name"):
        shipped_recovery("../../evil")
    with pytest.raises(ValueError, match="scenario must be a plain file name"):
        shipped_checkpoint("advanced_mplight", "../../evil")
    with pytest.raises(ValueError, match="controller must be a plain file name"):
        shipped_checkpoint("../x", "jinan_1")
    # A path given where a name or a path may go stays a path (and says so when nothing is there).
    assert recovery_path("runs/nowhere/model").as_posix() == "runs/nowhere/model"
    with pytest.raises(ValueError, match="neither a checkpoint file nor a city"):
        transfer_checkpoint("advanced_mplight", "runs/nowhere/ckpt")


def test_a_scenario_label_is_a_plain_file_name():
    """A city's label names its buffer, run and model folders (``root/<city>/``): one that is ``.`` would be the root itself."""
    assert scenario_label({"name": "nets/RESCO/grid4x4/grid4x4.sumocfg"}) == "grid4x4"
    for name in ("../../evil", "nets/..sumocfg", {"name": "nets/.sumocfg"}):  # labels "../../evil", ".", ".sumocfg"
        with pytest.raises(ValueError, match="scenario must be a plain file name"):
            scenario_label(name)


def test_collect_refuses_a_city_name_that_is_a_path(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["collect", "--scenarios", "../../evil", "--seeds", "0", "--root", str(tmp_path / "buffers"), "--quiet"]) == 2
    assert "mdrc: error:" in capsys.readouterr().err
    _nothing_written(tmp_path, set())


def test_store_labels_and_kinds_stay_in_the_store(tmp_path):
    store = ResultStore(tmp_path / "store")
    path = store.path("episode", {"seed": 0}, label="../../evil/\0x")
    assert path.parent == tmp_path / "store" / "episode" and path.name.startswith("evil_x--")
    store.put("episode", {"seed": 0}, example_result("episode"), label="../../evil")
    assert [p.parent for p in (tmp_path / "store").rglob("*.json")] == [tmp_path / "store" / "episode"]
    with pytest.raises(ValueError, match="a record kind is lower-case letters"):
        store.path("../episode", {"seed": 0})


def test_a_csv_log_name_stays_in_the_log_folder(tmp_path):
    from mdrc_rl.trainers.loggers import make_logger

    with pytest.raises(ValueError, match="the run's log name must be a plain file name"):
        make_logger("csv", "meta_../../evil", tmp_path / "logs")
    assert not (tmp_path / "logs").exists()
