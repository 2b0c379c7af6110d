"""Sensor failures: failed channels read 0 and are marked in the sensor-health mask.

Three settings of the paper:

- :class:`SensorFailureAttack` — directional sensors fail. A directional sensor covers the
  three channels of one approach: ``("W",)`` is the 25% mask, ``("W", "E")`` the 50% one.
  Where a named approach does not exist (a T-junction), a present one fails in its place
  (:func:`substitute_approaches`), so the share failed stays near 25% / 50% of the
  channels that exist.
- :class:`IntersectionFailureAttack` — every sensor of a random subset of intersections
  fails ("kriging missing", 12.5% in the paper).
- :class:`RandomChannelFailureAttack` — channels drop out independently ("random missing").

Each writes the true failures to ``("agents", "sensor_failed")`` and the health mask the
defense reads to ``("agents", "sensor_mask")`` (True = trusted), as a perfect monitor would
report it; put a :class:`~mdrc_rl.transforms.attacks.FaultDetector` after them for an
imperfect one. Channels that do not exist are never marked failed (there is no sensor).
Failures compose: a second failure attack adds its channels to the first one's.

Examples:
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> from torchrl.envs import TransformedEnv
    >>> env = TransformedEnv(MockSignalEnv(n_agents=2), SensorFailureAttack(("W", "E")))
    >>> td = env.reset()
    >>> td["agents", "sensor_mask"][1].int().tolist()
    [0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1]
    >>> float(td["agents", "observation"][1, :6].abs().sum())
    0.0
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite

from mdrc_rl import keys
from mdrc_rl.configs.groups import RESAMPLES as RESAMPLE
from mdrc_rl.configs.groups import (
    IntersectionFailureConfig,
    RandomMissingConfig,
    SensorFailureConfig,
)
from mdrc_rl.layout import APPROACHES, N_CHANNELS, TURNS
from mdrc_rl.transforms.attacks.base import ObservationAttack
from mdrc_rl.transforms.attacks.registry import register_attack
from mdrc_rl.transforms.state_transform import fits


def check_rate(rate) -> float:
    """A failure rate in [0, 1]."""
    rate = float(rate)
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"failure rate must be in [0, 1], got {rate}")
    return rate


def failure_count(rate: float, n: int) -> int:
    """How many of ``n`` items fail at ``rate``: rounded half up, at least 1 if rate > 0.

    Examples:
        >>> failure_count(0.125, 12), failure_count(0.125, 16), failure_count(0.0, 12)
        (2, 2, 0)
    """
    if rate <= 0:
        return 0
    return min(n, max(1, int(rate * n + 0.5)))


class _FailureAttack(ObservationAttack):
    reads = (*ObservationAttack.reads, keys.SENSOR_FAILED, keys.SENSOR_MASK)
    writes = (*ObservationAttack.writes, keys.SENSOR_FAILED, keys.SENSOR_MASK)

    def failed_channels(self, observation: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:  # pragma: no cover
        """bool (…, N, 12): channels whose sensor fails in this observation (``valid``: which exist)."""
        raise NotImplementedError

    def corrupt(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get(keys.OBSERVATION)
        valid = td.get(keys.VALID, None)
        failed = self.failed_channels(observation, valid)
        if valid is not None:
            failed = failed & valid.bool()
        previous = td.get(keys.SENSOR_FAILED, None)
        if previous is not None:
            failed = failed | previous.bool()
        mask = td.get(keys.SENSOR_MASK, None)
        trusted = ~failed if mask is None else mask.bool() & ~failed
        td.set(keys.OBSERVATION, observation.masked_fill(failed.unsqueeze(-1), 0.0))
        td.set(keys.SENSOR_FAILED, failed)
        td.set(keys.SENSOR_MASK, trusted)
        return td

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec = super().transform_observation_spec(observation_spec)
        shape = observation_spec[keys.OBSERVATION].shape[:-1]
        for key in (keys.SENSOR_FAILED, keys.SENSOR_MASK):
            observation_spec[key] = Binary(n=N_CHANNELS, shape=shape, dtype=torch.bool)
        return observation_spec


def substitute_approaches(directions: Sequence[str], counts: Sequence[int]) -> tuple[str, ...]:
    """The approaches whose sensor fails at one intersection, given how many channels each has.

    The rule: every named approach that exists fails (so on a junction with all four
    approaches exactly the named ones fail). For each named approach that is absent, in
    the order named, the next present approach that has not failed yet, going round
    W → E → N → S → W from the absent one, fails in its place, if that brings the failed
    share of the existing channels at least as close to the nominal share,
    ``len(directions) / 4``, as it was without it.

    Args:
        directions: The named approaches, e.g. ``("W", "E")``.
        counts: Existing channels per approach, in the order W, E, N, S.

    Examples:
        >>> substitute_approaches(("W",), (0, 2, 2, 2))          # T-junction: E for W, 2 of 6
        ('E',)
        >>> substitute_approaches(("W", "E"), (0, 2, 2, 2))      # N for W: 4 of 6
        ('E', 'N')
        >>> substitute_approaches(("W", "E"), (0, 0, 3, 3))      # N for W, not S for E: 3 of 6
        ('N',)
        >>> substitute_approaches(("W", "E"), (3, 3, 3, 3))      # a full junction: as named
        ('W', 'E')
    """
    count = dict(zip(APPROACHES, counts, strict=True))
    total = sum(counts)
    target = len(directions) / len(APPROACHES) * total
    failed = [d for d in directions if count[d] > 0]
    for d in directions:
        if count[d] > 0:
            continue
        start = APPROACHES.index(d)
        ring = [APPROACHES[(start + k) % len(APPROACHES)] for k in range(1, len(APPROACHES))]
        candidates = [a for a in ring if count[a] > 0 and a not in failed]
        if not candidates:
            break
        before = sum(count[a] for a in failed)
        if abs(before + count[candidates[0]] - target) <= abs(before - target):
            failed.append(candidates[0])
    return tuple(failed)



def _failure_label(cfg) -> str:
    if cfg["name"] == "sensor_failure":
        return "sensor_failure_" + "".join(cfg.get("directions", ("W",)))
    return f"{cfg['name']}_{float(cfg.get('rate', 0.125)):g}"


@register_attack("sensor_failure", SensorFailureConfig, seeded=False, label=_failure_label)
class SensorFailureAttack(_FailureAttack):
    """The directional sensors of the named approaches fail at every intersection.

    Where a named approach is absent at an intersection, a present one fails instead, by
    the fixed rule of :func:`substitute_approaches`, so "25%" and "50%" stay near that
    share of the channels that exist; where all named approaches exist (every full
    four-arm junction) exactly the named ones fail. The rule is tabulated once over the
    256 possible per-approach channel counts, so a call is a table look-up. Without a
    ``("agents", "valid")`` entry, every channel is taken to exist.

    Args:
        directions: Approaches whose sensor fails, from ``("W", "E", "N", "S")``.
        substitute: Whether a present approach fails in place of an absent named one
            (``False``: only the named approaches fail, where they exist).

    Examples:
        >>> from mdrc_rl.testing import MockSignalEnv
        >>> td = SensorFailureAttack(("W",))(MockSignalEnv(n_agents=2).reset())
        >>> td["agents", "sensor_failed"].int().tolist()   # agent 0 has no W: E fails there
        [[0, 0, 0, 1, 1, 1, 0, 0, 0, 0, 0, 0], [1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0]]
    """

    def __init__(self, directions: Sequence[str] = ("W",), *, substitute: bool = True) -> None:
        super().__init__(seed=0)
        if isinstance(directions, str):
            directions = (directions,)
        unknown = [d for d in directions if d not in APPROACHES]
        if unknown or not directions:
            raise ValueError(f"directions must be a non-empty subset of {APPROACHES}, got {tuple(directions)}")
        self.directions = tuple(dict.fromkeys(directions))
        self.substitute = bool(substitute)
        channels = torch.zeros(N_CHANNELS, dtype=torch.bool)
        for d in self.directions:
            a = APPROACHES.index(d)
            channels[3 * a : 3 * a + 3] = True
        self.register_buffer("channels", channels)
        # Row i: the failed approaches when approach a has (i // 4**a) % 4 channels.
        levels = len(TURNS) + 1
        table = torch.zeros(levels ** len(APPROACHES), len(APPROACHES), dtype=torch.bool)
        for counts in itertools.product(range(levels), repeat=len(APPROACHES)):
            row = sum(c * levels**a for a, c in enumerate(counts))
            named = [d for d in self.directions if counts[APPROACHES.index(d)] > 0]
            for d in substitute_approaches(self.directions, counts) if self.substitute else named:
                table[row, APPROACHES.index(d)] = True
        self.register_buffer("approach_table", table, persistent=False)
        self.register_buffer("level_weights", levels ** torch.arange(len(APPROACHES)), persistent=False)

    def failed_channels(self, observation: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        if valid is None:
            return self.channels.to(observation.device).expand(observation.shape[:-1])
        counts = valid.to(torch.long).unflatten(-1, (len(APPROACHES), len(TURNS))).sum(-1)
        rows = (counts * self.level_weights.to(counts.device)).sum(-1)
        approaches = self.approach_table.to(counts.device)[rows]
        return approaches.repeat_interleave(len(TURNS), dim=-1).expand(observation.shape[:-1])

    def __repr__(self) -> str:
        extra = "" if self.substitute else ", substitute=False"
        return f"SensorFailureAttack(directions={self.directions}{extra})"


@register_attack("intersection_failure", IntersectionFailureConfig, label=_failure_label)
class IntersectionFailureAttack(_FailureAttack):
    """All sensors of ``round(rate * N)`` random intersections fail (at least one if rate > 0).

    Args:
        rate: Share of intersections that fail.
        resample: ``"episode"`` (the same intersections fail until the next reset, the
            kriging setting; per sub-env in a batched env, and a direct call uses the
            current episode's subset, or a fresh draw outside one) or ``"step"`` (a new
            subset every decision).
        seed: Seed of the draw.
        generator: A ``torch.Generator`` instead of a seed.
    """

    def __init__(self, rate: float = 0.125, resample: str = "episode", seed=None, generator=None):
        super().__init__(seed=seed, generator=generator)
        self.rate = check_rate(rate)
        if resample not in RESAMPLE:
            raise ValueError(f"resample must be one of {RESAMPLE}, got {resample!r}")
        self.resample = resample

    def _draw_agents(self, batch: torch.Size, n: int) -> torch.Tensor:
        k = failure_count(self.rate, n)
        scores = torch.rand((*batch, n), generator=self.generator)
        chosen = torch.zeros((*batch, n), dtype=torch.bool)
        if k:
            chosen.scatter_(-1, scores.topk(k, dim=-1).indices, True)
        return chosen

    def _episode_agents(self, observation: torch.Tensor) -> torch.Tensor | None:
        """The episode's failed intersections, broadcast to ``observation`` (None: none yet)."""
        if self.resample != "episode" or self._episode is None:
            return None
        agents, lead = self._episode["agents"], observation.shape[:-2]
        return agents.expand(lead) if fits(agents.shape, lead) else None

    def advance(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get(keys.OBSERVATION)
        if self.resample == "episode" and self._episode_agents(observation) is None:
            # A new episode (or a new layout): draw its failed intersections once.
            self._episode = {"agents": self._draw_agents(observation.shape[:-3], observation.shape[-3])}
        return self.transform_state(td)

    def failed_channels(self, observation: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        agents = self._episode_agents(observation)
        if agents is None:  # step mode, or a direct call outside an episode: a fresh draw
            agents = self._draw_agents(observation.shape[:-3], observation.shape[-3])
        agents = agents.to(observation.device)
        return agents.unsqueeze(-1).expand(observation.shape[:-1])

    def __repr__(self) -> str:
        return f"IntersectionFailureAttack(rate={self.rate}, resample={self.resample!r})"


@register_attack("random_missing", RandomMissingConfig, label=_failure_label)
class RandomChannelFailureAttack(_FailureAttack):
    """Every existing channel fails independently with probability ``rate`` at each decision.

    Args:
        rate: Failure probability per channel.
        seed: Seed of the draw.
        generator: A ``torch.Generator`` instead of a seed.
    """

    def __init__(self, rate: float = 0.125, seed=None, generator=None):
        super().__init__(seed=seed, generator=generator)
        self.rate = check_rate(rate)

    def failed_channels(self, observation: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        return self.draw("uniform", observation.shape[:-1], observation) < self.rate

    def __repr__(self) -> str:
        return f"RandomChannelFailureAttack(rate={self.rate})"
