"""``TrajectoryReplayEnv``: one recorded episode of sensor states, replayed as an env.

For open-loop evaluation of attacks and recoveries on held-out data: the states do not
depend on the actions (it is a recording), so a recovery's fidelity can be measured
quickly and identically for every defense. Same keys and specs as
:class:`~mdrc_rl.envs.TrafficSignalEnv`; the reward is 0.

Examples:
    >>> import torch
    >>> env = TrajectoryReplayEnv(torch.rand(5, 3, 12, 2), torch.zeros(5, 3, 8), torch.ones(3, 12, dtype=torch.bool))
    >>> env.rollout(10)["agents", "observation"].shape   # 4 steps after the first state
    torch.Size([4, 3, 12, 2])
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from mdrc_rl import keys
from mdrc_rl.envs.specs import assign_specs


class TrajectoryReplayEnv(EnvBase):
    """Replays ``states`` (T, N, 12, F) with ``phases`` (T, N, 8) and ``valid`` (N, 12).

    Args:
        states: Clean sensor states per decision.
        phases: One-hot phase in force at each state.
        valid: Existing channels.
        decision_interval: Seconds per decision (for ``sim_time``).
        n_phases: Size of the action space.
    """

    def __init__(self, states, phases, valid, decision_interval: int = 15, n_phases: int = 4) -> None:
        super().__init__(batch_size=torch.Size(()))
        if states.dim() != 4 or phases.shape[:2] != states.shape[:2] or valid.shape != (states.shape[1], 12):
            raise ValueError(
                f"expected states (T, N, 12, F), phases (T, N, 8), valid (N, 12); got "
                f"{tuple(states.shape)}, {tuple(phases.shape)}, {tuple(valid.shape)}"
            )
        self.states, self.phases, self.valid = states.float(), phases.float(), valid.bool()
        self.n_agents, self.decision_interval = states.shape[1], int(decision_interval)
        self.n_phases = int(n_phases)
        assign_specs(self, self.n_agents, states.shape[-1], self.n_phases)

    def _set_seed(self, seed):
        return None

    def _reset(self, tensordict=None, **kwargs) -> TensorDictBase:
        self._t = 0
        return self._observation(reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._t += 1
        return self._observation(reward=True)

    def _observation(self, reward: bool) -> TensorDictBase:
        t = self._t
        agents = {"observation": self.states[t].clone(), "phase": self.phases[t].clone(), "valid": self.valid.clone()}
        if reward:
            agents["reward"] = torch.zeros(self.n_agents, 1)
        done = torch.tensor([t >= self.states.shape[0] - 1])
        return TensorDict(
            {
                keys.AGENTS: TensorDict(agents, batch_size=(self.n_agents,)),
                keys.SIM_TIME: torch.tensor(t * self.decision_interval),
                keys.DONE: done,
                keys.TERMINATED: torch.zeros(1, dtype=torch.bool),
                keys.TRUNCATED: done.clone(),
            },
            batch_size=(),
        )
