"""The zero-fill and upstream-interpolation baselines, and the env's upstream relation."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.transforms import Transform

import mdrc_rl
from mdrc_rl import keys
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.layout import APPROACHES, channel_index
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import (
    LastValueHold,
    RandomChannelFailureAttack,
    SensorFailureAttack,
    UpstreamInterpolation,
    ZeroFill,
)

PRESSURE, RUNNING = 0, 1  # the mock's two features
EASTBOUND = [channel_index(*m) for m in (("W", "T"), ("N", "L"), ("S", "R"))]


def corridor_of_two() -> torch.Tensor:
    """1's W approach is fed by 0's eastbound movements (0 has all four approaches here)."""
    relation = torch.zeros(2, 4, 2, 12, dtype=torch.bool)
    relation[1, APPROACHES.index("W"), 0, EASTBOUND] = True
    return relation


class SensorFailsFrom(SensorFailureAttack):
    """Directional sensors that fail from ``onset_s`` on: before that they are trusted, so a
    recovery has a last trusted value to start from (a failure from the reset has none)."""

    def __init__(self, onset_s: int, directions=("W",)) -> None:
        super().__init__(directions)
        self.onset_s = int(onset_s)

    def corrupt(self, td):
        self._on = int(td.get(keys.SIM_TIME).min()) >= self.onset_s  # sub-envs of a batch run in step
        return super().corrupt(td)

    def failed_channels(self, observation, valid=None):
        failed = super().failed_channels(observation, valid)
        return failed if self._on else torch.zeros_like(failed)


class NaNReadings(Transform):
    """Some readings arrive as nan or +-inf (a fixed pattern moving with the clock)."""

    def _call(self, td):
        obs = td.get(keys.OBSERVATION).clone()
        t = int(td.get(keys.SIM_TIME)) // 15
        n, c, f = obs.shape
        pattern = (torch.arange(n * c * f).reshape(n, c, f) + t) % 5
        obs[pattern == 0] = float("nan")
        obs[pattern == 3] = float("inf") if t % 2 else float("-inf")
        td.set(keys.OBSERVATION, obs)
        return td

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)


def cycling(td: TensorDict) -> TensorDict:
    """The four phases in turn, one decision each: actions that ignore the observation, so
    every recovery sees the same clean trajectory."""
    n = td.get(keys.OBSERVATION).shape[-3]
    phase = (int(td.get(keys.SIM_TIME)) // 15) % 4
    return td.set(keys.ACTION, torch.full((n,), phase, dtype=torch.int64))


def rollout(recovery, attack, n_agents=6, decisions=40, seed=0, extra=()):
    env = TransformedEnv(MockSignalEnv(n_agents=n_agents, episode_decisions=decisions, seed=seed),
                         Compose(*extra, attack, recovery))  # fmt: skip
    return env.rollout(decisions, cycling), env


def failed_mae(td: TensorDict) -> torch.Tensor:
    """MAE per feature over the failed channels, recovered vs clean, (F,)."""
    failed = td[keys.SENSOR_FAILED]
    return (td[keys.OBSERVATION] - td[keys.OBSERVATION_CLEAN]).abs()[failed].mean(0)


# ------------------------------------------------------------------ ZeroFill
def test_zero_fill_zeroes_exactly_the_untrusted_channels():
    td = MockSignalEnv(n_agents=5, seed=2).rollout(6)
    received = td[keys.OBSERVATION].clone()
    mask = torch.rand(received.shape[:-1], generator=torch.Generator().manual_seed(0)) > 0.3
    received[2, 1, 7, 1] = float("nan")  # a trusted channel's non-finite reading
    td[keys.OBSERVATION], td[keys.SENSOR_MASK] = received.clone(), mask
    out = ZeroFill()(td)[keys.OBSERVATION]
    untrusted = (~mask).unsqueeze(-1).expand_as(received) | ~received.isfinite()
    assert torch.equal(out[untrusted], torch.zeros(int(untrusted.sum())))
    assert torch.equal(out[~untrusted], received[~untrusted])
    assert out[2, 1, 7, 0] == received[2, 1, 7, 0]  # the other feature of that channel is kept


def test_zero_fill_keeps_no_state_and_equals_hold_for_failures_from_the_reset():
    zero, env = rollout(ZeroFill(), SensorFailureAttack(("W",)))
    assert env.transform[-1]._episode is None
    hold, _ = rollout(LastValueHold(), SensorFailureAttack(("W",)))
    # Failed from the first observation, a sensor has no trusted value to hold: both read 0.
    assert torch.equal(zero[keys.OBSERVATION], hold[keys.OBSERVATION])


# ------------------------------------------------------------------ UpstreamInterpolation on the mock
def test_interp_reads_the_relation_from_the_env_at_reset():
    recovery = UpstreamInterpolation()
    assert "LastValueHold" in repr(recovery)
    _, env = rollout(recovery, SensorFailsFrom(75), n_agents=3)
    assert torch.equal(recovery.upstream, env.base_env.upstream_channels)
    assert repr(recovery) == "UpstreamInterpolation(upstream: 4 of 12 approaches fed, corrected features: running)"


def test_interp_recovers_a_mid_episode_w_failure_better_than_hold_on_the_mock():
    """Sensor W fails at every intersection from the 6th decision on.

    The mock's arrivals ignore the corridor (the relation only describes it), so what
    interp gains here is the trend every queue shares under cycling phases (arrivals
    outpace service), seen through the upstream's trusted feeders (N_L, S_R; its W_T has
    failed too), not a physical link.
    """
    maes = {}
    for name, recovery in (("hold", LastValueHold()), ("interp", UpstreamInterpolation())):
        maes[name] = torch.stack([failed_mae(rollout(recovery, SensorFailsFrom(75), seed=s)[0]) for s in range(3)])
    hold, interp = maes["hold"], maes["interp"]
    assert torch.equal(interp[:, PRESSURE], hold[:, PRESSURE])  # pressure is held, not corrected
    assert (interp[:, RUNNING] < 0.8 * hold[:, RUNNING]).all(), (hold, interp)


def test_interp_follows_a_changing_upstream_flow_exactly_as_documented():
    """A 2-intersection corridor: 0 sends a platoon east into 1's W approach, whose sensor fails."""
    recovery = UpstreamInterpolation(corridor_of_two(), features=("pressure", "running"))
    obs = torch.zeros(4, 2, 12, 2)
    # 0's eastbound feeders (W_T, N_L, S_R), running: 9 in all, 9, 15 (a platoon), then none.
    obs[:, 0, EASTBOUND, RUNNING] = torch.tensor([[3.0, 3, 3], [4, 3, 2], [6, 5, 4], [0, 0, 0]])
    obs[:, 0, EASTBOUND, PRESSURE] = torch.tensor([[0.0], [5], [10], [-5]])  # pressure is held whatever it does
    held = torch.tensor([[1.0, 2], [2, 4], [-1, 0]])  # 1's W (L, T, R): pressure, running
    obs[0, 1, 0:3] = held  # trusted at t = 0 only
    trusted = torch.ones(4, 2, 12, dtype=torch.bool)
    trusted[1:, 1, 0:3] = False  # 1's W sensor fails from t = 1
    trusted[2, 0, EASTBOUND[0]] = False  # at t = 2, 0's W_T feeder is untrusted too: left out of delta
    valid = torch.ones(2, 12, dtype=torch.bool)
    out = []
    for t in range(4):
        td = TensorDict({keys.AGENTS: TensorDict({"observation": obs[t].clone(), "sensor_mask": trusted[t],
                                                  "valid": valid}, batch_size=(2,))}, batch_size=())  # fmt: skip
        out.append(recovery._call(td)[keys.OBSERVATION][1, 0:3])  # as inside an env: the state advances
    assert torch.equal(out[0], held)
    shares = torch.tensor([2.0, 4, 0]) / 6  # from the held running values of L, T, R
    deltas = {1: 9 - 9, 2: (5 + 4) - (3 + 3), 3: 0 - 9}  # feeders trusted at t = 0 and now: now minus then
    for t, delta in deltas.items():
        expected = held.clone()
        expected[:, RUNNING] = (held[:, RUNNING] + shares * delta).clamp(min=0)
        assert torch.allclose(out[t], expected), (t, out[t], expected)
    assert out[2][:, RUNNING].tolist() == [3.0, 6.0, 0.0]  # the platoon: 2 + 1, 4 + 2
    assert out[3][:, RUNNING].tolist() == [0.0, 0.0, 0.0]  # 2 - 3 and 4 - 6, clipped at 0


