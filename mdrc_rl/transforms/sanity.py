"""``SensorSanityCheck``: physically impossible readings become failed sensors.

It sits in front of the recovery and checks every existing channel (``("agents",
"valid")``) of ``("agents", "observation")``. A channel is flagged when a feature reads

- ``nan``, ``+inf`` or ``-inf``;
- ``negative``: below 0 in a feature that counts vehicles
  (:data:`~mdrc_rl.diffusion.recovery.COUNT_FEATURES`; pressure may be negative);
- ``over_capacity``: outside what the channel's lanes can hold
  (:mod:`mdrc_rl.transforms.capacity`: ``floor(length / 5 m) + 1`` vehicles per lane);
- ``absurd``: beyond what no lane could hold and no noise of the defended budget could
  produce (:func:`absurd_bounds`): above ``ABSURD_FACTOR`` x the channel's high bound plus
  ``ABSURD_MARGIN``, or below ``ABSURD_FACTOR`` x its low bound minus ``ABSURD_MARGIN``
  (a count below ``-ABSURD_MARGIN``); without capacity bounds, a count below
  ``-ABSURD_MARGIN`` or any reading beyond ``ABSURD_MAGNITUDE`` in size.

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
only the finite, negative and bound-free absurd checks apply, unless ``bounds`` are given.
Which features count vehicles comes from ``features``, or from the env's feature names at
reset; with neither, only the finite check and the absurd magnitude apply. ``checks`` limits
the physical checks (negative, over capacity, absurd); non-finite readings are always flagged.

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
from mdrc_rl.configs.groups import SANITY_CHECKS as CHECKS
from mdrc_rl.diffusion.recovery import COUNT_FEATURES
from mdrc_rl.layout import N_CHANNELS
from mdrc_rl.transforms.capacity import MIN_SPACING_M, env_bounds
from mdrc_rl.transforms.state_transform import StateTransform, env_features

#: The kinds of impossible reading, as counted in ``flag_counts``.
KINDS = ("nan", "+inf", "-inf", "negative", "over_capacity", "absurd")
#: Slack on the capacity bounds (vehicles) for the float rounding of shared-lane shares.
TOLERANCE = 1e-3
#: ``absurd``: a reading beyond this many times the capacity bounds (a factor 2 also covers a
#: city whose queues pack twice as densely as the 5 m spacing, motorcycles at 2.5 m) ...
ABSURD_FACTOR = 2.0
#: ... and beyond them by this many sensor units: 10 x the largest noise budget of
#: docs/results/attacks.md (Gaussian std, uniform half-width, MAD / MinQ l-inf radius 4.0).
#: An l-inf attack of budget 4 moves a reading by at most 4; Gaussian noise of std 4 reaches
#: 40 with probability ~1e-23 per reading. Measured on the recordings of the bundled cities
#: under every noise attack of attacks.md (docs/reliability/readings.md): the largest
#: noisy reading stays 21.4 units inside this bound at least.
ABSURD_MARGIN = 40.0
#: Without capacity bounds (a replayed recording, a direct call): a reading larger than this
#: in size is absurd (a movement's lanes would be 50 km long at 5 m a vehicle).
ABSURD_MAGNITUDE = 1e4


class SensorSanityCheck(StateTransform):
    """Flags non-finite, negative-count, over-capacity and absurd readings as failed sensors.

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
        counts = None
        if self.features is not None and len(self.features) == obs.shape[-1]:
            counts = torch.tensor([f in COUNT_FEATURES for f in self.features], device=obs.device)
        bounds = None
        if self.bounds is not None and _broadcasts(self.bounds[0].shape, obs.shape):
            bounds = tuple(b.to(obs.device) for b in self.bounds)
        negative = torch.zeros_like(finite)
        if "negative" in self.checks and counts is not None:
            negative = finite & counts & (obs < 0)
        out["negative"] = negative
        over = torch.zeros_like(finite)
        if "over_capacity" in self.checks and bounds is not None:
            low, high = bounds
            over = finite & ~negative & ((obs < low - TOLERANCE) | (obs > high + TOLERANCE))
        out["over_capacity"] = over
        out["absurd"] = finite & absurd_readings(obs, counts, bounds) if "absurd" in self.checks else torch.zeros_like(finite)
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


