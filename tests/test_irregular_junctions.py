"""Irregular junctions built with netconvert: channel mapping, phases and masks, checked in SUMO.

Each net is one signal ``C`` with straight arms (``tests/junctions.py``); the expected
channel of every movement is written out from the geometry, independently of the code:
traffic arriving from the west heads east (approach W), a change of heading within 45
degrees is straight, more to the left is a left turn.
"""

from __future__ import annotations

import pytest
import torch
from junctions import (
    EAST,
    FOUR_ARMS,
    NORTH,
    SOUTH,
    WEST,
    Connection,
    build_junction,
    built_scenario,
    open_env,
    sumo_links,
    write_routes,
)
from torchrl.envs import TransformedEnv

from mdrc_rl.envs.inspect import describe_signals, format_signals
from mdrc_rl.envs.topology import CHANNEL_NAMES, mapping_problem, movement_topology
from mdrc_rl.layout import PHASES_4, phase_channels
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import SensorFailureAttack

pytestmark = pytest.mark.sumo
C = Connection

# A T-junction without a west arm: (from, to) -> channel by geometry.
T_JUNCTION = {
    ("e_in", "s_out"): "E_L", ("e_in", "n_out"): "E_R",
    ("n_in", "s_out"): "N_T", ("n_in", "e_out"): "N_L",
    ("s_in", "n_out"): "S_T", ("s_in", "e_out"): "S_R",
}  # fmt: skip
# Five arms: a fifth road from the east-north-east (heading -149 deg) shares approach E
# (31 deg off) rather than N (59 deg off); lane 0 turns right, lane 1 goes straight, lane 2 left.
NE = (100.0, 60.0)
FIVE_ARMS = {
    ("w_in", "s_out", 0): "W_R", ("w_in", "e_out", 1): "W_T", ("w_in", "ne_out", 1): "W_T", ("w_in", "n_out", 2): "W_L",
    ("e_in", "n_out", 0): "E_R", ("e_in", "ne_out", 0): "E_R", ("e_in", "w_out", 1): "E_T", ("e_in", "s_out", 2): "E_L",
    ("n_in", "w_out", 0): "N_R", ("n_in", "s_out", 1): "N_T", ("n_in", "e_out", 2): "N_L", ("n_in", "ne_out", 2): "N_L",
    ("s_in", "e_out", 0): "S_R", ("s_in", "ne_out", 0): "S_R", ("s_in", "n_out", 1): "S_T", ("s_in", "w_out", 2): "S_L",
    ("ne_in", "n_out", 0): "E_R", ("ne_in", "w_out", 1): "E_T", ("ne_in", "s_out", 2): "E_L", ("ne_in", "e_out", 2): "E_L",
}  # fmt: skip
# Four arms, and the west's lane 1 carries straight and left (lane 0 turns right).
SHARED_LANE = {
    ("w_in", "s_out", 0): "W_R", ("w_in", "e_out", 1): "W_T", ("w_in", "n_out", 1): "W_L",
    ("e_in", "w_out", 0): "E_T", ("n_in", "s_out", 0): "N_T", ("s_in", "n_out", 0): "S_T",
}  # fmt: skip


def connections(table) -> list[Connection]:
    return [C(key[0], key[1], key[2] if len(key) > 2 else 0) for key in table]


def expected_green(links, channel_of, phase: str) -> str:
    """The state string the benchmark defines: G for the phase, g for right turns and shared lanes."""
    green = {CHANNEL_NAMES[c] for c in phase_channels(phase)}
    state, green_lanes = [], {lane for lane, movement in zip(links, channel_of, strict=True) if movement in green}
    for in_lane, movement in zip(links, channel_of, strict=True):
        if movement in green:
            state.append("G")
        elif movement.endswith("_R") or in_lane in green_lanes:
            state.append("g")
        else:
            state.append("r")
    return "".join(state)


def check_against_sumo(env, table, phases_available):
    """Channels, lanes, available phases and the state SUMO shows for each phase."""
    sumo = env._sim.sumo
    (topology,) = env.topologies
    groups = sumo.trafficlight.getControlledLinks("C")
    links = [(i, o) for ((i, o, _),) in groups]  # one link per index in these nets
    channel_of = []
    for index, (in_lane, out_lane) in enumerate(links):
        edge_from, lane = in_lane.rsplit("_", 1)
        key = (edge_from, out_lane.rsplit("_", 1)[0])
        expected = table.get((*key, int(lane)), table.get(key))
        assert CHANNEL_NAMES[topology.link_channel[index]] == expected, (in_lane, out_lane)
        channel_of.append(expected)
    present = sorted(set(table.values()), key=CHANNEL_NAMES.index)
    assert [CHANNEL_NAMES[c] for c in topology.valid.nonzero()[0]] == present
    for name in present:  # the lanes that serve each channel
        lanes = {i for (i, _), m in zip(links, channel_of, strict=True) if m == name}
        assert set(topology.channel_in_lanes[CHANNEL_NAMES.index(name)]) == lanes
    assert env.phase_available[0].tolist() == [p in phases_available for p in env.phase_names]
    assert mapping_problem(topology) is None
    env.reset()
    for p, phase in enumerate(env.phase_names):
        env.step(_action(env, p))
        assert sumo.trafficlight.getRedYellowGreenState("C") == expected_green(
            [i for i, _ in links], channel_of, phase
        ), phase


