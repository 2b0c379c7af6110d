"""Hostile or careless city files: demand that asks for too much, broken networks, odd paths (issue 24, 3 and 9)."""

from __future__ import annotations

import random
import shutil
import time
import tracemalloc
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from mdrc_rl.limits import MAX_DEPARTURES_PER_EPISODE
from mdrc_rl.scenarios import scenario_from_files
from mdrc_rl.scenarios.demand import planned_vehicles
from mdrc_rl.scenarios.vendored import sumo_rl_dir

EDGES = 'from="road_0_1_0" to="road_2_1_0"'


def _routes(folder: Path, *flows: str, name: str = "flows.rou.xml") -> Path:
    path = folder / name
    path.write_text("<routes>" + "".join(flows) + "</routes>")
    return path


def _eager(begin: float, end: float, period: float, count: int | None, window: tuple[float, float]) -> dict[int, float]:
    """The definition, counted up from 0 as the demand used to be (the oracle for normal flows): index -> departure."""
    out, i = {}, 0
    while (count is None or i < count) and begin + i * period < end:
        if window[0] <= begin + i * period < window[1]:
            out[i] = begin + i * period
        i += 1
    return out


def _as_written(t: float) -> str:
    t = float(t)
    return str(int(t)) if t.is_integer() else repr(round(t, 6))


# ------------------------------------------------------------------------------- 3: one flow line
@pytest.mark.parametrize(
    "flow",
    [
        'vehsPerHour="1e9"',
        'number="1000000000"',
        'period="0.000001"',
        'probability="1e9"',
        'period="exp(1e9)"',
        'number="1000000000" period="0.00001"',
    ],
)
def test_a_flow_of_a_billion_vehicles_is_refused_quickly_in_bounded_memory(tmp_path, flow):
    routes = _routes(tmp_path, f'<flow id="flood" begin="0" end="86400" {flow} {EDGES}/>')
    tracemalloc.start()
    start = time.perf_counter()
    try:
        with pytest.raises(ValueError) as err:
            planned_vehicles([routes], 0, 86400)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - start < 5.0
    assert peak < 5 * 2**20, f"{peak / 2**20:.1f} MiB"
    message = str(err.value)
    assert str(routes) in message and "'flood'" in message and f"{MAX_DEPARTURES_PER_EPISODE:,}" in message


def test_the_limit_counts_the_whole_city(tmp_path):
    # Two files, each under the limit, together over it: the second one's flow is named.
    half = MAX_DEPARTURES_PER_EPISODE // 2 + 1
    a = _routes(tmp_path, f'<flow id="a" begin="0" end="3600" number="{half}" {EDGES}/>', name="a.rou.xml")
    b = _routes(tmp_path, f'<flow id="b" begin="0" end="3600" number="{half}" {EDGES}/>', name="b.rou.xml")
    assert len(planned_vehicles([a], 0, 3600).vehicles) == half
    with pytest.raises(ValueError, match=r"b\.rou\.xml: flow 'b' .* above the limit"):
        planned_vehicles([a, b], 0, 3600)


def test_a_dense_flow_outside_the_episode_costs_nothing(tmp_path):
    # A billion departures planned, all but a few hundred outside the window: listed lazily, so accepted.
    routes = _routes(tmp_path, f'<flow id="f" begin="0" end="1e9" period="1" {EDGES}/>')
    tracemalloc.start()
    try:
        plan = planned_vehicles([routes], 5e8, 5e8 + 300)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 5 * 2**20
    assert [v for v, _, _ in plan.vehicles[:2]] == ["f.500000000", "f.500000001"] and len(plan.vehicles) == 300


