"""TrafficSignalEnv on the synthetic grid: specs, rollouts, error paths, metrics vs SUMO."""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET

import pytest
import torch
from torchrl.envs.utils import check_env_specs

import mdrc_rl
from mdrc_rl import keys
from mdrc_rl.controllers import make_controller
from mdrc_rl.envs import SumoError, TrafficSignalEnv, active_simulation
from mdrc_rl.scenarios.built import write_vehicles_csv

pytestmark = pytest.mark.sumo


@pytest.fixture
def env(grid2x2):
    env = TrafficSignalEnv(grid2x2, episode_seconds=150, features=("pressure", "running", "queue"))
    yield env
    env.close()


def test_specs_pass_torchrl_check(env):
    check_env_specs(env)


def test_rollout_shapes_and_episode_end(env):
    td = env.rollout(100, break_when_any_done=True)
    n = env.n_agents
    assert n == 4
    assert td.shape == (10,)  # 150 s / 15 s
    assert td[keys.OBSERVATION].shape == (10, n, 12, 3)
    assert td["next", keys.REWARD].shape == (10, n, 1)
    assert td["next", keys.DONE][:-1].sum() == 0 and td["next", keys.DONE][-1].all()
    assert td["next", keys.TRUNCATED][-1].all() and not td["next", keys.TERMINATED].any()
    assert td["next", keys.SIM_TIME].tolist() == list(range(15, 151, 15))
    # The phase the env reports next is the phase the controller chose.
    chosen = td[keys.ACTION]
    reported = td["next", keys.PHASE].argmax(-1)
    assert torch.equal(chosen, reported)
    assert td[keys.VALID].all()  # every grid2x2 junction has four arms
    queue = td["next", keys.OBSERVATION][..., 2]
    assert (queue >= 0).all()
    assert torch.allclose(td["next", keys.REWARD].squeeze(-1), -0.25 * queue.sum(-1))


def test_reset_starts_a_new_episode(env):
    env.rollout(3)
    td = env.reset()
    assert int(td[keys.SIM_TIME]) == 0
    assert env.episode_metrics()["vehicles_entered"] <= 1


def test_bad_actions_are_refused(env):
    td = env.reset()
    td[keys.ACTION] = torch.full((env.n_agents,), 7)
    with pytest.raises(ValueError, match=r"phase indices in \[0, 4\)"):
        env.step(td)


def test_a_second_simulation_in_one_process_is_an_error(env, grid2x2):
    with pytest.raises(RuntimeError, match="one simulation per process"):
        TrafficSignalEnv(grid2x2)
    env.close()
    other = TrafficSignalEnv(grid2x2, episode_seconds=30)
    other.close()


def test_sumo_failure_surfaces_its_message_and_closes(grid2x2, tmp_path):
    broken = tmp_path / "broken.net.xml"
    broken.write_text("<net><edge id='x'></net>")
    with pytest.raises(SumoError, match="SUMO failed to start"):
        TrafficSignalEnv(dataclasses.replace(grid2x2, net_file=broken))
    assert active_simulation() is None


def test_unknown_scenario_lists_valid_names():
    with pytest.raises(ValueError, match="jinan_1"):
        mdrc_rl.make_env("atlantis")


def test_same_seed_same_episode(grid2x2):
    results = []
    for _ in range(2):
        env = TrafficSignalEnv(grid2x2, episode_seconds=300, seed=3)
        policy = make_controller("advanced_max_pressure", env)
        env.rollout(100, policy)
        results.append(env.episode_metrics())
        env.close()
    assert results[0] == results[1]


def test_controllers_need_their_features(env):
    with pytest.raises(ValueError, match="raw_pressure"):
        make_controller("max_pressure", env)
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("colight", env)
    td = env.rollout(4, make_controller("fixed_time", env))
    assert td[keys.ACTION][:, 0].tolist() == [0, 1, 1, 2]


def _scripted_scenario(grid2x2, tmp_path):
    """Five vehicles in the first 20 s on the grid's routes: all arrive within 400 s."""
    root = ET.parse(grid2x2.route_file).getroot()
    vehicles = [e for e in root if e.tag == "vehicle"][:5]
    out = ET.Element("routes")
    for vtype in root.iter("vType"):
        out.append(vtype)
    planned = []
    for depart, vehicle in zip(("0", "0", "5", "10", "20"), vehicles, strict=True):
        vehicle.set("depart", depart)
        out.append(vehicle)
        planned.append((vehicle.get("id"), depart, "passenger"))
    routes = tmp_path / "scripted.rou.xml"
    ET.ElementTree(out).write(routes)
    csv = write_vehicles_csv(planned, tmp_path / "scripted.csv")
    return dataclasses.replace(grid2x2, route_file=routes, vehicles_file=csv)


def test_metrics_match_sumo_tripinfo(grid2x2, tmp_path):
    scenario = _scripted_scenario(grid2x2, tmp_path)
    tripinfo = tmp_path / "tripinfo.xml"
    env = TrafficSignalEnv(
        scenario, episode_seconds=405, sumo_options=("--tripinfo-output", str(tripinfo))
    )
    env.rollout(100, make_controller("fixed_time", env))
    ours = env.episode_metrics()
    env.close()  # SUMO writes the tripinfo file on close
    trips = [t.attrib for t in ET.parse(tripinfo).getroot().iter("tripinfo")]
    assert len(trips) == ours["throughput"] == 5
    travel = [float(t["duration"]) + float(t["departDelay"]) for t in trips]
    assert ours["att"] == pytest.approx(sum(travel) / 5)
    durations = [float(t["duration"]) for t in trips]
    assert ours["sumo_duration_arrived"] == pytest.approx(sum(durations) / 5)
    waiting = [float(t["waitingTime"]) for t in trips]
    assert ours["awt"] == pytest.approx(sum(waiting) / 5)
    # FixedTime holds red for someone: the test must exercise waiting, not just driving.
    assert ours["awt"] > 0 and not math.isnan(ours["att_bench"])


def test_cologne8_emergency_vehicles_are_reported_per_class():
    env = TrafficSignalEnv("cologne8", emergency_share=0.1, episode_seconds=600)
    assert env.n_agents == 8 and not env.valid.all()  # T-junctions have missing approaches
    env.rollout(100, make_controller("advanced_max_pressure", env))
    per_class = env.episode_metrics()["per_class"]
    env.close()
    assert per_class["emergency"]["n"] > 0 and per_class["regular"]["n"] > per_class["emergency"]["n"]
    assert per_class["emergency"]["att"] > 0


def test_pressure_reward_is_the_intersection_pressure(grid2x2):
    env = TrafficSignalEnv(grid2x2, episode_seconds=150, reward="pressure", features=("queue",))
    try:
        td = env.rollout(10, make_controller("fixed_time", env))
        reward = td["next", keys.REWARD].squeeze(-1)
        assert (reward <= 0).all() and (reward < 0).any()
    finally:
        env.close()
