"""Simple recovery baselines to set MDRC against: last value held, per-channel Kalman filter.

Both are stateful transforms like :class:`~mdrc_rl.transforms.MDRCRecovery` (state cleared
on reset, updated inside an env, left alone on direct calls) and write the recovered values
to ``("agents", "observation")``, keeping what arrived under
``("agents", "observation_received")``.

- :class:`LastValueHold`: an untrusted channel (sensor mask False) reads the last value it
  had when trusted (0 before any); trusted channels pass through. It cannot remove noise.
- :class:`KalmanRecovery`: every channel and feature is a random walk
  ``x_t = x_{t-1} + w``, ``w ~ N(0, q)``, observed as ``z = x + v``, ``v ~ N(0, r)``; the
  textbook scalar filter, with untrusted channels predicted only. ``q`` comes from the data
  (the mean square clean change between decisions), ``r`` is the noise variance.

Both treat a non-finite reading as untrusted (it reads 0 under ``observation_received``),
so their state and output stay finite.

Examples:
    >>> from torchrl.envs import Compose, TransformedEnv
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> from mdrc_rl.transforms import SensorFailureAttack
    >>> env = TransformedEnv(MockSignalEnv(), Compose(SensorFailureAttack(("N",)), LastValueHold()))
    >>> td = env.rollout(3)
    >>> bool((td["agents", "observation"][:, :, 6:9] == 0).all())   # nothing trusted yet to hold
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from mdrc_rl import keys
from mdrc_rl.transforms.state_transform import StatefulStateTransform, fits


class _StatefulRecovery(StatefulStateTransform):
    reads = (keys.OBSERVATION, keys.SENSOR_MASK, keys.VALID)
    writes = (keys.OBSERVATION, keys.OBSERVATION_RECEIVED)

    def step(self, received, trusted, state):  # pragma: no cover - abstract
        """(recovered, new state) from the received values, trust mask and state (or None)."""
        raise NotImplementedError

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        received = td.get(keys.OBSERVATION)
        mask = td.get(keys.SENSOR_MASK, None)
        trusted = torch.ones_like(received[..., 0], dtype=torch.bool) if mask is None else mask.bool()
        trusted = trusted.unsqueeze(-1)
        if not bool(received.isfinite().all()):  # a non-finite reading is never trusted
            finite = received.isfinite()
            trusted = trusted & finite
            received = torch.where(finite, received, torch.zeros_like(received))
        state = self._episode
        if state is not None and not fits(next(iter(state.values())).shape, received.shape):
            state = None
        recovered, new_state = self.step(received, trusted, state)
        valid = td.get(keys.VALID, None)
        if valid is not None:
            recovered = torch.where(valid.bool().unsqueeze(-1), recovered, torch.zeros_like(recovered))
        td.set(keys.OBSERVATION_RECEIVED, received)
        td.set(keys.OBSERVATION, recovered)
        if update:
            self._episode = {k: v.detach() for k, v in new_state.items()}
        return td

    def transform_observation_spec(self, observation_spec):
        observation_spec[keys.OBSERVATION_RECEIVED] = observation_spec[keys.OBSERVATION].clone()
        return observation_spec


class LastValueHold(_StatefulRecovery):
    """Untrusted channels hold their last trusted value; trusted ones pass through."""

    def step(self, received, trusted, state):
        last = torch.zeros_like(received) if state is None else state["last"].expand_as(received)
        recovered = torch.where(trusted, received, last)
        return recovered, {"last": recovered}

    def __repr__(self) -> str:
        return "LastValueHold()"


class KalmanRecovery(_StatefulRecovery):
    """A scalar Kalman filter per channel and feature (random-walk model).

    Args:
        process_var: q, variance of the clean change between decisions (sensor units²).
        noise_var: r, variance of the observation noise (sensor units²), > 0.
    """

    def __init__(self, process_var: float, noise_var: float) -> None:
        super().__init__()
        if not float(process_var) >= 0 or not float(noise_var) > 0:
            raise ValueError(f"need process_var >= 0 and noise_var > 0, got {process_var}, {noise_var}")
        self.q, self.r = float(process_var), float(noise_var)

    def step(self, received, trusted, state):
        if state is None:  # first decision: the observation itself, with the noise's uncertainty
            x = torch.where(trusted, received, torch.zeros_like(received))
            p = torch.full_like(received, self.r)
            return x, {"x": x, "p": p}
        x, p = state["x"].expand_as(received), state["p"].expand_as(received) + self.q
        gain = torch.where(trusted, p / (p + self.r), torch.zeros_like(p))
        x = x + gain * torch.where(trusted, received - x, torch.zeros_like(x))
        p = (1 - gain) * p
        return x, {"x": x, "p": p}

    def __repr__(self) -> str:
        return f"KalmanRecovery(process_var={self.q:.4g}, noise_var={self.r:.4g})"