def test_normal_flows_plan_the_same_departures_as_counting_up(tmp_path):
    rng = random.Random(0)
    for k in range(300):
        begin, period = rng.choice([0, 0.1, 7, 13.37, 1e-3 * rng.random()]), rng.choice([0.3, 1, 2.5, 1 / 3, rng.uniform(0.05, 40)])
        end = begin + rng.choice([0, 1e-9, period * rng.randint(0, 50), rng.uniform(0, 900)])
        count = rng.choice([None, 0, 1, rng.randint(0, 80)])
        window = (rng.choice([0, begin, begin + period * rng.randint(0, 20), rng.uniform(0, 500)]),)
        window += (window[0] + rng.choice([period * rng.randint(0, 20), rng.uniform(0, 600)]),)
        number = "" if count is None else f' number="{count}"'
        routes = _routes(tmp_path, f'<flow id="f" begin="{begin!r}" end="{end!r}" period="{period!r}"{number} {EDGES}/>')
        got = [(v, t) for v, t, _ in planned_vehicles([routes], *window).vehicles]
        want = [(f"f.{i}", _as_written(t)) for i, t in _eager(begin, end, period, count, window).items()]
        assert got == want, (k, begin, end, period, count, window)


def test_vendored_demand_plans_as_before():
    # When the expansion became lazy, every route file of sumo-rl's nets, the build cache and the
    # vendored data (308 flow lines; 1.8 M vehicles over five windows) planned exactly what the old
    # eager one did. Kept here: sumo-rl's flow files against the oracle, vehicle by vehicle.
    files = sorted(sumo_rl_dir().glob("nets/**/*.rou.xml"))
    flows = [f for f in files if "<flow" in f.read_text()]
    assert flows

    for path in flows:
        try:
            plan = {vid: t for vid, t, _ in planned_vehicles([path], 0, 3600).vehicles}
        except ValueError as err:  # 4x4loop: a number of vehicles over an empty interval, as before
            assert "period of 0.0 s" in str(err)
            continue
        for flow in ET.parse(path).getroot().iter("flow"):
            if flow.get("period") is None and flow.get("vehsPerHour") is None:
                continue
            begin, end = float(flow.get("begin", 0)), float(flow.get("end", 86400))
            period = float(flow.get("period")) if flow.get("period") else 3600 / float(flow.get("vehsPerHour"))
            count = int(flow.get("number")) if flow.get("number") else None
            want = {f"{flow.get('id')}.{i}": _as_written(t) for i, t in _eager(begin, end, period, count, (0, 3600)).items()}
            assert {v: t for v, t in plan.items() if v.rpartition(".")[0] == flow.get("id")} == want, (path, flow.get("id"))


def test_a_city_with_a_flood_flow_is_refused_when_loaded(tmp_path, grid2x2):
    shutil.copy(grid2x2.net_file, tmp_path / "city.net.xml")
    routes = _routes(tmp_path, f'<flow id="flood" begin="0" end="86400" vehsPerHour="1e9" {EDGES}/>')
    with pytest.raises(ValueError, match="flood.*MAX_DEPARTURES_PER_EPISODE"):
        scenario_from_files(tmp_path / "city.net.xml", [routes], cache_dir=tmp_path / "cache")


# ------------------------------------------------------------------------------- 9: what the CLI says
def _mdrc(capsys, *argv: str) -> tuple[int, str]:
    """``mdrc`` in this process: its exit code and stderr (which must hold no traceback)."""
    from mdrc_rl.cli import main

    code = main(list(argv))
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


@pytest.fixture()
def net_city(tmp_path, grid2x2):
    """A function making ``<folder>/city.sumocfg`` over grid2x2's demand with the network text given."""

    def make(folder: str, net_text: str | None = None, routes_name: str = "v.rou.xml") -> Path:
        where = tmp_path / folder
        where.mkdir(parents=True)
        if net_text is None:
            shutil.copy(grid2x2.net_file, where / "city.net.xml")
        else:
            (where / "city.net.xml").write_text(net_text)
        shutil.copy(grid2x2.route_file, where / routes_name)
        (where / "city.sumocfg").write_text(
            f'<configuration><input><net-file value="city.net.xml"/><route-files value=" {routes_name} "/>'
            '</input><time><begin value="0"/><end value="60"/></time></configuration>'
        )
        return where / "city.sumocfg"

    return make


