"""``SensorSanityCheck``: physically impossible readings become failed sensors.

It sits in front of the recovery and checks every existing channel (``("agents",
"valid")``) of ``("agents", "observation")``. A channel is flagged when a feature reads

- ``nan``, ``+inf`` or ``-inf``;
- ``negative``: below 0 in a feature that counts vehicles
  (:data:`~mdrc_rl.diffusion.recovery.COUNT_FEATURES`; pressure may be negative);
- ``over_capacity``: outside what the channel's lanes can hold
  (:mod:`mdrc_rl.transforms.capacity`: ``floor(length / 5 m) + 1`` vehicles per lane).

A flagged channel is a failed sensor: its ``("agents", "sensor_mask")`` entry becomes False
(ANDed with a mask already there, which is created all-True when absent) and all its
features read 0, as a failed sensor's do, so nothing non-finite reaches the recovery's
history or a controller. A non-finite value on a channel that does not exist reads 0 too
(there is no sensor to flag). Finite, plausible readings, the phase, ``valid`` and the
clock are never changed. What was delivered is kept under ``("agents",
"observation_delivered")`` (non-finite values at 0), so the fidelity of the received
readings is measured before the check.

Bounds. Inside a :class:`~mdrc_rl.envs.TrafficSignalEnv` the capacity bounds are found at
reset from the env's lanes; elsewhere (a direct call, the mock env, a replayed recording)
only the finite and negative checks apply, unless ``bounds`` are given. Which features
count vehicles comes from ``features``, or from the env's feature names at reset; with
neither, only the finite check applies. ``checks`` limits the physical checks (negative,
over capacity); non-finite readings are always flagged.

Counts. Inside an env every flagged channel is counted per kind in ``flag_counts``
(a channel showing two kinds counts in both; ``"channels"`` counts each flagged channel
once), until :meth:`SensorSanityCheck.reset_counts`. Direct calls (replay samples, an
attacker querying the defense) count nothing.

Examples:
    >>> import torch
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> td = MockSignalEnv(n_agents=2).reset()
    >>> td["agents", "observation"][1, 4, 1] = float("nan")
    >>> out = SensorSanityCheck(features=("pressure", "running"))(td)
    >>> out["agents", "sensor_mask"][1].int().tolist()
    [1, 1, 1, 1, 0, 1, 1, 1, 1, 1, 1, 1]
    >>> out["agents", "observation"][1, 4].tolist()
    [0.0, 0.0]
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite
from torchrl.envs import TransformedEnv

from mdrc_rl import keys
from mdrc_rl.diffusion.recovery import COUNT_FEATURES
from mdrc_rl.layout import N_CHANNELS
from mdrc_rl.transforms.capacity import MIN_SPACING_M, env_bounds
from mdrc_rl.transforms.state_transform import StateTransform, env_features

#: The kinds of impossible reading, as counted in ``flag_counts``.
KINDS = ("nan", "+inf", "-inf", "negative", "over_capacity")
#: The checks that can be switched off; non-finite readings are always flagged.
CHECKS = ("negative", "over_capacity")
#: Slack on the capacity bounds (vehicles) for the float rounding of shared-lane shares.
TOLERANCE = 1e-3


class SensorSanityCheck(StateTransform):
    """Flags non-finite, negative-count and over-capacity readings as failed sensors.

    Args:
        features: Names of the F features (which ones count vehicles); None: the env's,
            read at reset.
        bounds: (low, high) per channel and feature, broadcastable to (N, 12, F); None:
            from the env's lanes at reset where it is a ``TrafficSignalEnv``, else none.
        min_spacing_m: Road length a queued vehicle takes at least (m), for the env's bounds.
        checks: Which of :data:`CHECKS` apply besides the finite check (all by default).
    """

    reads = (keys.OBSERVATION, keys.VALID, keys.SENSOR_MASK)
    writes = (keys.OBSERVATION, keys.SENSOR_MASK, keys.OBSERVATION_DELIVERED)

    def __init__(
        self,
        features: Sequence[str] | None = None,
        bounds: tuple[torch.Tensor, torch.Tensor] | None = None,
        min_spacing_m: float = MIN_SPACING_M,
        checks: Sequence[str] = CHECKS,
    ) -> None:
        super().__init__()
        if not float(min_spacing_m) > 0:
            raise ValueError(f"min_spacing_m must be > 0, got {min_spacing_m}")
        unknown = sorted(set(checks) - set(CHECKS))
        if isinstance(checks, str) or unknown:
            raise ValueError(f"checks must be some of {CHECKS} (non-finite readings are always flagged), got {checks!r}")
        self.checks = tuple(c for c in CHECKS if c in checks)
        self.features = None if features is None else tuple(features)
        self.min_spacing_m = float(min_spacing_m)
        self._given = None if bounds is None else tuple(torch.as_tensor(b, dtype=torch.float32) for b in bounds)
        self.bounds = self._given
        self._bounds_of = None  # weak reference to the env the bounds were read from
        self.reset_counts()

    def reset_counts(self) -> None:
        """Start counting flagged channels from zero."""
        self.flag_counts = dict.fromkeys((*KINDS, "channels"), 0)

    # ------------------------------------------------------------------ bounds from the env
    def _reset(self, tensordict, tensordict_reset):
        env = self.container
        while isinstance(env, TransformedEnv):
            env = env.base_env
        if self.features is None and env is not None:
            self.features = env_features(env)
        known = self._bounds_of is not None and self._bounds_of() is env
        if self._given is None and env is not None and not known and self.features is not None:
            self.bounds, self._bounds_of = env_bounds(env, self.features, self.min_spacing_m), weakref.ref(env)
        return super()._reset(tensordict, tensordict_reset)

    # ------------------------------------------------------------------ the check
    def flags(self, td: TensorDictBase) -> dict[str, torch.Tensor]:
        """bool (…, N, 12, F) per kind: where a reading of an existing channel is of that kind."""
        obs = td.get(keys.OBSERVATION)
        valid = td.get(keys.VALID, None)
        exists = torch.ones_like(obs, dtype=torch.bool) if valid is None else valid.bool().unsqueeze(-1).expand_as(obs)
        out = {"nan": obs.isnan() & exists, "+inf": obs.isposinf() & exists, "-inf": obs.isneginf() & exists}
        finite = obs.isfinite() & exists
        negative = torch.zeros_like(finite)
        if "negative" in self.checks and self.features is not None and len(self.features) == obs.shape[-1]:
            counts = torch.tensor([f in COUNT_FEATURES for f in self.features], device=obs.device)
            negative = finite & counts & (obs < 0)
        out["negative"] = negative
        over = torch.zeros_like(finite)
        if "over_capacity" in self.checks and self.bounds is not None and _broadcasts(self.bounds[0].shape, obs.shape):
            low, high = (b.to(obs.device) for b in self.bounds)
            over = finite & ~negative & ((obs < low - TOLERANCE) | (obs > high + TOLERANCE))
        out["over_capacity"] = over
        return out

    def check(self, td: TensorDictBase, count: bool) -> TensorDictBase:
        """Flag, zero and (``count``) count the impossible readings of ``td``."""
        obs = td.get(keys.OBSERVATION)
        if not bool(obs.isfinite().all()):
            delivered = torch.where(obs.isfinite(), obs, torch.zeros_like(obs))
        else:
            delivered = obs
        flags = self.flags(td)
        channel = {kind: flag.any(-1) for kind, flag in flags.items()}  # (…, N, 12)
        flagged = torch.stack(list(channel.values())).any(0)
        mask = td.get(keys.SENSOR_MASK, None)
        trusted = ~flagged if mask is None else mask.bool() & ~flagged
        checked = delivered  # a non-finite value where no channel exists reads 0 too
        if bool(flagged.any()):
            checked = delivered.masked_fill(flagged.unsqueeze(-1), 0.0)
            if count:
                for kind, where in channel.items():
                    self.flag_counts[kind] += int(where.sum())
                self.flag_counts["channels"] += int(flagged.sum())
        td.set(keys.OBSERVATION_DELIVERED, delivered)
        td.set(keys.OBSERVATION, checked)
        td.set(keys.SENSOR_MASK, trusted)
        return td

    def transform_state(self, td: TensorDictBase) -> TensorDictBase:
        return self.check(td, count=False)

    def advance(self, td: TensorDictBase) -> TensorDictBase:
        return self.check(td, count=True)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[keys.OBSERVATION_DELIVERED] = observation_spec[keys.OBSERVATION].clone()
        if keys.SENSOR_MASK not in observation_spec.keys(True, True):
            shape = observation_spec[keys.OBSERVATION].shape[:-1]
            observation_spec[keys.SENSOR_MASK] = Binary(n=N_CHANNELS, shape=shape, dtype=torch.bool)
        return observation_spec

    def __repr__(self) -> str:
        checks = "" if self.checks == CHECKS else f", checks={self.checks}"
        return f"SensorSanityCheck(min_spacing_m={self.min_spacing_m}{checks})"


def _broadcasts(bound: torch.Size, shape: torch.Size) -> bool:
    try:
        return torch.broadcast_shapes(bound, shape) == shape
    except RuntimeError:
        return False