def _action(env, p: int):
    td = env.full_action_spec.zero()
    td["agents", "action"] = torch.full((env.n_agents,), p, dtype=td["agents", "action"].dtype)
    return td


def test_t_junction(tmp_path):
    net = build_junction(tmp_path, {"e": EAST, "n": NORTH, "s": SOUTH}, connections(T_JUNCTION))
    routes = write_routes(tmp_path / "t.rou.xml", [("n_in", "s_out"), ("e_in", "s_out")], per_route=4)
    with open_env(built_scenario(net, routes), episode_seconds=120) as env:
        check_against_sumo(env, T_JUNCTION, {"NT_ST", "WL_EL", "NL_SL"})
        text = format_signals(describe_signals(env))
        assert "signal C: 6 of 12 channels" in text and "NT_ST -> N_T S_T" in text
        assert "WT_ET -> (unavailable)" in text
        # Masks: W is absent, so E fails for it (2 of 6 channels); for W+E also N (4 of 6).
        for directions, share in [(("W",), 2 / 6), (("W", "E"), 4 / 6)]:
            td = TransformedEnv(env, SensorFailureAttack(directions)).reset()
            failed = td["agents", "sensor_failed"][0]
            assert float(failed.sum()) / float(td["agents", "valid"][0].sum()) == pytest.approx(share)
            assert not (failed & ~td["agents", "valid"][0]).any()


def test_five_arm_junction(tmp_path):
    arms = {**FOUR_ARMS, "ne": NE}
    net = build_junction(tmp_path, arms, connections(FIVE_ARMS), lanes=dict.fromkeys(arms, 3))
    routes = write_routes(tmp_path / "f.rou.xml", [("ne_in", "w_out"), ("w_in", "e_out")], per_route=2)
    with open_env(built_scenario(net, routes), episode_seconds=120) as env:
        check_against_sumo(env, FIVE_ARMS, set(PHASES_4))
        (topology,) = env.topologies
        assert set(topology.channel_in_lanes[CHANNEL_NAMES.index("E_T")]) == {"e_in_1", "ne_in_1"}


def test_shared_lane_gets_permissive_green(tmp_path):
    net = build_junction(tmp_path, FOUR_ARMS, connections(SHARED_LANE), lanes={"w": 2})
    routes = write_routes(tmp_path / "s.rou.xml", [("w_in", "n_out"), ("w_in", "e_out")], per_route=3)
    with open_env(built_scenario(net, routes), episode_seconds=150) as env:
        check_against_sumo(env, SHARED_LANE, {"WT_ET", "NT_ST", "WL_EL"})
        (topology,) = env.topologies
        assert topology.channel_in_lanes[CHANNEL_NAMES.index("W_L")] == ("w_in_1",)
        # Held at red under NT_ST, the left-turners on the shared lane leave on WT_ET's "g".
        env.reset()
        left_turners = lambda: [v for v in env._sim.sumo.vehicle.getIDList() if v.startswith("r0_")]  # noqa: E731
        for _ in range(3):
            env.step(_action(env, env.phase_names.index("NT_ST")))
        assert len(left_turners()) == 3
        for _ in range(5):
            env.step(_action(env, env.phase_names.index("WT_ET")))
        assert left_turners() == []


def test_unsignalized_approach_is_absent_but_flows(tmp_path):
    cons = [C("w_in", "e_out"), C("e_in", "w_out"), C("n_in", "s_out"), C("s_in", "n_out", uncontrolled=True)]
    net = build_junction(tmp_path, FOUR_ARMS, cons)
    routes = write_routes(tmp_path / "u.rou.xml", [("s_in", "n_out")], per_route=3)
    with open_env(built_scenario(net, routes), episode_seconds=120) as env:
        (topology,) = env.topologies
        assert [CHANNEL_NAMES[c] for c in topology.valid.nonzero()[0]] == ["W_T", "E_T", "N_T"]
        assert env.phase_available[0].tolist() == [True, True, False, False]
        env.reset()
        for _ in range(6):  # WT_ET all along: the uncontrolled south approach still drives
            env.step(_action(env, 0))
        assert not [v for v in env._sim.sumo.vehicle.getIDList() if v.startswith("r0_")]


