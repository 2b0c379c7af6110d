"""The recovered history a recovery is conditioned on, as two transforms around the recovery.

MDRC conditions each recovery on the last H *recovered* states of the intersection: what the
controller was handed, after every projection. So the history is read before the checks and
the recovery (they condition on it) and written after the last stage that changes the
observation (the trust box): two ends of one state.

- :class:`RecoveryHistory`, in front: writes ``("agents", "recovery_history")``, the H states
  this decision is conditioned on: the TensorDict's own when it carries one (replay-buffer
  samples; non-finite entries read 0), else the episode's FIFO (broadcast over leading batch
  dims, as an attacker's batch of candidates), else the warm start: H copies of what was
  received (untrusted channels at 0), or zeros (``warm_start="empty"``: an empty network,
  as every bundled scenario starts).
- :class:`RecordRecovered`, at the end (:meth:`RecoveryHistory.recorder`): inside an env,
  pushes the observation the controller gets into that FIFO. Direct calls never change it.

A reset clears the FIFO; a partial reset of a batched env keeps the rows not being reset.

Examples:
    >>> from torchrl.envs import Compose, TransformedEnv
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> history = RecoveryHistory(length=4)
    >>> env = TransformedEnv(MockSignalEnv(n_agents=2), Compose(history, history.recorder()))
    >>> td = env.reset()
    >>> td["agents", "recovery_history"].shape, history.fifo.shape
    (torch.Size([2, 4, 12, 2]), torch.Size([2, 4, 12, 2]))
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded

from mdrc_rl import keys
from mdrc_rl.configs.groups import WARM_STARTS
from mdrc_rl.transforms.state_transform import StateTransform, fits, keep_rows, reset_rows, sensed


class RecoveryHistory(StateTransform):
    """Writes the recovered history a decision is conditioned on (the front end of the FIFO).

    Args:
        length: H, states kept (the recovery model's ``history``).
        warm_start: ``received`` or ``empty`` (see the module docstring).
        features: Feature names the states must have (None: any).

    Raises:
        ValueError: a length below 1 or an unknown warm start.
    """

    reads = (keys.OBSERVATION, keys.SENSOR_MASK, keys.RECOVERY_HISTORY)
    writes = (keys.RECOVERY_HISTORY,)

    def __init__(self, length: int, warm_start: str = "received", features: tuple[str, ...] | None = None) -> None:
        super().__init__()
        if isinstance(length, bool) or not isinstance(length, int) or length < 1:
            raise ValueError(f"length must be a positive integer (states), got {length!r}")
        if warm_start not in WARM_STARTS:
            raise ValueError(f"warm_start must be one of {WARM_STARTS}, got {warm_start!r}")
        self.length, self.warm_start = length, warm_start
        self.features = None if features is None else tuple(features)
        #: A partial reset's (FIFO before it, rows reset), merged by the recorder.
        self._pending: tuple[dict | None, torch.Tensor] | None = None

    def required_features(self) -> tuple[str, ...] | None:
        return self.features

    def recorder(self) -> RecordRecovered:
        """The transform that ends the chain: pushes what the controller gets into this FIFO."""
        return RecordRecovered(self)

    @property
    def fifo(self) -> torch.Tensor | None:
        """The last H recovered states per intersection, (*env batch, N, H, 12, F); None before an episode."""
        return None if self._episode is None else self._episode.get("fifo")

    @fifo.setter
    def fifo(self, fifo: torch.Tensor | None) -> None:
        self._episode = None if fifo is None else {"fifo": fifo}

    def read(self, td: TensorDictBase) -> torch.Tensor:
        """The history ``td``'s decision is conditioned on (see the module docstring)."""
        stored = td.get(keys.RECOVERY_HISTORY, None)
        if stored is not None:
            return stored if bool(stored.isfinite().all()) else torch.where(stored.isfinite(), stored, torch.zeros_like(stored))
        received, trusted = sensed(td)
        lead = received.shape[:-2]  # (..., N)
        fifo = self.fifo
        if fifo is not None and fits(fifo.shape[:-3], lead):
            return fifo.expand(*lead, *fifo.shape[-3:])
        if self.warm_start == "empty":
            return torch.zeros(*lead, self.length, *received.shape[-2:], dtype=received.dtype, device=received.device)
        warm = torch.where(trusted.unsqueeze(-1), received, torch.zeros_like(received))
        return warm.unsqueeze(-3).expand(*lead, self.length, *received.shape[-2:]).clone()

    def transform_state(self, td: TensorDictBase) -> TensorDictBase:
        return td.set(keys.RECOVERY_HISTORY, self.read(td))

    def push(self, td: TensorDictBase) -> None:
        """Inside an env: the FIFO becomes ``td``'s history less its oldest state, plus ``td``'s observation."""
        history, recovered = td.get(keys.RECOVERY_HISTORY), td.get(keys.OBSERVATION)
        self.fifo = torch.cat([history[..., 1:, :, :], recovered.unsqueeze(-3)], dim=-3).detach()
        if self._pending is not None:  # a partial reset: the other sub-envs keep their history
            kept, rows = self._pending
            self._pending, self._episode = None, keep_rows(kept, self._episode, rows)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        kept = self._episode
        tensordict_reset = super()._reset(tensordict, tensordict_reset)  # clears the FIFO, reads the warm start
        rows = reset_rows(tensordict, tensordict_reset.batch_size)
        self._pending = None if rows is None else (kept, rows)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs = observation_spec[keys.OBSERVATION]
        n, c, f = obs.shape[-3:]
        observation_spec[keys.RECOVERY_HISTORY] = Unbounded((*obs.shape[:-3], n, self.length, c, f), dtype=obs.dtype)
        return observation_spec

    def __repr__(self) -> str:
        return f"RecoveryHistory(length={self.length}, warm_start={self.warm_start!r})"


class RecordRecovered(StateTransform):
    """The back end of a :class:`RecoveryHistory`: inside an env, records what the controller gets.

    Put it after the last stage that changes the observation; direct calls pass through.
    """

    reads = (keys.OBSERVATION, keys.RECOVERY_HISTORY)
    writes = ()

    def __init__(self, history: RecoveryHistory) -> None:
        super().__init__()
        if not isinstance(history, RecoveryHistory):
            raise TypeError(f"history must be a RecoveryHistory, got {type(history).__name__}")
        # A reference, not a submodule: the history is its own stage of the chain.
        self.__dict__["history"] = history

    def transform_state(self, td: TensorDictBase) -> TensorDictBase:
        return td

    def advance(self, td: TensorDictBase) -> TensorDictBase:
        if td.get(keys.RECOVERY_HISTORY, None) is None:
            raise KeyError(f"RecordRecovered needs {keys.RECOVERY_HISTORY}: put its RecoveryHistory in front of the recovery")
        self.history.push(td)
        return td

    def __repr__(self) -> str:
        return "RecordRecovered()"
