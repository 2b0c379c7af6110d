"""Simple recovery baselines to set MDRC against: zeros, last value held, upstream
interpolation, per-channel Kalman filter.

All are transforms like :class:`~mdrc_rl.transforms.MDRCRecovery` (the stateful ones clear
their state on reset, update it inside an env and leave it alone on direct calls) and write
the recovered values to ``("agents", "observation")``, keeping what arrived under
``("agents", "observation_received")``.

- :class:`ZeroFill`: an untrusted channel reads 0; trusted channels pass through. The
  "do nothing clever" baseline; it keeps no state.
- :class:`LastValueHold`: an untrusted channel (sensor mask False) reads the last value it
  had when trusted (0 before any); trusted channels pass through. It cannot remove noise.
- :class:`UpstreamInterpolation`: the held value, moved by the change in what the upstream
  intersection sends into the channel's approach since then (the estimator is in its
  docstring).
- :class:`KalmanRecovery`: every channel and feature is a random walk
  ``x_t = x_{t-1} + w``, ``w ~ N(0, q)``, observed as ``z = x + v``, ``v ~ N(0, r)``; the
  textbook scalar filter, with untrusted channels predicted only. ``q`` comes from the data
  (the mean square clean change between decisions), ``r`` is the noise variance.

All treat a non-finite reading as untrusted (it reads 0 under ``observation_received``),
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

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv

from mdrc_rl import keys
from mdrc_rl.layout import N_CHANNELS
from mdrc_rl.transforms.state_transform import StatefulStateTransform, env_features, fits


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
        if update and new_state is not None:  # None: a recovery that keeps no state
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


class ZeroFill(_StatefulRecovery):
    """Untrusted channels (sensor mask False, or a non-finite reading) read 0; trusted ones pass through.

    What a controller sees when nothing is done about failed sensors but silencing them:
    the baseline every recovery has to beat. It keeps no episode state.

    Examples:
        >>> from mdrc_rl.testing import MockSignalEnv
        >>> td = MockSignalEnv(n_agents=2).reset()
        >>> td["agents", "sensor_mask"] = torch.ones(2, 12, dtype=torch.bool)
        >>> td["agents", "sensor_mask"][1, 4] = False
        >>> td["agents", "observation"][1, 3, 0] = float("nan")   # one reading: that one reads 0
        >>> td["agents", "observation"][1, 3:6].tolist()
        [[nan, 3.0], [1.0, 2.0], [-3.0, 0.0]]
        >>> ZeroFill()(td)["agents", "observation"][1, 3:6].tolist()
        [[0.0, 3.0], [0.0, 0.0], [-3.0, 0.0]]
    """

    def step(self, received, trusted, state):
        return torch.where(trusted, received, torch.zeros_like(received)), None

    def __repr__(self) -> str:
        return "ZeroFill()"


#: Features the upstream correction applies to: vehicles on the incoming lanes, which the
#: upstream intersection's vehicles bound for the approach join. The others are held.
INFLOW_FEATURES = ("running", "queue", "count")


class UpstreamInterpolation(_StatefulRecovery):
    """An untrusted channel: its last trusted value, moved by the change in its upstream flow.

    Notation, per feature: channel ``c = 3a + r`` (approach ``a``, turn ``r``) of
    intersection ``i``; ``x_t(j, d)`` the reading of channel ``d`` of intersection ``j`` at
    decision ``t``; ``tau`` the last decision at which ``(i, c)`` was trusted; the
    *feeders* of approach ``a`` the ``(j, d)`` with ``upstream[i, a, j, d]``: the movements
    of the signalized intersection at the other end of the approach's incoming edge that
    drive onto that edge. For ``(i, c)`` untrusted at ``t``:

    - ``h = x_tau(i, c)``, the held value (0 before any trusted value, as
      :class:`LastValueHold`);
    - ``delta = sum over the feeders trusted both at tau and at t of x_t(j, d) - x_tau(j, d)``,
      the change in what the upstream intersection sends into approach ``a``;
    - ``w = |h| / (|h_L| + |h_T| + |h_R|)``, the channel's share among the held values of
      approach ``a``'s three turns (``1 / k`` over the ``k`` turns that exist, per
      ``("agents", "valid")``, where those are all 0);
    - the estimate is ``h + w * delta``, clipped at 0 where ``h >= 0`` (a count stays >= 0);
      it is ``h`` itself where no feeder is usable: a boundary approach (no signalized
      upstream), a channel never trusted yet, or feeders untrusted at ``tau`` or now.

    Trusted channels pass through. Feeders untrusted at ``tau`` or now are left out of
    ``delta`` rather than voiding it: under a directional mask (sensor W failing at every
    intersection) the upstream's W_T, the main feeder of a W approach, has failed too, and
    requiring every feeder would reduce the estimator to the held value everywhere.
    ``delta`` then misses the change of the feeders left out.

    Features. The correction applies to :data:`INFLOW_FEATURES` (running, queue, count);
    ``pressure``, ``raw_pressure`` and ``outgoing_queue`` are held: a feeder's pressure
    subtracts the queue of this very approach (its downstream road), so it moves against
    this approach's inflow, and the outgoing queue is the road after ``i``, which the
    upstream does not feed. With no feature names (a direct call without ``features``,
    outside an env that names them) every feature is corrected.

    Args:
        upstream: Which channels feed each approach, bool (N, 4, N, 12), as
            ``TrafficSignalEnv.upstream_channels``. None: the parent env's, read at every
            reset; without one (no env, a batched env, an env without the property) the
            transform holds last values exactly as :class:`LastValueHold`, and its repr says so.
        features: Names of the F features; None: the env's, read at reset.

    Examples:
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> from mdrc_rl.testing import MockSignalEnv
        >>> from mdrc_rl.transforms import SensorFailureAttack
        >>> env = TransformedEnv(MockSignalEnv(n_agents=3), Compose(SensorFailureAttack(("E",)), UpstreamInterpolation()))
        >>> td = env.rollout(5)
        >>> env.transform[1]
        UpstreamInterpolation(upstream: 4 of 12 approaches fed, corrected features: running)
        >>> bool((td["agents", "observation"][..., 1] >= 0).all())
        True
        >>> UpstreamInterpolation()
        UpstreamInterpolation(upstream=None: holds last values as LastValueHold)
    """

    def __init__(self, upstream: torch.Tensor | None = None, features: Sequence[str] | None = None) -> None:
        super().__init__()
        self._given = None if upstream is None else _check_upstream(upstream)
        self._given_features = None if features is None else tuple(features)
        self.upstream, self.features = self._given, self._given_features
        self._feeders = _feeder_index(self.upstream)
        self._exists: torch.Tensor | None = None

    def _reset(self, tensordict, tensordict_reset):
        env = self.container
        while isinstance(env, TransformedEnv):
            env = env.base_env
        if self._given is None:
            # A property of the env's class: a batched env would forward the lookup to its workers.
            has = env is not None and isinstance(getattr(type(env), "upstream_channels", None), property)
            self.upstream = _check_upstream(env.upstream_channels) if has else None
            self._feeders = _feeder_index(self.upstream)
        if self._given_features is None:
            self.features = env_features(env)
        return super()._reset(tensordict, tensordict_reset)

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        valid = td.get(keys.VALID, None)
        self._exists = None if valid is None else valid.bool()
        try:
            return super().recover(td, update)
        finally:
            self._exists = None

    def step(self, received, trusted, state):
        trusted = trusted.expand_as(received)
        n = received.shape[-3]
        if self.upstream is not None and self.upstream.shape[0] != n:
            raise ValueError(
                f"UpstreamInterpolation's upstream relation is for {self.upstream.shape[0]} intersections, "
                f"got an observation of {n}: {tuple(received.shape)}"
            )
        index, present = (x.to(received.device) for x in (self._feeders or _no_feeders(n)))
        k = index.shape[-1]
        # Each channel's feeders (those of its approach), (..., N, 12, K, F): readings and trust now.
        flat = received.flatten(-3, -2)
        now = flat.index_select(-2, index.flatten()).unflatten(-2, (n, 4, k)).repeat_interleave(3, dim=-3)
        now_ok = trusted.flatten(-3, -2).index_select(-2, index.flatten()).unflatten(-2, (n, 4, k))
        now_ok = (now_ok & present.unsqueeze(-1)).repeat_interleave(3, dim=-3)
        if state is None:
            held, ref, ref_ok = torch.zeros_like(received), torch.zeros_like(now), torch.zeros_like(now_ok)
        else:
            held, ref, ref_ok = (state[name].expand_as(like) for name, like in
                                 (("last", received), ("ref", now), ("ref_ok", now_ok)))  # fmt: skip
        usable = ref_ok & now_ok
        delta = torch.where(usable, now - ref, torch.zeros_like(now)).sum(-2)
        estimate = held + self._shares(held) * delta
        estimate = torch.where(held >= 0, estimate.clamp(min=0), estimate)
        corrected = usable.any(-2) & self._corrected(received)
        recovered = torch.where(trusted, received, torch.where(corrected, estimate, held))
        at = trusted.unsqueeze(-2)  # a trusted channel's reference: its feeders now
        new_state = {
            "last": torch.where(trusted, received, held),
            "ref": torch.where(at, now, ref),
            "ref_ok": torch.where(at, now_ok, ref_ok),
        }
        return recovered, new_state

    def _shares(self, held: torch.Tensor) -> torch.Tensor:
        """Each channel's share of its approach's change, (..., N, 12, F), from the held values."""
        weight = held.abs().unflatten(-2, (4, 3))
        total = weight.sum(-2, keepdim=True)
        exists = torch.ones(held.shape[-3:-1], device=held.device) if self._exists is None else self._exists.float()
        exists = exists.to(held.device).unflatten(-1, (4, 3)).unsqueeze(-1)  # (..., N, 4, 3, 1)
        equal = exists / exists.sum(-2, keepdim=True).clamp(min=1)
        share = torch.where(total > 0, weight / total.clamp(min=1e-12), equal.expand_as(weight))
        return share.flatten(-3, -2)

    def _corrected(self, received: torch.Tensor) -> torch.Tensor:
        """bool (F,): the features the upstream change applies to."""
        f = received.shape[-1]
        if self.features is None or len(self.features) != f:
            return torch.ones(f, dtype=torch.bool, device=received.device)
        return torch.tensor([name in INFLOW_FEATURES for name in self.features], device=received.device)

    def __repr__(self) -> str:
        if self.upstream is None:
            return "UpstreamInterpolation(upstream=None: holds last values as LastValueHold)"
        fed = self.upstream.any(-1).any(-1)
        names = "all" if self.features is None else ", ".join(f for f in self.features if f in INFLOW_FEATURES) or "none"
        return f"UpstreamInterpolation(upstream: {int(fed.sum())} of {fed.numel()} approaches fed, corrected features: {names})"


def _check_upstream(upstream) -> torch.Tensor:
    """The upstream relation as a bool (N, 4, N, 12) tensor on the CPU."""
    relation = torch.as_tensor(upstream).detach().cpu()
    shape = tuple(relation.shape)
    if relation.ndim != 4 or shape[1] != 4 or shape[3] != N_CHANNELS or shape[0] != shape[2]:
        raise ValueError(f"upstream must have shape (N, 4, N, {N_CHANNELS}) as env.upstream_channels, got {shape}")
    return relation.bool()


def _feeder_index(upstream: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Per approach, its feeders as flat channel indices ``12 * j + d``, (N, 4, K), and which are real.

    K is the most feeders of any approach; shorter lists are padded (index 0, not present).
    """
    if upstream is None:
        return None
    n = upstream.shape[0]
    lists = [row.flatten().nonzero().flatten() for row in upstream.reshape(n * 4, -1)]
    k = max((len(x) for x in lists), default=0)
    index, present = torch.zeros(n * 4, k, dtype=torch.long), torch.zeros(n * 4, k, dtype=torch.bool)
    for row, found in enumerate(lists):
        index[row, : len(found)], present[row, : len(found)] = found, True
    return index.reshape(n, 4, k), present.reshape(n, 4, k)


def _no_feeders(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """No approach has a feeder: the estimator is the held value."""
    return torch.zeros(n, 4, 0, dtype=torch.long), torch.zeros(n, 4, 0, dtype=torch.bool)