def test_unmappable_signals_are_reported_with_the_reason(tmp_path):
    right_only = build_junction(tmp_path, {"w": WEST, "s": SOUTH}, [C("w_in", "s_out")], name="right")
    (links,) = sumo_links(right_only).values()
    problem = mapping_problem(movement_topology("C", links))
    assert problem is not None and "only right turns (W_R)" in problem
    # One signal index driving a whole approach (as at ingolstadt21's signal 243641585).
    cons = [C("w_in", "e_out"), C("w_in", "s_out"), C("e_in", "w_out"), C("s_in", "w_out")]
    shared = build_junction(tmp_path, {"w": WEST, "e": EAST, "s": SOUTH}, cons, name="shared",
                            signal_indices=[cons[:2], cons[2:]])  # fmt: skip
    (links,) = sumo_links(shared).values()
    problem = mapping_problem(movement_topology("C", links))
    assert problem is not None and "index 0 (W_T W_R)" in problem and "index 1 (E_T S_L)" in problem
    assert mapping_problem(movement_topology("C", [])) == "it controls no links"


def test_inspect_shows_unmapped_signals():
    env = MockSignalEnv(n_agents=1)

    class Fake:  # what describe_signals reads from a TrafficSignalEnv
        topologies = (movement_topology("J1", []),)
        phase_names = env.phase_names
        unmapped_signals = {"J1": "it controls no links", "J9": "it controls no links"}

    text = format_signals(describe_signals(Fake()))
    assert text.splitlines()[0] == "signal J1: not mapped: it controls no links"
    assert "signal J9: not mapped: it controls no links" in text


def test_mask_share_on_the_mock_env():
    td = MockSignalEnv(n_agents=3).reset()  # agent 0 has no W approach (9 channels)
    for directions, shares in [(("W",), [3 / 9, 0.25, 0.25]), (("W", "E"), [6 / 9, 0.5, 0.5])]:
        out = SensorFailureAttack(directions)(td.clone())
        failed, valid = out["agents", "sensor_failed"], out["agents", "valid"]
        assert (failed.sum(-1) / valid.sum(-1)).tolist() == pytest.approx(shares)
        old = SensorFailureAttack(directions, substitute=False)(td.clone())["agents", "sensor_failed"]
        assert torch.equal(old[1:], failed[1:])  # full junctions: exactly as named, as before
        assert not old[0, :3].any() and old[0].sum() == 3 * (len(directions) - 1)


def test_substitution_never_changes_full_junctions_and_stays_near_the_share():
    from itertools import combinations, product

    from mdrc_rl.transforms.attacks.failures import substitute_approaches

    for k in (1, 2, 3):
        for directions in combinations("WENS", k):
            for counts in product(range(4), repeat=4):
                failed = substitute_approaches(directions, counts)
                if min(counts) > 0:
                    assert failed == directions
                assert len(failed) <= k and all(counts["WENS".index(a)] > 0 for a in failed)
                assert len(set(failed)) == len(failed)


# ------------------------------------------------------------------ the env's answer to unmappable signals
def _ingolstadt21() -> str:
    from mdrc_rl.scenarios.vendored import sumo_rl_dir

    return str(sumo_rl_dir() / "nets" / "RESCO" / "ingolstadt21" / "ingolstadt21.sumocfg")


def test_env_refuses_an_unmappable_signal_by_id_and_file(tmp_path):
    import mdrc_rl

    with pytest.raises(ValueError, match=r"ingolstadt21\.net\.xml.*signal '243641585': one state index drives"):
        mdrc_rl.make_env(_ingolstadt21(), cache_dir=tmp_path)
    right_only = build_junction(tmp_path, {"w": WEST, "s": SOUTH}, [C("w_in", "s_out")], name="right")
    routes = write_routes(tmp_path / "r.rou.xml", [("w_in", "s_out")])
    with pytest.raises(ValueError, match=r"right\.net\.xml.*only right turns.*no signal of this network can be mapped"):
        mdrc_rl.make_env(right_only, routes=[routes], cache_dir=tmp_path, unmappable="skip")


def test_skipped_signals_keep_their_program_and_are_listed(tmp_path):
    import mdrc_rl
    from mdrc_rl.cli import main

    with pytest.warns(UserWarning, match="not controlled: signal '243641585'"):
        env = mdrc_rl.make_env(_ingolstadt21(), cache_dir=tmp_path, unmappable="skip", episode_seconds=60)
    try:
        assert env.n_agents == 20 and "243641585" not in env.tls_ids
        assert list(env.unmapped_signals) == ["243641585"]
        assert "signal 243641585: not mapped" in format_signals(describe_signals(env))
        assert env.rollout(10)["agents", "observation"].shape[1] == 20
    finally:
        env.close()
    with pytest.warns(UserWarning):
        assert main(["simulate", "--scenario", _ingolstadt21(), "scenario.unmappable=skip", "env.episode_seconds=60", "--quiet"]) == 0