def absurd_readings(obs: torch.Tensor, counts: torch.Tensor | None = None,
                    bounds: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """bool like ``obs``: the readings no lane could hold and no defended noise could produce.

    Beyond :func:`absurd_bounds` of the capacity ``bounds`` (each broadcastable to ``obs``), a
    count (``counts``: bool (F,), which features count vehicles) below ``-ABSURD_MARGIN``, or
    any reading larger than ``ABSURD_MAGNITUDE`` in size. Non-finite readings are not absurd
    here (they are flagged as such).

    Examples:
        >>> obs = torch.tensor([[[1e9, 3.0], [-45.0, -45.0], [-3.0, 30.0]]])
        >>> absurd_readings(obs, torch.tensor([False, True])).int().tolist()
        [[[1, 0], [0, 1], [0, 0]]]
    """
    out = obs.abs() > ABSURD_MAGNITUDE
    if counts is not None:
        out |= counts.to(obs.device) & (obs < -ABSURD_MARGIN)
    if bounds is not None:
        low, high = absurd_bounds(*bounds)
        out |= (obs < low) | (obs > high)
    return out & obs.isfinite()


def absurd_bounds(low: torch.Tensor, high: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The capacity range ``[low, high]`` widened to what is absurd beyond (``ABSURD_FACTOR``, ``ABSURD_MARGIN``).

    Examples:
        >>> [b.tolist() for b in absurd_bounds(torch.tensor([-30.0, 0.0]), torch.tensor([10.0, 10.0]))]
        [[-100.0, -40.0], [60.0, 60.0]]
    """
    return ABSURD_FACTOR * low - ABSURD_MARGIN, ABSURD_FACTOR * high + ABSURD_MARGIN


def _broadcasts(bound: torch.Size, shape: torch.Size) -> bool:
    try:
        return torch.broadcast_shapes(bound, shape) == shape
    except RuntimeError:
        return False


class AbsurdReadingClamp(SensorSanityCheck):
    """With no sanity check in front of a controller: absurd readings clamped, and counted.

    What a run without a defense puts in front of its controller
    (:func:`mdrc_rl.runs.run_episode`): a reading :func:`absurd_readings` flags (1e9, a count
    of -1e9) is clamped to the range the channel's lanes allow (``[low, high]`` of
    :mod:`mdrc_rl.transforms.capacity`; 0 where that range is unknown), so the controller acts
    on the most the road could hold rather than on the absurd number. Every other reading,
    noise of any defended budget included, passes unchanged (under every attack of the result
    store it never fires, docs/reliability/readings.md). ``clamped`` counts the readings
    (elements) clamped inside an env until :meth:`reset_counts`; non-finite readings are left
    for the controller to refuse.

    Examples:
        >>> from mdrc_rl.testing import MockSignalEnv
        >>> from mdrc_rl.transforms.capacity import channel_bounds
        >>> td = MockSignalEnv(n_agents=1).reset()
        >>> td["agents", "observation"][0, 4] = torch.tensor([1e9, -1e9])
        >>> bounds = channel_bounds(("pressure", "running"), torch.full((1, 12), 20.0), torch.full((1, 12), 30.0))
        >>> AbsurdReadingClamp(("pressure", "running"), bounds=bounds)(td)["agents", "observation"][0, 4].tolist()
        [20.0, 0.0]
    """

    writes = (keys.OBSERVATION,)

    def __init__(self, features: Sequence[str] | None = None, bounds=None, min_spacing_m: float = MIN_SPACING_M) -> None:
        super().__init__(features, bounds=bounds, min_spacing_m=min_spacing_m, checks=("absurd",))

    def reset_counts(self) -> None:
        """Start counting clamped readings from zero."""
        super().reset_counts()
        self.clamped = 0

    def check(self, td: TensorDictBase, count: bool) -> TensorDictBase:
        obs = td.get(keys.OBSERVATION)
        absurd = self.flags(td)["absurd"]
        if not bool(absurd.any()):
            return td
        fixed = obs
        if self.bounds is not None and _broadcasts(self.bounds[0].shape, obs.shape):
            low, high = (b.to(obs.device).expand_as(obs) for b in self.bounds)
            fixed = torch.maximum(torch.minimum(obs, high), low)
        fixed = torch.where(fixed.isfinite() & (fixed.abs() <= ABSURD_MAGNITUDE), fixed, torch.zeros_like(fixed))
        td.set(keys.OBSERVATION, torch.where(absurd, fixed, obs))
        if count:
            self.clamped += int(absurd.sum())
        return td

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return observation_spec

    def __repr__(self) -> str:
        return f"AbsurdReadingClamp(min_spacing_m={self.min_spacing_m})"
