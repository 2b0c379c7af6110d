"""The scenario registry, vendored-data checksums, build cache and built scenarios."""

from __future__ import annotations

import csv
import hashlib
import json
import lzma
import shutil
import subprocess
import xml.etree.ElementTree as ET

import pytest

from mdrc_rl.envs.simulation import sumo_binary
from mdrc_rl.scenarios import (
    BuiltScenario,
    ScenarioInfo,
    build_scenario,
    format_scenario_table,
    get_scenario,
    list_scenarios,
)
from mdrc_rl.scenarios.cache import CACHE_ENV_VAR, cached_build
from mdrc_rl.scenarios.selection import unit_hash
from mdrc_rl.scenarios.vendored import DATA_DIR, read_sumo_rl_file, read_vendored, vendored_names

NAMES = [
    "jinan_1",
    "jinan_2",
    "jinan_3",
    "hangzhou_1",
    "hangzhou_2",
    "newyork_1",
    "newyork_2",
    "cologne8",
    "grid2x2",
    "grid1x1",
]
COUNTS = {
    "jinan_1": 6295,
    "jinan_2": 4365,
    "jinan_3": 5494,
    "hangzhou_1": 2983,
    "hangzhou_2": 6984,
    "newyork_1": 15841,
    "newyork_2": 10627,
    "cologne8": 2046,
    "grid2x2": 370,
    "grid1x1": 190,
}
SIGNALIZED = {"jinan_1": 12, "hangzhou_1": 16, "newyork_1": 196, "cologne8": 8, "grid2x2": 4, "grid1x1": 1}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


# --- registry ------------------------------------------------------------------------------


def test_registry_lists_every_scenario_in_order():
    infos = list_scenarios()
    assert [i.name for i in infos] == NAMES
    assert all(isinstance(i, ScenarioInfo) for i in infos)
    assert {i.name: i.n_vehicles for i in infos} == COUNTS
    assert get_scenario("cologne8").begin == 25200 and get_scenario("jinan_1").begin == 0
    assert {i.duration for i in infos} == {3600}
    with pytest.raises(AttributeError):
        infos[0].name = "x"  # frozen


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match="unknown scenario 'paris'.*jinan_1.*grid2x2"):
        get_scenario("paris")
    with pytest.raises(TypeError):
        get_scenario(3)
    with pytest.raises(ValueError, match="paris"):
        build_scenario("paris")


def test_table_has_one_row_per_scenario():
    lines = format_scenario_table().splitlines()
    assert lines[0].split() == ["name", "intersections", "vehicles", "source"]
    assert [line.split()[0] for line in lines[1:]] == NAMES
    assert "15841" in lines[NAMES.index("newyork_1") + 1]


# --- vendored data and checksums ---------------------------------------------------------


def test_every_vendored_file_verifies():
    for name in vendored_names():
        assert read_vendored(name)
    assert read_sumo_rl_file("nets/RESCO/cologne8/cologne8.rou.xml").count(b"<trip ") == 2046


@pytest.fixture
def data_copy(tmp_path):
    copy = tmp_path / "data"
    shutil.copytree(DATA_DIR, copy)
    return copy


def test_corrupted_vendored_file_is_refused(data_copy, tmp_path):
    name = "jinan/roadnet_3_4.json"
    original = read_vendored(name, data_copy)
    corrupted = original.replace(b"11.111", b"11.112", 1)
    (data_copy / f"{name}.xz").write_bytes(lzma.compress(corrupted))
    with pytest.raises(ValueError, match="checksum mismatch.*roadnet_3_4.json") as info:
        read_vendored(name, data_copy)
    assert hashlib.sha256(original).hexdigest() in str(info.value)
    assert hashlib.sha256(corrupted).hexdigest() in str(info.value)
    with pytest.raises(ValueError, match="checksum mismatch"):
        build_scenario("jinan_1", tmp_path / "cache", data_dir=data_copy)
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").iterdir())
    (data_copy / f"{name}.xz").write_bytes(b"not xz at all")
    with pytest.raises(ValueError, match="cannot read"):
        read_vendored(name, data_copy)


def test_sumo_rl_file_with_wrong_checksum_is_refused(data_copy):
    manifest_path = data_copy / "checksums.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["sumo_rl"]["nets/RESCO/cologne8/cologne8.net.xml"]["sha256"] = "0" * 64
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="checksum mismatch.*cologne8.net.xml.*0{64}"):
        read_sumo_rl_file("nets/RESCO/cologne8/cologne8.net.xml", data_copy)


# --- build cache -------------------------------------------------------------------------


def test_cache_builds_once_and_reuses(tmp_path):
    calls = []

    def build(out):
        calls.append(out)
        (out / "f.txt").write_text("x")

    first = cached_build(tmp_path, "s", {"v": 1}, build)
    again = cached_build(tmp_path, "s", {"v": 1}, build)
    changed = cached_build(tmp_path, "s", {"v": 2}, build)
    assert first == again != changed and len(calls) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([first.name, changed.name])


def test_crash_midway_leaves_nothing_behind(tmp_path):
    def build(out):
        (out / "half.txt").write_text("half")
        raise RuntimeError("crash")

    with pytest.raises(RuntimeError, match="crash"):
        cached_build(tmp_path, "s", {"v": 1}, build)
    assert list(tmp_path.iterdir()) == []


