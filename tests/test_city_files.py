"""Cities given by their SUMO files: .sumocfg, .net.xml + demand, flows, bookkeeping, errors, configs."""

from __future__ import annotations

import shutil
import subprocess
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

import mdrc_rl
from mdrc_rl.runs.config import load_config
from mdrc_rl.runs.grid import episode_config, resolve_scenario, scenario_label
from mdrc_rl.scenarios import load_scenario, scenario_from_files
from mdrc_rl.scenarios.built import episode_vehicles
from mdrc_rl.scenarios.demand import planned_vehicles

# grid2x2's edges: road_0_1_0 -> road_2_1_0 runs west to east, road_3_1_2 -> road_1_1_2 east to west.
FLOWS = """<routes>
  <vType id="car" vClass="passenger"/>
  <vType id="amb" vClass="emergency"/>
  <flow id="f1" type="car" begin="0" end="240" period="3" from="road_0_1_0" to="road_2_1_0"/>
  <flow id="f2" type="car" begin="10" end="200" number="40" from="road_3_1_2" to="road_1_1_2"/>
  <flow id="f3" type="car" begin="0" end="250" vehsPerHour="1500" from="road_0_1_0" to="road_2_1_0"/>
  <flow id="f4" type="amb" begin="0" end="280" probability="0.05" from="road_3_1_2" to="road_1_1_2"/>
  <trip id="t1" depart="5" from="road_0_1_0" to="road_2_1_0"/>
  <trip id="late" depart="5000" from="road_0_1_0" to="road_2_1_0"/>
</routes>
"""


@pytest.fixture(scope="module")
def city(tmp_path_factory, grid2x2):
    """A folder with grid2x2's network, a flows file and a .sumocfg naming both."""
    folder = tmp_path_factory.mktemp("city")
    shutil.copy(grid2x2.net_file, folder / "city.net.xml")
    (folder / "flows.rou.xml").write_text(FLOWS)
    shutil.copy(grid2x2.route_file, folder / "vehicles.rou.xml")
    (folder / "city.sumocfg").write_text(
        '<configuration><input><net-file value="city.net.xml"/><route-files value="vehicles.rou.xml"/></input>'
        '<time><begin value="0"/><end value="300"/></time><processing><lateral-resolution value="0.8"/></processing>'
        "</configuration>"
    )
    return folder


def _tripinfo(path: Path, end: float) -> dict[str, tuple[float, float]]:
    """SUMO's own account: vehicle -> (planned departure, arrival or the episode end)."""
    out = {}
    for trip in ET.parse(path).getroot().iter("tripinfo"):
        depart, arrival = float(trip.get("depart")), float(trip.get("arrival"))
        planned = (depart if depart >= 0 else end) - float(trip.get("departDelay"))
        out[trip.get("id")] = (planned, arrival if arrival >= 0 else end)
    return out


def _episode_with_tripinfo(tmp_path: Path, scenario, routes, duration: float, **kwargs):
    """Run one episode with SUMO writing tripinfo (undeparted and unfinished vehicles included)."""
    tripinfo = tmp_path / "tripinfo.xml"
    options = ["--tripinfo-output", str(tripinfo), "--tripinfo-output.write-undeparted", "true",
               "--tripinfo-output.write-unfinished", "true"]  # fmt: skip
    env = mdrc_rl.make_env(scenario, routes=routes, duration=duration, sumo_options=options, cache_dir=tmp_path, **kwargs)
    try:
        env.rollout(100)
        metrics, planned = env.episode_metrics(), dict(env.metrics.planned)
    finally:
        env.close()
    return metrics, planned, _tripinfo(tripinfo, duration)


def test_flows_expand_as_sumo_does(city):
    plan = planned_vehicles([city / "flows.rou.xml"], 0, 3600)
    by_flow = {}
    for vid, _, _ in plan.vehicles:
        by_flow.setdefault(vid.rpartition(".")[0] or vid, []).append(vid)
    assert len(by_flow["f1"]) == 80 and len(by_flow["f2"]) == 40 and len(by_flow["f3"]) == 105
    assert {vid: text for vid, text, _ in plan.vehicles}["f2.1"] == "14.75"  # 10 + 190 / 40
    assert plan.random_flows == {"f4": "emergency"}
    assert "late" not in by_flow  # departs after the window


def test_net_and_flows_bookkeeping_matches_tripinfo(city, tmp_path):
    """Every planned vehicle counts, inserted or not, exactly as SUMO's tripinfo lists them."""
    metrics, planned, sumo = _episode_with_tripinfo(tmp_path, city / "city.net.xml", [city / "flows.rou.xml"], 300.0, seed=3)
    sumo = {v: t for v, t in sumo.items() if t[0] < 300.0}
    assert set(planned) == set(sumo)
    assert any(v.startswith("f4.") for v in planned)  # the random flow's vehicles joined the plan
    assert max(abs(planned[v] - sumo[v][0]) for v in sumo) < 1e-6
    undeparted = metrics["vehicles_planned"] - metrics["vehicles_entered"]
    assert undeparted > 0  # the flows overload the entry lanes: some never get in
    att = sum(arrival - depart for depart, arrival in sumo.values()) / len(sumo)
    assert metrics["att"] == pytest.approx(att, abs=1e-6)
    assert metrics["per_class"]["emergency"]["n"] == sum(v.startswith("f4.") for v in planned)