@pytest.mark.parametrize(
    ("net", "said"),
    [
        ("<net><edge id='x'></net>", "is not well-formed XML"),
        ('<!DOCTYPE net [<!ENTITY e SYSTEM "/etc/hostname">]><net>&e;</net>', "declares a DTD"),
        ('<!DOCTYPE net SYSTEM "http://example.invalid/net.dtd"><net/>', "declares a DTD"),
        ("<routes/>", "has root element <routes>; expected <net>"),
    ],
)
def test_a_broken_network_is_a_clear_refusal(capsys, net_city, net, said):
    cfg = net_city("bad", net)
    code, err = _mdrc(capsys, "simulate", "--scenario", str(cfg), "--quiet")
    assert code == 2 and said in err and str(cfg.parent / "city.net.xml") in err


def test_a_network_sumo_refuses_exits_2_naming_the_files(capsys, net_city):
    net = ('<net version="1.20"><edge id="x" from="a" to="b" priority="1">'
           '<lane id="x_0" index="0" speed="1" length="10" shape="0,0 10,0"/></edge></net>')  # fmt: skip
    cfg = net_city("sumo_refuses", net)
    code, err = _mdrc(capsys, "simulate", "--scenario", str(cfg), "--quiet")
    assert code == 2 and "Unknown from-node 'a'" in err and "city.net.xml" in err


def test_a_non_ascii_path_with_spaces_and_a_route_file_with_a_space(capsys, net_city):
    # Hydra's grammar took neither 'ü' nor a space unquoted; SUMO splits file lists at commas only.
    cfg = net_city("ü city/it's", routes_name="my routes.rou.xml")
    from mdrc_rl.scenarios.files import read_sumocfg

    assert [p.name for p in read_sumocfg(cfg)["routes"]] == ["my routes.rou.xml"]
    code, err = _mdrc(capsys, "simulate", "--scenario", str(cfg), "--quiet", "controller=fixed_time")
    assert code == 0, err


def test_a_comma_in_a_city_path_is_refused(tmp_path, net_city):
    cfg = net_city("a,b")
    with pytest.raises(ValueError, match="holds a comma"):
        scenario_from_files(cfg, cache_dir=tmp_path / "cache")


@pytest.mark.parametrize(
    ("overrides", "said"),
    [
        (["attack=mask_50", "+attack.detector.recall=2.0"], "attack.detector.recall must be in [0, 1]"),
        (["attack=mask_50", "attack.detector.recall=abc"], "'attack.detector.recall=abc'"),
        (["attack=gaussian", "attack.detector.recall=0.5"], "attack 'gaussian' has no detector"),
        (["attack=gaussian", "attack.scale=1e30"], "attack.scale must be a finite number in [0, 1e+06]"),
        (["+defense.steps=8"], "defense 'none' takes ['name'], got unknown ['steps']"),
    ],
)
@pytest.mark.parametrize("show", [True, False])
def test_bad_attack_and_defense_values_exit_2_before_any_run_even_with_show_config(capsys, overrides, said, show):
    argv = ["simulate", "--scenario", "grid2x2", "env.episode_seconds=60", *overrides, *(["--show-config"] if show else [])]
    code, err = _mdrc(capsys, *argv)
    assert code == 2 and said in err


def test_a_detector_can_be_set_from_the_command_line(capsys):
    from mdrc_rl.runs.config import load_config

    for override in ("attack.detector.recall=0.5", "+attack.detector.recall=0.5", "attack.detector={recall:0.5}"):
        cfg = load_config("simulate", ["attack=mask_50", override])
        assert dict(cfg.attack.detector) == {"recall": 0.5, "precision": 1.0}, override
    assert load_config("simulate", ["attack=mask_50"]).attack.detector is None


def test_an_attack_scale_past_the_limit_is_refused_by_the_attack_too():
    from mdrc_rl.transforms.attacks import GaussianNoiseAttack, make_attack

    with pytest.raises(ValueError, match=r"attack.scale must be a finite number in \[0, 1e\+06\]"):
        make_attack({"name": "gaussian", "scale": 1e30}, seed=0)  # the config's check
    with pytest.raises(ValueError, match=r"attack scale must be a number in \[0, 1e\+06\]"):
        GaussianNoiseAttack(1e30, seed=0)  # and the class's, built directly