def test_interp_splits_equally_over_existing_turns_when_all_held_values_are_zero():
    recovery = UpstreamInterpolation(corridor_of_two(), features=("running",))
    valid = torch.ones(2, 12, dtype=torch.bool)
    valid[1, 2] = False  # 1's W approach has no right turn
    obs = torch.zeros(2, 2, 12, 1)
    obs[1, 0, EASTBOUND, 0] = torch.tensor([4.0, 1.0, 1.0])  # upstream grows by 6
    trusted = torch.ones(2, 2, 12, dtype=torch.bool)
    trusted[1, 1, 0:3] = False
    for t in range(2):
        td = TensorDict({keys.AGENTS: TensorDict({"observation": obs[t], "sensor_mask": trusted[t], "valid": valid},
                                                 batch_size=(2,))}, batch_size=())  # fmt: skip
        out = recovery._call(td)[keys.OBSERVATION]
    assert out[1, 0:3, 0].tolist() == [3.0, 3.0, 0.0]  # 6 over the two turns that exist


def test_boundary_approaches_and_no_relation_fall_back_to_hold():
    # N and S are boundary approaches of the mock corridor: nothing upstream to follow.
    hold, _ = rollout(LastValueHold(), SensorFailsFrom(75, ("N", "S")))
    interp, _ = rollout(UpstreamInterpolation(), SensorFailsFrom(75, ("N", "S")))
    assert torch.equal(interp[keys.OBSERVATION], hold[keys.OBSERVATION])
    # The ends of the corridor: 0's E approach is fed by 1, 5's W approach by 4; 0 has no W, 5's E is a boundary.
    recovery = UpstreamInterpolation()
    _, env = rollout(recovery, SensorFailsFrom(75, ("W", "E")))
    fed = recovery.upstream.any(-1).any(-1)
    assert fed[:, APPROACHES.index("N")].sum() == fed[:, APPROACHES.index("S")].sum() == 0
    assert not fed[5, APPROACHES.index("E")] and fed[4, APPROACHES.index("E")]
    # Without a relation (a batched env forwards no property), it is LastValueHold exactly.
    phase0 = lambda td: td.set(keys.ACTION, torch.zeros(2, 4, dtype=torch.int64))  # noqa: E731
    runs = []
    for recovery in (UpstreamInterpolation(), LastValueHold()):
        serial = TransformedEnv(SerialEnv(2, MockSignalEnv), Compose(SensorFailsFrom(30), recovery))
        try:
            runs.append(serial.rollout(8, phase0))
        finally:
            serial.close()
        assert "LastValueHold" in repr(recovery)
    assert runs[0][keys.SENSOR_FAILED][:, -1].any()
    assert torch.equal(runs[0][keys.OBSERVATION], runs[1][keys.OBSERVATION])


