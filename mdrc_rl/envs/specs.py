"""The specs of a signal-control env in the group layout of DESIGN.md (one place for all envs).

Examples:
    >>> specs = signal_specs(n_agents=3, n_features=2, n_phases=4)
    >>> specs["observation"]["agents", "observation"].shape
    torch.Size([3, 12, 2])
"""

from __future__ import annotations

import torch
from torchrl.data import Binary, Categorical, Composite, Unbounded

from mdrc_rl import keys
from mdrc_rl.envs.flows import COUNTS, RELATIONS
from mdrc_rl.layout import MAX_PHASES, N_CHANNELS


def signal_specs(n_agents: int, n_features: int, n_phases: int, n_roads: int | None = None) -> dict[str, Composite]:
    """Observation, action, reward and done specs for N intersections and F features.

    ``n_roads``: the env counts road flows (``road_flows=True``): a ``"roads"`` group of R roads.
    """
    n = n_agents
    observation = Composite(
        agents=Composite(
            observation=Unbounded((n, N_CHANNELS, n_features), dtype=torch.float32),
            phase=Binary(n=MAX_PHASES, shape=(n, MAX_PHASES), dtype=torch.float32),
            valid=Binary(n=N_CHANNELS, shape=(n, N_CHANNELS), dtype=torch.bool),
            shape=(n,),
        ),
        sim_time=Unbounded((), dtype=torch.int64),
    )
    if n_roads is not None:
        observation[keys.ROADS] = Composite(
            {name: Unbounded((n_roads,), dtype=torch.int64) for name in ("on", *COUNTS, *RELATIONS)}, shape=(n_roads,)
        )
    return {
        "observation": observation,
        "action": Composite(
            agents=Composite(action=Categorical(n_phases, shape=(n,), dtype=torch.int64), shape=(n,))
        ),
        "reward": Composite(agents=Composite(reward=Unbounded((n, 1), dtype=torch.float32), shape=(n,))),
        "done": Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool),
        ),
    }


def assign_specs(env, n_agents: int, n_features: int, n_phases: int, n_roads: int | None = None) -> None:
    """Set ``env``'s four specs (call from ``_make_spec``)."""
    specs = signal_specs(n_agents, n_features, n_phases, n_roads)
    env.observation_spec = specs["observation"]
    env.action_spec = specs["action"]
    env.reward_spec = specs["reward"]
    env.done_spec = specs["done"]