def test_concurrent_builder_that_finishes_first_wins(tmp_path):
    def rival(out):
        (out / "who.txt").write_text("rival")

    def slow(out):
        (out / "who.txt").write_text("slow")
        # Another process completes the same key while this one is still building.
        cached_build(tmp_path, "s", {"v": 1}, rival)

    folder = cached_build(tmp_path, "s", {"v": 1}, slow)
    assert (folder / "who.txt").read_text() == "rival"
    assert [p.name for p in tmp_path.iterdir()] == [folder.name]


def test_build_scenario_uses_cache_and_rebuilds_on_option_change(tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_ENV_VAR, str(tmp_path / "env-cache"))
    built = build_scenario("grid2x2")
    assert isinstance(built, BuiltScenario) and built.net_file.is_relative_to(
        tmp_path / "env-cache"
    )
    stamp = built.net_file.stat().st_mtime_ns
    assert build_scenario("grid2x2") == built and built.net_file.stat().st_mtime_ns == stamp
    eight = build_scenario("grid2x2", tmp_path / "explicit", n_phases=8)
    assert eight.net_file.parent != built.net_file.parent
    logic = ET.parse(eight.net_file).getroot().find("tlLogic")
    assert len(logic.findall("phase")) == 16
    with pytest.raises(ValueError, match="n_phases"):
        build_scenario("grid2x2", tmp_path, n_phases=3)


# --- built scenarios ---------------------------------------------------------------------


def _route_departs(route_file) -> dict[str, str]:
    root = ET.parse(route_file).getroot()
    return {v.get("id"): v.get("depart") for v in root if v.tag in ("vehicle", "trip")}


@pytest.mark.parametrize("name", NAMES)
def test_vehicle_counts_and_csv(name, cache):
    built = build_scenario(name, cache)
    info = get_scenario(name)
    assert built.net_file.is_file() and built.route_file.is_file()
    assert (built.begin, built.duration) == (info.begin, info.duration)
    with built.vehicles_file.open() as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["id", "depart", "vclass"]
    planned = built.planned_departures()
    assert len(planned) == info.n_vehicles == COUNTS[name]
    departs = [d for _, d, _ in planned]
    assert departs == sorted(departs) and all(
        info.begin <= d < info.begin + info.duration for d in departs
    )
    in_file = _route_departs(built.route_file)
    assert all(in_file[vid] == text for vid, text, _ in rows[1:])  # exactly as in the routes file
    assert {c for _, _, c in planned} == {"passenger"}
    if name in SIGNALIZED:
        assert len(ET.parse(built.net_file).getroot().findall("tlLogic")) == SIGNALIZED[name]


def test_newyork_demand_levels(cache):
    full, reduced = build_scenario("newyork_1", cache), build_scenario("newyork_2", cache)
    all_ids, kept = _route_departs(full.route_file), _route_departs(reduced.route_file)
    assert len(all_ids) == 16317 and max(float(d) for d in all_ids.values()) == 3865
    assert set(kept) == {v for v in all_ids if unit_hash("newyork_2", v) < 2 / 3}
    assert {v for v, _, _ in reduced.planned_departures()} <= {
        v for v, _, _ in full.planned_departures()
    }


def test_cologne8_emergency_share(cache):
    plain = build_scenario("cologne8", cache)
    tenth = build_scenario("cologne8", cache, emergency_share=0.1)
    fifth = build_scenario("cologne8", cache, emergency_share=0.2)
    assert len({plain.net_file.parent, tenth.net_file.parent, fifth.net_file.parent}) == 3
    ids = [v for v, _, _ in plain.planned_departures()]
    emergency = {
        s: {v for v, _, c in b.planned_departures() if c == "emergency"}
        for s, b in ((0.1, tenth), (0.2, fifth))
    }
    assert emergency[0.1] == {v for v in ids if unit_hash("emergency", v) < 0.1}
    assert emergency[0.1] < emergency[0.2]  # nested
    assert 0.07 < len(emergency[0.1]) / len(ids) < 0.13
    root = ET.parse(tenth.route_file).getroot()
    assert {t.get("id"): t.get("vClass") for t in root.findall("vType")} == {
        "pkw": "passenger",
        "pkw_emergency": "emergency",
    }
    for bad in (0, 1, -0.1, 1.5):
        with pytest.raises(ValueError, match="emergency_share"):
            build_scenario("cologne8", cache, emergency_share=bad)
    with pytest.raises(TypeError):
        build_scenario("cologne8", cache, emergency_share="0.1")


def test_emergency_cologne8_runs_in_sumo(cache):
    built = build_scenario("cologne8", cache, emergency_share=0.1)
    proc = subprocess.run(
        [
            sumo_binary(),
            "-n",
            str(built.net_file),
            "-r",
            str(built.route_file),
            "-b",
            "25200",
            "-e",
            "25320",
            "--no-step-log",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Error" not in proc.stderr


def test_scenarios_name_their_road_network():
    """jinan_1/2/3 are one network with three demands: a transfer means another network."""
    from mdrc_rl.scenarios import get_scenario

    networks = {name: get_scenario(name).network for name in ("jinan_1", "jinan_2", "jinan_3", "hangzhou_1",
                                                              "hangzhou_2", "newyork_1", "newyork_2", "cologne8")}  # fmt: skip
    assert len({networks[n] for n in ("jinan_1", "jinan_2", "jinan_3")}) == 1
    assert networks["hangzhou_1"] == networks["hangzhou_2"] != networks["jinan_1"]
    assert networks["newyork_1"] == networks["newyork_2"]
    assert len(set(networks.values())) == 4