@pytest.mark.parametrize("make", [LastValueHold, UpstreamInterpolation, ZeroFill])
def test_outputs_finite_and_counts_non_negative_with_nan_readings(make):
    td, _ = rollout(make(), SensorFailsFrom(45, ("W", "E")), extra=(NaNReadings(),))
    out = td[keys.OBSERVATION]
    assert not td[keys.OBSERVATION_CLEAN].isfinite().all()  # the readings did arrive non-finite
    assert out.isfinite().all()
    assert (out[..., RUNNING] >= 0).all()


def test_interp_partial_reset_keeps_the_other_sub_envs_state():
    twelve = functools.partial(MockSignalEnv, n_agents=12)
    recovery = UpstreamInterpolation(twelve().upstream_channels)
    env = TransformedEnv(SerialEnv(2, twelve), Compose(RandomChannelFailureAttack(0.3, seed=1), recovery))
    try:
        td = env.reset()
        for _ in range(3):
            td[keys.ACTION] = torch.zeros(2, 12, dtype=torch.int64)
            td = env.step(td)[keys.NEXT]
        before = {k: v.clone() for k, v in recovery._episode.items()}
        assert before["ref"].shape[:3] == (2, 12, 12) and before["ref"].shape[3] > 0
        env.reset(td.clone().set(keys.RESET, torch.tensor([[False], [True]])))
        assert all(torch.equal(recovery._episode[k][0], v[0]) for k, v in before.items())
    finally:
        env.close()