def test_sumocfg_city(city, tmp_path):
    with pytest.warns(UserWarning, match="lateral-resolution"):
        built = load_scenario(str(city / "city.sumocfg"), tmp_path)
    assert (built.name, built.begin, built.duration, built.load_all_routes) == ("city", 0.0, 300.0, True)
    assert len(built.planned_departures()) == len(episode_vehicles(city / "vehicles.rou.xml", 0, 300))
    with pytest.warns(UserWarning):
        env = mdrc_rl.make_env(str(city / "city.sumocfg"), episode_seconds=60, cache_dir=tmp_path)
    try:
        td = env.rollout(10)
        assert env.n_agents == 4 and td["agents", "observation"].shape[:2] == (4, 4)
    finally:
        env.close()
    with pytest.warns(UserWarning):
        other = scenario_from_files(city / "city.sumocfg", [city / "flows.rou.xml"], begin=10, duration=100, cache_dir=tmp_path)
    assert other.route_files == (city / "flows.rou.xml",) and (other.begin, other.duration) == (10.0, 100.0)


def _no_tls_net(folder: Path) -> Path:
    import sumo

    net = folder / "plain.net.xml"
    subprocess.run([str(Path(sumo.SUMO_HOME) / "bin" / "netgenerate"), "--grid", "--grid.number", "2",
                    "-o", str(net), "--no-turnarounds"], check=True, capture_output=True)  # fmt: skip
    return net


