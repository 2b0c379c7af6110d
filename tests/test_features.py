"""Per-lane readings mixed into movement features."""

import numpy as np
import pytest

from mdrc_rl.envs.features import MovementSensors, check_features
from mdrc_rl.envs.topology import LinkGeometry, channel_index, movement_topology


def junction():
    # W approach: lane w_1 straight only, lane w_0 shared straight + right.
    links = [
        LinkGeometry(0, "w_1", "e_out_0", "w", "e_out", 0.0, 0.0),
        LinkGeometry(1, "w_0", "e_out_1", "w", "e_out", 0.0, 0.0),
        LinkGeometry(2, "w_0", "s_out_0", "w", "s_out", 0.0, -90.0),
    ]
    topo = movement_topology("J", links)
    lengths = {"w_0": 300.0, "w_1": 300.0}
    edge_lanes = {"e_out": ("e_out_0", "e_out_1"), "s_out": ("s_out_0",)}
    return topo, lengths, edge_lanes


def test_shared_lane_is_split_and_pressures_follow_definitions():
    topo, lengths, edge_lanes = junction()
    sensors = MovementSensors([topo], ["queue", "pressure", "raw_pressure", "count"], lengths, edge_lanes)
    lanes_in = list(sensors.in_lanes)  # sorted: w_0, w_1
    lanes_out = list(sensors.out_lanes)  # e_out_0, e_out_1, s_out_0
    in_halting = np.array([4.0, 2.0])[[lanes_in.index("w_0"), lanes_in.index("w_1")]]
    out_halting = np.zeros(3)
    out_halting[lanes_out.index("e_out_0")] = 1.0
    out_halting[lanes_out.index("e_out_1")] = 3.0
    out_halting[lanes_out.index("s_out_0")] = 5.0
    values = sensors.aggregate(in_halting, in_halting + 1, np.zeros(2), out_halting)
    wt, wr = channel_index("W", "T"), channel_index("W", "R")
    # Straight: all of w_1 (2) + half of shared w_0 (2); right: the other half of w_0.
    assert values["queue"][0, wt] == pytest.approx(4.0)
    assert values["queue"][0, wr] == pytest.approx(2.0)
    # Efficient pressure subtracts the mean downstream queue, raw pressure the sum.
    assert values["pressure"][0, wt] == pytest.approx(4.0 - 2.0)
    assert values["raw_pressure"][0, wt] == pytest.approx(4.0 - 4.0)
    assert values["raw_pressure"][0, wr] == pytest.approx(2.0 - 5.0)
    assert values["count"][0].sum() == pytest.approx(in_halting.sum() + 2)
    # Intersection totals count every lane once: in 4 + 2, out 1 + 3 + 5.
    assert values["intersection_queue"].tolist() == [6.0]
    assert values["intersection_pressure"].tolist() == [6.0 - 9.0]
    obs = sensors.stack(values)
    assert obs.shape == (1, 12, 4)
    assert obs[0, wt, 1] == values["pressure"][0, wt]


def test_feature_names_are_checked():
    with pytest.raises(ValueError, match="unknown feature"):
        check_features(["pressure", "speed"])
    with pytest.raises(TypeError, match="sequence of names"):
        check_features("pressure")
    with pytest.raises(ValueError, match="repeat"):
        check_features(["queue", "queue"])