def test_interp_refuses_a_relation_of_the_wrong_shape_or_size():
    with pytest.raises(ValueError, match=r"shape \(N, 4, N, 12\).*got \(3, 4, 2, 12\)"):
        UpstreamInterpolation(torch.zeros(3, 4, 2, 12, dtype=torch.bool))
    recovery = UpstreamInterpolation(MockSignalEnv(n_agents=3).upstream_channels)
    with pytest.raises(ValueError, match="for 3 intersections, got an observation of 4"):
        recovery(MockSignalEnv(n_agents=4).reset())


# ------------------------------------------------------------------ the relation on real SUMO networks
def _check_relation(env: TrafficSignalEnv, grid: bool) -> torch.Tensor:
    """Every relation found is an edge from the feeder's outgoing side to the approach.

    Checked against the layout (the feeder's outgoing edge is one of the approach's incoming
    edges), against SUMO (the signalized junctions those incoming edges start from) and, on
    an axis-aligned grid, against geometry (the upstream neighbour is on the approach's side).
    """
    up = env.upstream_channels
    n = env.n_agents
    assert up.shape == (n, 4, n, 12) and up.dtype == torch.bool
    sumo = env._sim.sumo
    junction_of = {j: tls for tls in env.tls_ids for j in sumo.trafficlight.getControlledJunctions(tls)}
    for i, topo in enumerate(env.topologies):
        for a in range(4):
            incoming = {lane.rsplit("_", 1)[0] for c in range(3 * a, 3 * a + 3) for lane in topo.channel_in_lanes[c]}
            for j, d in up[i, a].nonzero().tolist():
                assert set(env.topologies[j].channel_out_edges[d]) & incoming, (i, a, j, d)
                assert env.valid[j, d]
            # Independently of the layout: SUMO says where each incoming edge starts.
            upstream = {junction_of.get(sumo.edge.getFromJunction(e)) for e in incoming} - {None}
            assert {env.tls_ids[j] for j in up[i, a].nonzero()[:, 0].tolist()} == upstream, (i, a)
            if grid and upstream:  # the neighbour lies on the approach's side
                j = env.tls_ids.index(upstream.pop())
                offset = env.positions[j] - env.positions[i]
                side = {"W": (-1, 0), "E": (1, 0), "N": (0, 1), "S": (0, -1)}[APPROACHES[a]]
                assert torch.allclose(offset / offset.norm(), torch.tensor(side, dtype=torch.float32), atol=0.05)
    return up


@pytest.mark.sumo
def test_upstream_relation_on_the_2x2_grid(grid2x2):
    env = TrafficSignalEnv(grid2x2, episode_seconds=30)
    try:
        up = _check_relation(env, grid=True)
    finally:
        env.close()
    fed = up.any(-1).any(-1)
    assert fed.sum(-1).tolist() == [2, 2, 2, 2]  # each corner junction: its two neighbours
    # A through road of the grid: the neighbour's straight movement and the two turns onto it.
    assert (up.sum((-1, -2))[fed] == 3).all()


@pytest.mark.sumo
def test_upstream_relation_on_jinan_interior_intersections_have_four_neighbours():
    env = mdrc_rl.make_env("jinan_1", episode_seconds=30)
    try:
        up = _check_relation(env, grid=True)
        position = env.positions.round()
    finally:
        env.close()
    fed = up.any(-1).any(-1)
    xs, ys = position[:, 0].unique(), position[:, 1].unique()
    for i, (x, y) in enumerate(position.tolist()):
        interior = {"W": x > xs.min(), "E": x < xs.max(), "N": y < ys.max(), "S": y > ys.min()}
        assert fed[i].tolist() == [interior[a] for a in APPROACHES], (i, x, y)


@pytest.mark.sumo
def test_upstream_relation_on_an_irregular_city_is_consistent():
    # Cologne's signals are mostly joined to each other through unsignalized junctions
    # (split edges), so few approaches have a signalized intersection directly upstream.
    env = mdrc_rl.make_env("cologne8", episode_seconds=30)
    try:
        up = _check_relation(env, grid=False)
    finally:
        env.close()
    assert 0 < int(up.any(-1).any(-1).sum()) < int(env.valid.view(-1, 4, 3).any(-1).sum())
