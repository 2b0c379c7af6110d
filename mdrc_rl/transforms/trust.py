"""What a recovery trusts: checks that write the sensor mask, and the trust box that bounds the result.

Each hardening idea of MDRC (``docs/hardening.md``) is one transform of the chain
:class:`~mdrc_rl.transforms.MDRCDefense` builds, between the history
(:class:`~mdrc_rl.transforms.history.RecoveryHistory`) and its recorder:

- :class:`StuckZeroCheck`: a trusted channel whose every feature reads exactly 0 while its
  last recovered state was busy is a failure the detector missed: untrusted (inpainted) and
  not held to its reading.
- :class:`ConsistencyCheck`: a trusted channel far from the model's forecast (RePaint of every
  channel from the recovered history and the phase) is untrusted; ``inconsistent`` says
  whether the box still holds it to its reading (``boxed``) or not (``dropped``).
- :class:`TrustBox`, after the recovery: every channel held to its reading is recovered to
  within ``radius`` of it (per element): a projection.

The checks write ``("agents", "sensor_mask")`` (what the recovery inpaints) and
``("agents", "held_to_reading")`` (the box's centres; without it the box holds every trusted
channel that exists). Counts of what each did inside an env are its ``stats``. A check that
samples (the consistency forecast) draws from the recovery's generator, in the order the
chain runs, and answers an attacker's queries with gradients like the recovery
(:func:`~mdrc_rl.transforms.attacks.differentiable_defense` finds it).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from mdrc_rl import keys
    >>> history = torch.full((1, 4, 12, 2), 3.0)
    >>> td = TensorDict({keys.OBSERVATION: torch.zeros(1, 12, 2), keys.RECOVERY_HISTORY: history}, [])
    >>> StuckZeroCheck(2.0)(td)[keys.SENSOR_MASK][0, :3].tolist()
    [False, False, False]
    >>> box = TrustBox(1.0)
    >>> td = TensorDict({keys.OBSERVATION: torch.full((1, 12, 2), 5.0), keys.OBSERVATION_RECEIVED: torch.zeros(1, 12, 2)}, [])
    >>> box(td)[keys.OBSERVATION].max().item()
    1.0
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite

from mdrc_rl import keys
from mdrc_rl.configs.groups import INCONSISTENT
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.diffusion.straight_through import clamp
from mdrc_rl.layout import N_CHANNELS
from mdrc_rl.transforms.state_transform import StatefulStateTransform, sensed, valid_of


def _threshold(name: str, value, strict: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (float(value) > 0 if strict else float(value) >= 0):
        raise ValueError(f"{name} must be a number {'>' if strict else '>='} 0 (sensor units), got {value!r}")
    return float(value)


def _held(td: TensorDictBase, trusted: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    held = td.get(keys.HELD_TO_READING, None)
    return trusted & valid if held is None else held.bool()


def mask_spec(observation_spec: Composite, *names) -> Composite:
    """``names`` (bool per channel, the observation's shape less its features) added to the spec where missing."""
    shape = observation_spec[keys.OBSERVATION].shape[:-1]
    for name in names:
        if name not in observation_spec.keys(True, True):
            observation_spec[name] = Binary(n=N_CHANNELS, shape=shape, dtype=torch.bool)
    return observation_spec


def _needs_history(td: TensorDictBase, who: str) -> torch.Tensor:
    history = td.get(keys.RECOVERY_HISTORY, None)
    if history is None:
        raise KeyError(f"{who} needs {keys.RECOVERY_HISTORY}: put a RecoveryHistory in front (MDRCDefense builds the chain)")
    return history


class StuckZeroCheck(StatefulStateTransform):
    """A trusted channel gone exactly to 0 from a busy state (at least ``threshold``, largest feature): a missed failure.

    Args:
        threshold: Sensor units (> 0).
    """

    reads = (keys.OBSERVATION, keys.SENSOR_MASK, keys.VALID, keys.RECOVERY_HISTORY, keys.HELD_TO_READING)
    writes = (keys.SENSOR_MASK, keys.HELD_TO_READING)

    def __init__(self, threshold: float) -> None:
        super().__init__()
        self.threshold = _threshold("stuck_zero", threshold)
        self.stats = {"stuck_zero": 0}

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        received, trusted = sensed(td)
        valid = valid_of(td, trusted)
        last = _needs_history(td, "StuckZeroCheck")[..., -1, :, :]
        stuck = trusted & valid & (received == 0).all(-1) & (last.abs().amax(-1) >= self.threshold)
        if update:
            self.stats["stuck_zero"] += int(stuck.sum())
        if td.get(keys.HELD_TO_READING, None) is not None:
            td.set(keys.HELD_TO_READING, td.get(keys.HELD_TO_READING).bool() & ~stuck)
        return td.set(keys.SENSOR_MASK, trusted & ~stuck)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return mask_spec(observation_spec, keys.SENSOR_MASK)

    def __repr__(self) -> str:
        return f"StuckZeroCheck(threshold={self.threshold})"


class ConsistencyCheck(StatefulStateTransform):
    """A trusted channel whose reading is more than ``threshold`` (largest feature) from the model's forecast is untrusted.

    The forecast is RePaint of every channel from the history and the phase, with the
    recovery's RePaint settings, sampler and generator.

    Args:
        model: The recovery model.
        threshold: Sensor units (> 0).
        generator: The recovery's generator (the draws continue its stream).
        repaint_steps, resamples, repaint_eta, sampler: The recovery's RePaint settings.
        inconsistent: ``boxed`` (the trust box still holds a flagged channel to its reading)
            or ``dropped`` (it does not: a failed sensor's).
        share: An intersection where at least this share of its existing channels is flagged
            is taken as failed as a whole: all of it untrusted and dropped. 0: off.
    """

    reads = (keys.OBSERVATION, keys.SENSOR_MASK, keys.VALID, keys.PHASE, keys.RECOVERY_HISTORY, keys.HELD_TO_READING)
    writes = (keys.SENSOR_MASK, keys.HELD_TO_READING)

    def __init__(self, model: DiffusionRecovery, threshold: float, generator: torch.Generator | None, *,
                 repaint_steps: int = 10, resamples: int = 2, repaint_eta: float = 1.0, sampler: str = "ddim",
                 inconsistent: str = "boxed", share: float = 0.0) -> None:  # fmt: skip
        super().__init__()
        if not isinstance(model, DiffusionRecovery):
            raise TypeError(f"model must be a DiffusionRecovery, got {type(model).__name__}")
        if inconsistent not in INCONSISTENT:
            raise ValueError(f"inconsistent must be one of {INCONSISTENT}, got {inconsistent!r}")
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 <= share <= 1:
            raise ValueError(f"consistency_share must be a share in [0, 1] (0: off), got {share!r}")
        self.model, self.threshold = model, _threshold("consistency", threshold)
        self.generator = generator
        self.repaint_steps, self.resamples, self.repaint_eta, self.sampler = repaint_steps, resamples, repaint_eta, sampler
        self.inconsistent, self.share = inconsistent, float(share)
        self.stats = {"inconsistent": 0}
        #: As the recovery's: direct calls answer with gradients, drawing from ``query_generator``.
        self.differentiable = False
        self.query_generator: torch.Generator | None = None

    def required_features(self) -> tuple[str, ...]:
        return tuple(self.model.features)

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        received, trusted = sensed(td)
        valid = valid_of(td, trusted)
        history, phase = _needs_history(td, "ConsistencyCheck"), td.get(keys.PHASE)
        batch = received.shape[:-2]
        flat = lambda x: x.reshape(-1, *x.shape[len(batch) :])  # noqa: E731 - (..., N, *) -> (M, *)
        obs_f, trusted_f, valid_f = flat(received), flat(trusted), flat(valid)
        grad = self.differentiable and not update
        generator = self.query_generator if grad and self.query_generator is not None else self.generator
        forecast = self.model.inpaint(obs_f, torch.zeros_like(trusted_f), flat(history), flat(phase), valid_f, self.repaint_steps,
                                      self.resamples, self.repaint_eta, 1, generator, differentiable=grad, sampler=self.sampler)  # fmt: skip
        delivered = flat(_held(td, trusted, valid))
        far = delivered & ((obs_f - forecast).abs().amax(-1) > self.threshold)
        rejected = far if self.inconsistent == "dropped" else torch.zeros_like(far)
        if self.share > 0:  # most of an intersection disagrees: all of it is a failed sensor
            whole = (far.sum(-1) >= self.share * valid_f.sum(-1).clamp(min=1)).unsqueeze(-1) & delivered
            far, rejected = far | whole, rejected | whole
        if update:
            self.stats["inconsistent"] += int(far.sum())
        td.set(keys.HELD_TO_READING, (delivered & ~rejected).reshape(trusted.shape))
        return td.set(keys.SENSOR_MASK, (trusted_f & ~far).reshape(trusted.shape))

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return mask_spec(observation_spec, keys.SENSOR_MASK, keys.HELD_TO_READING)

    def __repr__(self) -> str:
        extra = "" if self.inconsistent == "boxed" else f", inconsistent={self.inconsistent!r}"
        extra += "" if not self.share else f", share={self.share}"
        return f"ConsistencyCheck(threshold={self.threshold}{extra})"


def trust_centre(td: TensorDictBase) -> torch.Tensor | None:
    """Where the trust box is centred: the phase test's centre where the recovery wrote one, else the reading."""
    centre = td.get(keys.TRUST_CENTRE, None)
    return td.get(keys.OBSERVATION_RECEIVED, None) if centre is None else centre


class TrustBox(StatefulStateTransform):
    """Projects the recovered observation into ``[reading - radius, reading + radius]`` on the held channels.

    The reading is ``("agents", "observation_received")`` (what the recovery received), or
    ``("agents", "trust_centre")`` where the recovery's phase test wrote one (the reading less a
    phase-aligned pattern it took out); the held channels are ``("agents", "held_to_reading")``,
    or every trusted channel that exists. For an attack whose l-inf budget is at most the radius
    the truth lies in the box around the reading, so the projection never moves an element
    further from it (docs/hardening.md); a centre the phase test moved gives that up by the
    pattern it took out. Under an attacker's differentiable queries the clamp is straight-through.

    Args:
        radius: Sensor units, per element (> 0).
    """

    reads = (keys.OBSERVATION, keys.OBSERVATION_RECEIVED, keys.SENSOR_MASK, keys.VALID, keys.HELD_TO_READING, keys.TRUST_CENTRE)
    writes = (keys.OBSERVATION,)

    def __init__(self, radius: float) -> None:
        super().__init__()
        self.radius = _threshold("trust_radius", radius)
        self.stats = {"trust_clamped": 0}
        self.differentiable = False
        self.query_generator: torch.Generator | None = None

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        out, reading = td.get(keys.OBSERVATION), trust_centre(td)
        if reading is None:
            raise KeyError(f"TrustBox needs {keys.OBSERVATION_RECEIVED}: put it after the recovery")
        mask = td.get(keys.SENSOR_MASK, None)
        trusted = torch.ones_like(out[..., 0], dtype=torch.bool) if mask is None else mask.bool()
        held = _held(td, trusted, valid_of(td, trusted)).unsqueeze(-1)
        grad = self.differentiable and not update
        bounded = clamp(out, reading - self.radius, reading + self.radius, straight_through=grad)
        if update:
            self.stats["trust_clamped"] += int(((bounded != out) & held).sum())
        return td.set(keys.OBSERVATION, torch.where(held, bounded, out))

    def __repr__(self) -> str:
        return f"TrustBox(radius={self.radius})"
