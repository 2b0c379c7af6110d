"""Movement channels from geometry: approaches, turns, phase state strings."""

import numpy as np
import pytest

from mdrc_rl.envs.topology import (
    CHANNEL_NAMES,
    LinkGeometry,
    assign_approaches,
    channel_index,
    classify_turn,
    mapping_problem,
    movement_topology,
    phase_channels,
    phase_names,
)

# A four-arm junction: headings of travel on each incoming road (from W heads east, ...).
IN = {"w": 0.0, "e": 180.0, "n": -90.0, "s": 90.0}
OUT = {"to_e": 0.0, "to_w": 180.0, "to_s": -90.0, "to_n": 90.0}
TURNS = {  # incoming road -> (left, straight, right) outgoing road
    "w": ("to_n", "to_e", "to_s"),
    "e": ("to_s", "to_w", "to_n"),
    "n": ("to_e", "to_s", "to_w"),
    "s": ("to_w", "to_n", "to_e"),
}


def four_arm_links(rotate: float = 0.0):
    links = []
    for road in ("n", "e", "s", "w"):  # deliberately not W, E, N, S order
        for turn, out in zip("LTR", TURNS[road], strict=True):
            links.append(
                LinkGeometry(
                    index=len(links),
                    in_lane=f"{road}_{'RTL'.index(turn)}",
                    out_lane=f"{out}_0",
                    in_edge=road,
                    out_edge=out,
                    in_heading=IN[road] + rotate,
                    out_heading=OUT[out] + rotate,
                )
            )
    return links


@pytest.mark.parametrize("rotate", [0.0, 20.0, -30.0])
def test_channels_follow_geometry_not_link_order(rotate):
    topo = movement_topology("J", four_arm_links(rotate))
    names = [CHANNEL_NAMES[c] for c in topo.link_channel]
    assert names[:3] == ["N_L", "N_T", "N_R"]
    assert names[-3:] == ["W_L", "W_T", "W_R"]
    assert topo.valid.all()
    assert topo.channel_in_lanes[channel_index("W", "L")] == ("w_2",)
    assert topo.channel_out_edges[channel_index("S", "T")] == ("to_n",)


def test_missing_approach_is_invalid_and_phases_give_right_turns_green():
    links = [x for x in four_arm_links() if x.in_edge != "s"]
    topo = movement_topology("T", links)
    assert not topo.valid[9:].any() and topo.valid[:9].all()
    state = topo.green_state("WT_ET")
    by_name = {CHANNEL_NAMES[c]: s for c, s in zip(topo.link_channel, state, strict=True) if c >= 0}
    assert state[6:9] == "rrr"  # indices of the removed arm stay red
    assert by_name["W_T"] == by_name["E_T"] == "G"
    assert by_name["W_R"] == by_name["N_R"] == "g"
    assert by_name["W_L"] == by_name["N_T"] == "r"


def test_yellow_only_for_movements_that_lose_green():
    topo = movement_topology("J", four_arm_links())
    state = topo.yellow_state("WT_ET", "WL_WT")
    by_name = {CHANNEL_NAMES[c]: s for c, s in zip(topo.link_channel, state, strict=True)}
    assert by_name["W_T"] == "G"  # green in both
    assert by_name["E_T"] == "y"  # loses green
    assert by_name["W_L"] == "r"  # waits for its green
    assert by_name["S_R"] == "g"


def test_irregular_junction_gets_distinct_approaches():
    # Two roads leaning north-west and north-east must not both become "N".
    assign = assign_approaches({"a": -60.0, "b": -120.0, "c": 80.0})
    assert len(set(assign.values())) == 3


def test_turn_classification_and_errors():
    assert classify_turn(90.0, 180.0) == "L"
    assert classify_turn(90.0, 0.0) == "R"
    assert classify_turn(170.0, -170.0) == "T"
    assert classify_turn(0.0, 180.0) == "L"  # u-turn counts as left
    with pytest.raises(ValueError, match="expected approach"):
        channel_index("X", "L")
    with pytest.raises(ValueError, match="n_phases must be 4 or 8"):
        phase_names(5)
    empty = movement_topology("J", [])  # no error: mapping_problem reports it
    assert empty.n_links == 0 and not empty.valid.any()


def test_phase_channels_cover_all_non_right_movements():
    covered = set()
    for name in phase_names(4):
        covered |= set(phase_channels(name))
    assert covered == {i for i in range(12) if i % 3 != 2}
    assert np.unique([len(phase_channels(p)) for p in phase_names(8)]).tolist() == [2]


def test_shared_lane_movements_get_permissive_green_not_red():
    # One lane "w_0" carries W left, straight and right (as at Cologne's junctions): a
    # red left arrow there would stop the straight traffic behind a waiting left-turner.
    links = [
        LinkGeometry(0, "w_0", "to_n_0", "w", "to_n", 0.0, 90.0),
        LinkGeometry(1, "w_0", "to_e_0", "w", "to_e", 0.0, 0.0),
        LinkGeometry(2, "w_0", "to_s_0", "w", "to_s", 0.0, -90.0),
        LinkGeometry(3, "n_0", "to_s_0", "n", "to_s", -90.0, -90.0),
    ]
    topo = movement_topology("J", links)
    assert topo.green_state("WT_ET") == "gGgr"
    assert topo.green_state("WL_EL") == "Gggr"
    assert topo.green_state("NT_ST") == "rrgG"
    assert topo.yellow_state("WT_ET", "NT_ST") == "yygr"
    assert topo.yellow_state("WT_ET", "WL_EL") == "Gggr"  # the lane keeps its green, no yellow


def test_mapping_problem_names_each_reason():
    assert mapping_problem(movement_topology("J", four_arm_links())) is None
    t_junction = [x for x in four_arm_links() if x.in_edge != "w"]
    assert mapping_problem(movement_topology("T", t_junction)) is None  # some phases masked
    assert mapping_problem(movement_topology("J", [])) == "it controls no links"
    rights = [x for x in four_arm_links() if x.in_lane.endswith("_0")]  # lane 0 turns right
    reason = mapping_problem(movement_topology("J", rights), n_phases=8)
    assert "no benchmark phase (WT_ET" in reason and "NL_NT" in reason
    assert "only right turns (W_R, E_R, N_R, S_R)" in reason
    # One state index for the whole west approach: its channels cannot be switched apart.
    shared = [x if x.in_edge != "w" else LinkGeometry(9, *list(vars(x).values())[1:]) for x in four_arm_links()]
    topo = movement_topology("J", shared)
    assert topo.index_channels[9] == (0, 1, 2)
    assert mapping_problem(topo).endswith("switch separately: index 9 (W_L W_T W_R)")
