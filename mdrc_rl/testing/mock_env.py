"""``MockSignalEnv``: the observation layout of :class:`TrafficSignalEnv` without SUMO.

Queues grow by random arrivals and shrink on the movements the chosen phase serves, so a
policy's actions matter and observations are non-negative counts. It opens no simulation,
so any number of them can live in one process (serial and parallel envs in tests).

Examples:
    >>> env = MockSignalEnv(n_agents=3, seed=0)
    >>> td = env.rollout(4)
    >>> td["agents", "observation"].shape
    torch.Size([4, 3, 12, 2])
    >>> bool(td["agents", "valid"][0, 0, :3].any())   # intersection 0 has no west approach
    False
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from mdrc_rl import keys
from mdrc_rl.envs.flows import COUNTS
from mdrc_rl.envs.specs import assign_specs
from mdrc_rl.envs.topology import (
    APPROACHES,
    MAX_PHASES,
    N_CHANNELS,
    channel_index,
    phase_names,
)
from mdrc_rl.phases import phase_availability, phase_matrix


class MockSignalEnv(EnvBase):
    """N intersections, 12 channels, F features (pressure-like, running-like), 4 phases.

    Args:
        n_agents: Number of intersections.
        n_features: Features per channel.
        episode_decisions: Decisions per episode.
        decision_interval: Seconds per decision (for ``sim_time``).
        seed: Seed of the arrivals.
        road_flows: Also a ``"roads"`` group as ``TrafficSignalEnv``'s: one road per existing
            approach, its upstream end the corridor's neighbour (W: i - 1, E: i + 1; N, S and the
            ends: none); per decision ``entered`` is its arrivals and ``left`` what was served,
            so every road balances. The arrivals do not come from the neighbour, so the
            junctions' balances do not close (a conservation check may flag them).
    """

    def __init__(
        self,
        n_agents: int = 4,
        n_features: int = 2,
        episode_decisions: int = 20,
        decision_interval: int = 15,
        seed: int = 0,
        road_flows: bool = False,
    ) -> None:
        super().__init__(batch_size=torch.Size(()))
        self.road_flows = bool(road_flows)
        self.n_agents, self.n_features = int(n_agents), int(n_features)
        self.episode_decisions, self.decision_interval = int(episode_decisions), int(decision_interval)
        self.phase_names = phase_names(4)
        self.features = ("pressure", "running", "queue", "count")[: self.n_features]
        self.phase_matrix = phase_matrix(self.phase_names)
        self.valid = torch.ones(self.n_agents, N_CHANNELS, dtype=torch.bool)
        self.valid[0, :3] = False  # a T-junction: no west approach
        self.phase_available = phase_availability(self.valid, self.phase_matrix)
        self.generator = torch.Generator().manual_seed(int(seed))
        exists = self.valid.view(self.n_agents, len(APPROACHES), -1).any(-1)
        self._road_slots = exists.flatten().nonzero().squeeze(-1)  # road r feeds approach slot = 4 i + a
        i, a = self._road_slots // len(APPROACHES), self._road_slots % len(APPROACHES)
        west, east = a == APPROACHES.index("W"), a == APPROACHES.index("E")
        up = torch.where(west & (i > 0), i - 1, torch.where(east & (i < self.n_agents - 1), i + 1, -1))
        none = torch.zeros_like(i)  # no road here is fed by a movement (the mock has no exit roads): feeders, lanes 0
        self._relations = {"upstream": up, "downstream": i, "approach": a, "feeders": none, "lanes": none}
        self._make_spec()

    @property
    def upstream_channels(self) -> torch.Tensor:
        """Which movements feed each approach, bool (N, 4, N, 12), as ``TrafficSignalEnv``'s.

        The mock is a two-way east-west corridor, intersection 0 at the west end: the W
        approach of intersection i is fed by i - 1's eastbound movements (W_T, N_L, S_R),
        its E approach by i + 1's westbound ones (E_T, N_R, S_L); N and S approaches are
        boundary approaches. Only existing channels feed, only existing approaches are fed.
        It describes the layout only: the mock's arrivals do not depend on it.

        Examples:
            >>> up = MockSignalEnv(n_agents=3).upstream_channels
            >>> up.shape
            torch.Size([3, 4, 3, 12])
            >>> up[1, 0].nonzero().tolist()   # 1's west approach: 0's W_T (absent), N_L, S_R
            [[0, 6], [0, 11]]
        """
        n = self.n_agents
        relation = torch.zeros(n, len(APPROACHES), n, N_CHANNELS, dtype=torch.bool)
        eastbound = [channel_index(*m) for m in (("W", "T"), ("N", "L"), ("S", "R"))]
        westbound = [channel_index(*m) for m in (("E", "T"), ("N", "R"), ("S", "L"))]
        for i in range(n):
            if i > 0:
                relation[i, APPROACHES.index("W"), i - 1, eastbound] = True
            if i < n - 1:
                relation[i, APPROACHES.index("E"), i + 1, westbound] = True
        fed = self.valid.view(n, len(APPROACHES), -1).any(-1)  # (N, 4) approaches that exist
        return relation & fed[:, :, None, None] & self.valid[None, None]

    def _make_spec(self) -> None:
        assign_specs(self, self.n_agents, self.n_features, len(self.phase_names),
                     len(self._road_slots) if self.road_flows else None)  # fmt: skip

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.generator.manual_seed(int(seed))

    def _arrivals(self) -> torch.Tensor:
        rate = torch.full((self.n_agents, N_CHANNELS), 1.5)
        return torch.poisson(rate, generator=self.generator) * self.valid

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._queue = self._arrivals() * 2
        self._phase = torch.zeros(self.n_agents, dtype=torch.int64)
        self._decision = 0
        self._flows = {"entered": self._per_road(self._queue), "left": torch.zeros(len(self._road_slots))}
        return self._observation(reward=None)

    def _per_road(self, per_channel: torch.Tensor) -> torch.Tensor:
        return per_channel.view(self.n_agents * len(APPROACHES), -1).sum(-1)[self._road_slots]

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION).reshape(self.n_agents).long()
        served = self.phase_matrix[action]  # (N, 12)
        kept = (self._queue - 4.0 * served).clamp(min=0.0)
        arrivals = self._arrivals()
        self._flows = {"entered": self._per_road(arrivals), "left": self._per_road(self._queue - kept)}
        self._queue = kept + arrivals
        self._phase = action
        self._decision += 1
        return self._observation(reward=-0.25 * self._queue.sum(-1, keepdim=True))

    def _observation(self, reward) -> TensorDictBase:
        running = (self._queue * 0.5).round()
        columns = [self._queue - self._queue.mean(-1, keepdim=True).clamp(min=0), running, self._queue, self._queue + running]
        obs = torch.stack(columns[: self.n_features], dim=-1) * self.valid.unsqueeze(-1)
        phase = torch.nn.functional.one_hot(self._phase, MAX_PHASES).float()
        agents = {"observation": obs, "phase": phase, "valid": self.valid.clone()}
        if reward is not None:
            agents["reward"] = reward
        done = torch.tensor([self._decision >= self.episode_decisions])
        out = TensorDict(
            {
                keys.AGENTS: TensorDict(agents, batch_size=(self.n_agents,)),
                keys.SIM_TIME: torch.tensor(self._decision * self.decision_interval),
                keys.DONE: done,
                keys.TERMINATED: torch.zeros(1, dtype=torch.bool),
                keys.TRUNCATED: done.clone(),
            },
            batch_size=(),
        )
        if self.road_flows:
            zeros = torch.zeros(len(self._road_slots), dtype=torch.int64)
            roads = {name: zeros for name in COUNTS} | {k: v.long() for k, v in self._flows.items()}
            roads |= {"on": self._per_road(self._queue).long(), **self._relations}
            out[keys.ROADS] = TensorDict(roads, batch_size=(len(self._road_slots),))
        return out