def test_errors_name_the_file(city, tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        mdrc_rl.make_env(tmp_path / "nowhere.sumocfg")
    with pytest.raises(ValueError, match=r"city\.net\.xml: no demand"):
        load_scenario(city / "city.net.xml")
    (tmp_path / "nonet.sumocfg").write_text('<configuration><input><route-files value="x.rou.xml"/></input></configuration>')
    with pytest.raises(ValueError, match="nonet.sumocfg names no net-file"):
        load_scenario(str(tmp_path / "nonet.sumocfg"))
    (tmp_path / "gone.sumocfg").write_text(f'<configuration><net-file value="{city / "city.net.xml"}"/>'
                                           '<route-files value="gone.rou.xml"/></configuration>')  # fmt: skip
    with pytest.raises(ValueError, match="route-files entry .*gone.rou.xml does not exist"):
        load_scenario(str(tmp_path / "gone.sumocfg"))
    (tmp_path / "bad.rou.xml").write_text("<routes><flow id='x' begin='0' end='9' from='a' to='b'/></routes>")
    with pytest.raises(ValueError, match="bad.rou.xml: flow 'x' sets none of period"):
        load_scenario({"name": str(city / "city.net.xml"), "routes": [str(tmp_path / "bad.rou.xml")]})
    (tmp_path / "broken.rou.xml").write_text("<routes><vehicle id='a'")
    with pytest.raises(ValueError, match="broken.rou.xml is not well-formed"):
        load_scenario({"name": str(city / "city.net.xml"), "routes": [str(tmp_path / "broken.rou.xml")]})
    with pytest.raises(ValueError, match="no vehicle departs"):
        scenario_from_files(city / "city.net.xml", [city / "flows.rou.xml"], begin=6000, cache_dir=tmp_path)
    with pytest.raises(ValueError, match="apply to a city given by files"):
        load_scenario({"name": "grid2x2", "routes": ["a.rou.xml"]})
    net = _no_tls_net(tmp_path)
    (tmp_path / "one.rou.xml").write_text("<routes><vehicle id='a' depart='0'><route edges='A0A1'/></vehicle></routes>")
    with pytest.raises(ValueError, match=r"no traffic lights in .*plain\.net\.xml"):
        mdrc_rl.make_env(net, routes=[tmp_path / "one.rou.xml"], cache_dir=tmp_path)


def test_config_takes_a_city_by_file(city, tmp_path, monkeypatch):
    cfg = load_config("simulate", [f"scenario={city / 'city.net.xml'}", f"scenario.routes=[{city / 'flows.rou.xml'}]"])
    assert cfg.scenario.name.endswith("city.net.xml") and len(cfg.scenario.routes) == 1
    (tmp_path / "scenario").mkdir()
    (tmp_path / "scenario" / "my_city.yaml").write_text(f"name: {city / 'city.net.xml'}\nroutes: [{city / 'flows.rou.xml'}]\nduration: 120\n")
    monkeypatch.setenv("MDRC_CONFIG_PATH", str(tmp_path))
    cfg = load_config("simulate", ["scenario=my_city"])
    assert cfg.scenario.duration == 120
    monkeypatch.setenv("MDRC_CONFIG_PATH", str(tmp_path / "nope"))
    with pytest.raises(ValueError, match="MDRC_CONFIG_PATH names .*nope"):
        load_config("simulate", [])


def test_identity_of_bundled_and_file_cities(city, tmp_path):
    # A bundled scenario's identity is what it was before cities could come as files (store keys unchanged).
    assert resolve_scenario("jinan_1") == {"name": "jinan_1", "emergency_share": None}
    flows = tmp_path / "flows.rou.xml"
    shutil.copy(city / "flows.rou.xml", flows)
    spec = {"name": str(city / "city.net.xml"), "routes": [str(flows)], "duration": 120.0}
    first = resolve_scenario(spec)
    assert set(first["files_sha256"]) == {"city.net.xml", "flows.rou.xml"} and scenario_label(first) == "city"
    flows.write_text(FLOWS.replace('period="3"', 'period="4"'))
    assert resolve_scenario(spec)["files_sha256"] != first["files_sha256"]
    cfg = episode_config(spec, "advanced_max_pressure", 0, env={"episode_seconds": 60})
    assert cfg["scenario"]["routes"] == [str(flows)]


def test_simulate_command_on_files(city, tmp_path):
    from mdrc_rl.cli import main

    out = tmp_path / "metrics.json"
    code = main(["simulate", "--scenario", str(city / "city.net.xml"), f"scenario.routes=[{city / 'flows.rou.xml'}]",
                 "env.episode_seconds=60", "--out", str(out), "--quiet"])  # fmt: skip
    assert code == 0 and '"scenario": "city"' in out.read_text()


@pytest.mark.parametrize("shape", ["t_junction", "five_arms"])
def test_hand_made_junction_bookkeeping_matches_tripinfo(shape, tmp_path):
    """A T-junction and a 5-arm junction, demand as flows: every planned vehicle as SUMO counts it."""
    from junctions import EAST, NORTH, SOUTH, WEST, build_junction
    from test_irregular_junctions import FIVE_ARMS, NE, T_JUNCTION, connections

    if shape == "t_junction":
        net = build_junction(tmp_path, {"e": EAST, "n": NORTH, "s": SOUTH}, connections(T_JUNCTION))
        pairs = [("n_in", "s_out"), ("e_in", "s_out"), ("s_in", "e_out")]
    else:
        arms = {"w": WEST, "e": EAST, "n": NORTH, "s": SOUTH, "ne": NE}
        net = build_junction(tmp_path, arms, connections(FIVE_ARMS), lanes=dict.fromkeys(arms, 3))
        pairs = [("ne_in", "w_out"), ("w_in", "e_out"), ("n_in", "s_out"), ("s_in", "w_out")]
    flows = [f'<flow id="f{i}" begin="0" end="200" period="2" from="{a}" to="{b}"/>' for i, (a, b) in enumerate(pairs)]
    (tmp_path / "demand.rou.xml").write_text("<routes>" + "".join(flows) + "</routes>")
    metrics, planned, sumo = _episode_with_tripinfo(tmp_path, net, [tmp_path / "demand.rou.xml"], 240.0)
    assert set(planned) == set(sumo) and len(planned) == 100 * len(pairs)
    assert max(abs(planned[v] - sumo[v][0]) for v in sumo) < 1e-6
    assert metrics["vehicles_entered"] < metrics["vehicles_planned"]  # one lane per 2 s flow: a queue outside
    att = sum(arrival - depart for depart, arrival in sumo.values()) / len(sumo)
    assert metrics["att"] == pytest.approx(att, abs=1e-6)


def test_a_report_takes_a_city_by_file(city, tmp_path):
    from mdrc_rl.cli import main

    report = tmp_path / "baselines.md"
    code = main(["baselines", "--scenarios", str(city / "city.net.xml"), "--controllers", "fixed_time", "--seeds", "0",
                 "env.episode_seconds=60",
                 "--store", str(tmp_path / "store"), "--report", str(report), "--quiet"])  # fmt: skip
    assert code == 2  # a bare .net.xml has no demand: refused with the reason, nothing written
    assert not report.exists()
    with pytest.warns(UserWarning):
        code = main(["baselines", "--scenarios", str(city / "city.sumocfg"), "--controllers", "fixed_time", "--seeds", "0",
                     "env.episode_seconds=60", "--store", str(tmp_path / "store"), "--report", str(report), "--quiet"])  # fmt: skip
    assert code == 0 and "| city | fixed_time | 0 |" in report.read_text()


def test_simulate_runs_a_learned_controller_zero_shot_only_when_asked(city, tmp_path, capsys):
    from mdrc_rl.cli import main

    args = ["simulate", "--scenario", str(city / "city.sumocfg"), "--controller", "advanced_mplight",
            "env.episode_seconds=60", "--quiet"]  # fmt: skip
    with warnings.catch_warnings():  # the .sumocfg's unused option
        warnings.simplefilter("ignore")
        assert main(args) == 2
    assert "controller.transfer_from=<city>" in capsys.readouterr().err
    out = tmp_path / "m.json"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main([*args, "controller.transfer_from=hangzhou_1", "--out", str(out)]) == 0
    assert '"controller": "advanced_mplight"' in out.read_text()
